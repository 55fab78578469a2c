"""The stitching worker process: loads the alignment model once, then per frame pair reads FF +
DF from shared memory, stitches, and writes the FDF frame (I420) to shared memory. A new model
is loaded in a thread beside the stream and swapped in between two frames."""

from __future__ import annotations

import gc
import logging
import os
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import child, latency
from ..pairing import NAMES
from .protocol import Crash, Job, Layout, Load, ModelRef, ModelReport, Stitched, StitchFailed

log = logging.getLogger(__name__)

#: The banner's line when a camera's frames do not have the model's aspect.
OTHER_SIZE = "The alignment was made for another camera size: realign (POST /api/realign)"


@dataclass
class LoadedModel:
    ref: ModelRef
    model: Any
    stitcher: Any
    sizes: dict[str, tuple[int, int]]
    out_size: tuple[int, int]

    def report(self) -> ModelReport:
        return ModelReport(
            self.ref.id,
            True,
            path=self.ref.path,
            canvas_size=tuple(self.model.canvas_size),
            out_size=self.out_size,
        )


def load_model(ref: ModelRef, layout: Layout, sample: dict | None) -> LoadedModel:
    """Load the model, build its Stitcher and check it on ``sample`` frames (or black ones)."""
    import stitching
    from stitching.images import fit_size

    from ..compose import to_size

    model = stitching.AlignmentModel.load(ref.path)
    # Stitched straight at the video's size: no resize after, no pixel made only to be dropped.
    out_size = fit_size(model.canvas_size, layout.output_max)
    if out_size != tuple(model.canvas_size):
        model = model.scaled_to(out_size)
    stitcher = stitching.Stitcher(model)
    sizes = {n: tuple(model.image_size(n)) for n in NAMES}
    # Check: one stitch of the newest frames (or black frames) of the model's size.
    frames = {}
    for n in NAMES:
        image = (sample or {}).get(n)
        w, h = sizes[n]
        frames[n] = np.zeros((h, w, 3), np.uint8) if image is None else to_size(image, (w, h))
    out = stitcher.stitch(frames["ff"], frames["df"])
    w, h = model.canvas_size
    if out.shape != (h, w, 3):
        raise ValueError(f"the new model stitches {out.shape}, expected {(h, w, 3)}")
    stitcher.reset()  # the stream starts with no seam or gain history from the check
    return LoadedModel(ref, model, stitcher, sizes, out_size)


def _aspect_differs(image: np.ndarray, size: tuple[int, int], tolerance: float = 0.03) -> bool:
    """Whether ``image`` has another aspect ratio than ``size`` (w, h): resizing it to the
    model's size would distort it, and the alignment would not hold."""
    h, w = image.shape[:2]
    return abs((w / h) / (size[0] / size[1]) - 1.0) > tolerance


def _join(*lines: str | None) -> str | None:
    return "\n".join(line for line in lines if line) or None


