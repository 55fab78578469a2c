"""Offline video I/O for ``telestitch stitch``: threaded decoding, pairing by timestamp,
threaded H.264 encoding (PyAV). Decoding and encoding run in their own threads so that they
overlap with stitching; queues are bounded, so a slow stage slows the others instead of
filling memory.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}
#: Encoders tried in order: H.264 first; mpeg4 only if this PyAV build has no H.264 encoder.
ENCODERS = ("libx264", "h264", "libopenh264", "mpeg4")


def is_image_path(path: str | Path) -> bool:
    return Path(path).suffix.lower() in IMAGE_SUFFIXES


@dataclass(frozen=True)
class Frame:
    """A decoded BGR frame and its time in seconds from the first frame of its stream."""

    time: float
    image: np.ndarray
    index: int = 0


_END = object()


class VideoReader:
    """Frames of a video (anything PyAV opens) or a single image, decoded in a thread.

    Iterate to get :class:`Frame` objects. ``fps`` is the stream's average rate (``None`` if
    unknown), ``frame_count`` its frame count when the container says (else an estimate from
    the duration, or ``None``). Use as a context manager or call :meth:`close`.
    """

    def __init__(self, path: str | Path, queue_size: int = 8, name: str = "video"):
        self.path = Path(path)
        self.name = name
        self.fps: float | None = None
        self.frame_count: int | None = None
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._container = None
        if not self.path.is_file():
            raise FileNotFoundError(f"{name}: no such file: {self.path}")
        if is_image_path(self.path):
            image = cv2.imread(str(self.path), cv2.IMREAD_COLOR)
            if image is None:
                raise ValueError(f"{name}: cannot decode image {self.path}")
            self.frame_count = 1
            self._queue.put(Frame(0.0, image, 0))
            self._queue.put(_END)
            self._thread = None
            return
        try:
            self._container = av.open(str(self.path))
        except av.error.FFmpegError as exc:
            raise ValueError(f"{name}: cannot open {self.path}: {exc}") from exc
        if not self._container.streams.video:
            self._container.close()
            raise ValueError(f"{name}: {self.path} has no video stream")
        stream = self._container.streams.video[0]
        stream.thread_type = "AUTO"
        if stream.average_rate:
            self.fps = float(stream.average_rate)
        if stream.frames:
            self.frame_count = int(stream.frames)
        elif stream.duration and stream.time_base and self.fps:
            self.frame_count = int(round(float(stream.duration * stream.time_base) * self.fps))
        self._stream = stream
        self._thread = threading.Thread(target=self._decode, name=f"decode-{name}", daemon=True)
        self._thread.start()

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _decode(self) -> None:
        try:
            start = None
            rate = self.fps or 30.0
            for i, frame in enumerate(self._container.decode(self._stream)):
                t = frame.time if frame.time is not None else i / rate
                start = t if start is None else start
                image = frame.to_ndarray(format="bgr24")
                if not self._put(Frame(float(t - start), image, i)):
                    return
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer
            self._error = exc
        finally:
            self._put(_END)

    def __iter__(self) -> Iterator[Frame]:
        while True:
            item = self._queue.get()
            if item is _END:
                if self._error is not None:
                    raise RuntimeError(f"{self.name}: decoding {self.path} failed: {self._error}")
                return
            yield item

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            while self._thread.is_alive():
                try:
                    self._queue.get_nowait()
                except queue.Empty:
                    self._thread.join(timeout=0.05)
        if self._container is not None:
            self._container.close()
            self._container = None

    def __enter__(self) -> VideoReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass
class PairingStats:
    paired: int = 0
    dropped: int = 0  # FF frames with no DF frame within the tolerance
    ended_early: bool = False  # the DF stream ended while FF frames remained
    skews: list[float] = field(default_factory=list)


def pair_frames(
    ff: Iterable[Frame],
    df: Iterable[Frame],
    tolerance: float = 0.1,
    offset: float = 0.0,
    stats: PairingStats | None = None,
) -> Iterator[tuple[Frame, Frame]]:
    """For each FF frame, the DF frame nearest in time (DF times shifted by ``offset`` s).

    A DF frame may serve several FF frames (a slower DF camera) but never one more than
    ``tolerance`` seconds away: such FF frames are dropped, and when the DF stream has ended
    the pairing ends (``stats.ended_early``).
    """
    stats = stats if stats is not None else PairingStats()
    it = iter(df)

    def advance():
        f = next(it, None)
        return None if f is None else (f.time + offset, f)

    prev, nxt = None, advance()
    for f in ff:
        t = f.time
        while nxt is not None and nxt[0] <= t:
            prev, nxt = nxt, advance()
        cands = [c for c in (prev, nxt) if c is not None]
        if not cands:
            stats.ended_early = True
            return
        best = min(cands, key=lambda c: abs(c[0] - t))
        skew = abs(best[0] - t)
        if skew > tolerance:
            if nxt is None:
                stats.ended_early = True
                return
            stats.dropped += 1
            continue
        stats.paired += 1
        stats.skews.append(skew)
        yield f, best[1]


def pick_encoder(preferred: str | None = None) -> str:
    """The first encoder of ``ENCODERS`` (or ``preferred``) this PyAV build can write."""
    names = (preferred,) if preferred else ENCODERS
    for name in names:
        if name not in av.codecs_available:
            continue
        try:
            av.codec.Codec(name, "w")
        except Exception:  # noqa: BLE001 - not an encoder here
            continue
        return name
    raise RuntimeError(f"no usable video encoder among {', '.join(names)} in this PyAV build")


class VideoWriter:
    """An MP4 (H.264, yuv420p) written from BGR frames in a thread.

    Odd canvas sizes are padded with one black row/column (yuv420p needs even sizes);
    ``size`` is the padded (width, height). :meth:`close` always flushes the encoder and
    closes the container, so what was written plays even after an interruption.
    """

    def __init__(
        self,
        path: str | Path,
        frame_size: tuple[int, int],
        fps: float,
        codec: str | None = None,
        crf: int = 20,
        preset: str = "veryfast",
        queue_size: int = 8,
    ):
        self.path = Path(path)
        w, h = frame_size
        self.frame_size = (int(w), int(h))
        self.size = (w + w % 2, h + h % 2)
        self.codec = pick_encoder(codec)
        self.frames = 0
        rate = Fraction(fps).limit_denominator(1001) if fps and fps > 0 else Fraction(30)
        self._container = av.open(str(self.path), "w")
        try:
            options = {}
            if self.codec in ("libx264", "h264"):
                options = {"crf": str(crf), "preset": preset}
            self._stream = self._container.add_stream(self.codec, rate=rate, options=options)
            self._stream.width, self._stream.height = self.size
            self._stream.pix_fmt = "yuv420p"
        except BaseException:
            self._container.close()
            raise
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._error: BaseException | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._encode, name="encode", daemon=True)
        self._thread.start()

    def write(self, image: np.ndarray) -> None:
        """Queue one (height, width, 3) BGR uint8 frame (blocks while the queue is full)."""
        if image.shape[:2] != self.frame_size[::-1]:
            raise ValueError(
                f"frame is {image.shape[1]}x{image.shape[0]}, the writer was opened for "
                f"{self.frame_size[0]}x{self.frame_size[1]}"
            )
        while True:
            if self._error is not None:
                raise RuntimeError(f"encoding {self.path} failed: {self._error}")
            try:
                self._queue.put(image, timeout=0.1)
                return
            except queue.Full:
                continue

    def _encode(self) -> None:
        pad_w = self.size[0] - self.frame_size[0]
        pad_h = self.size[1] - self.frame_size[1]
        while True:
            image = self._queue.get()
            if image is None:
                return
            if self._error is not None:
                continue  # drain until close()
            try:
                if pad_w or pad_h:
                    image = cv2.copyMakeBorder(image, 0, pad_h, 0, pad_w, cv2.BORDER_CONSTANT)
                frame = av.VideoFrame.from_ndarray(image, format="bgr24")
                frame.pts = self.frames
                for packet in self._stream.encode(frame):
                    self._container.mux(packet)
                self.frames += 1
            except BaseException as exc:  # noqa: BLE001 - reported by write/close
                self._error = exc

    def close(self) -> None:
        """Flush the encoder and finish the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(None)  # the encoder thread always drains the queue
        self._thread.join()
        try:
            if self._error is None:
                for packet in self._stream.encode(None):
                    self._container.mux(packet)
        except BaseException as exc:  # noqa: BLE001
            self._error = exc
        finally:
            try:
                self._container.close()
            except BaseException as exc:  # noqa: BLE001
                self._error = self._error or exc
        if self._error is not None:
            raise RuntimeError(f"encoding {self.path} failed: {self._error}")

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def probe(path: str | Path) -> tuple[int, tuple[int, int]]:
    """(decoded frame count, (width, height)) of a video file, by decoding it."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        n = 0
        size = (stream.codec_context.width, stream.codec_context.height)
        for frame in container.decode(stream):
            n += 1
            size = (frame.width, frame.height)
        return n, size