class _Worker:
    def __init__(self, channel: child.Channel, layout: Layout) -> None:
        self.channel = channel
        self.layout = layout
        self.in_shm = child.attach(layout.in_name)
        self.out_shm = child.attach(layout.out_name)
        self.model: LoadedModel | None = None
        self.pending: LoadedModel | None = None
        self._swap_lock = threading.Lock()
        self.sample: dict[str, np.ndarray] = {}
        self.last_size = (640, 480)

    # -- models
    def load_async(self, ref: ModelRef) -> None:
        # The newest pair, copied now: its input slot is not rewritten before the next job.
        sample = {n: image.copy() for n, image in self.sample.items()}

        def run() -> None:
            # At the stream's own priority: it is ~0.1 s of CPU, which niced behind a busy
            # stream and browser took up to 0.9 s of a realignment's time to come into use.
            try:
                loaded = load_model(ref, self.layout, sample)
            except Exception as exc:
                self.channel.send(ModelReport(ref.id, False, child.reason(exc)))
                return
            with self._swap_lock:
                self.pending = loaded

        threading.Thread(target=run, name=f"load-{ref.id}", daemon=True).start()

    def load_now(self, ref: ModelRef) -> None:
        try:
            self.model = load_model(ref, self.layout, None)
            self.channel.send(self.model.report())
        except Exception as exc:
            self.channel.send(ModelReport(ref.id, False, child.reason(exc)))

    def _swap(self) -> None:
        with self._swap_lock:
            loaded, self.pending = self.pending, None
        if loaded is not None:
            self.model = loaded
            self.channel.send(loaded.report())

    # -- frames
    def _images(self, job: Job) -> dict[str, np.ndarray | None]:
        images: dict[str, np.ndarray | None] = {}
        for cam, n in enumerate(NAMES):
            shape = job.shapes[cam]
            images[n] = (
                None if shape is None else self.layout.camera(self.in_shm.buf, job.slot, cam, shape)
            )
        return images

    def _compose(
        self, images: dict[str, np.ndarray | None], notice: str | None
    ) -> tuple[np.ndarray, str, str | None]:
        """The frame before resizing, its mode and the banner's text."""
        from ..compose import blank, preview, to_size

        m = self.model
        present = [n for n in NAMES if images[n] is not None]
        if m is not None and any(_aspect_differs(images[n], m.sizes[n]) for n in present):
            notice = _join(notice, OTHER_SIZE)
        if m is not None and len(present) == 2:
            ff = to_size(images["ff"], m.sizes["ff"])
            df = to_size(images["df"], m.sizes["df"])
            self.sample = {"ff": ff, "df": df}
            # Read only, until the next frame.
            return m.stitcher.stitch(ff, df, copy=False), "stitched", notice
        if m is not None and present:
            n = present[0]
            # One camera alone in its place on the canvas (black elsewhere).
            return m.model.warp(n, to_size(images[n], m.sizes[n])), f"{n}-only", notice
        if present:
            width = self.layout.process_width or max(images[n].shape[1] for n in present)
            if m is None and not notice:
                notice = "Aligning the cameras..."
            return preview(images["ff"], images["df"], width), "preview", notice
        return blank(self.last_size), "blank", notice

    def process(self, job: Job) -> Stitched:
        from stitching.images import fit_size

        from ..compose import banner, to_i420, to_output

        self._swap()
        t0 = time.perf_counter()
        lay = self.layout
        frame, mode, notice = self._compose(self._images(job), job.notice)
        stitch_ms = (time.perf_counter() - t0) * 1000.0
        m = self.model
        size = fit_size((frame.shape[1], frame.shape[0]), lay.output_max)
        if m is not None and mode != "preview":
            size = m.out_size
        if (frame.shape[1], frame.shape[0]) != size:
            frame = to_output(frame, size)
        if notice and mode == "stitched":
            frame = frame.copy()  # never draw into the stitcher's own buffer
        if notice:
            banner(frame, notice, top=latency.SIZE[1] + 4 if lay.latency_probe else 0)
        self.last_size = size
        out = lay.output(self.out_shm.buf, job.slot, size)
        to_i420(frame, out)
        if lay.latency_probe and job.captured is not None:
            latency.stamp_i420(out, size, job.captured * 1000.0)
        ms = (time.perf_counter() - t0) * 1000.0
        model_id = None if m is None else m.ref.id
        return Stitched(job.seq, job.slot, size, ms, stitch_ms, mode, model_id, job.captured)

    def handle(self, message: Job | Load | Crash) -> Stitched | StitchFailed | None:
        if isinstance(message, Load):
            self.load_async(message.model)
        elif isinstance(message, Job):
            try:
                return self.process(message)
            except Exception as exc:
                log.exception("stitching failed")
                return StitchFailed(message.seq, child.reason(exc))
        elif isinstance(message, Crash):
            os._exit(message.code)
        return None

    def run(self, model: ModelRef | None) -> None:
        try:
            if model is not None:
                self.load_now(model)
            self.channel.ready()
            child.serve(self.channel, self.handle)
        finally:
            self.sample, self.model, self.pending = {}, None, None
            gc.collect()
            child.detach(self.in_shm)
            child.detach(self.out_shm)


def worker_main(channel: child.Channel, layout: Layout, model: ModelRef | None) -> None:
    """Entry point of the worker process."""
    _Worker(channel, layout).run(model)
