"""The stitching worker process through its client: shared memory in and out, the model loaded
once, stitched frames equal to the library's, one camera down -> that camera alone with a
banner, a new model swapped in (or refused, keeping the old), restarted when it dies."""

from __future__ import annotations

import contextlib
import threading
import time

import cv2
import numpy as np
import pytest

import stitching
from server.camera_uri import CameraSpec
from server.pairing import Pairer
from server.sources import CameraFeed, CameraState, FrameBus
from server.worker import OutputFrame, WorkerClient
from stitching.images import fit_size

from .harness import wait_for

# Every test talks to a real worker process (spawned, with shared memory).
pytestmark = pytest.mark.slow


class Rig:
    """Two feeds that a thread fills with the same pair at ~30 fps (like live cameras)."""

    def __init__(self, ff: np.ndarray, df: np.ndarray) -> None:
        self.bus = FrameBus()
        self.feeds = {n: CameraFeed(n, CameraSpec("file", n), self.bus) for n in ("ff", "df")}
        self.images = {"ff": ff, "df": df}
        self.paused: set[str] = set()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.wait(1 / 30):
            now = time.time()
            for name, feed in self.feeds.items():
                if name not in self.paused:
                    feed.push(self.images[name], now)

    def stop(self) -> None:
        self._stop.set()
        self.thread.join()


@pytest.fixture(scope="module")
def rig(carpark):
    r = Rig(*carpark)
    yield r
    r.stop()


def _start_client(rig: Rig) -> WorkerClient:
    frames: list[OutputFrame] = []
    c = WorkerClient(
        Pairer(rig.feeds, stale_after_s=0.3),
        rig.bus,
        frames.append,
        output_max=(1280, 1280),
        process_width=640,
    )
    c.frames = frames  # type: ignore[attr-defined]
    c.start()
    return c


@pytest.fixture(scope="module")
def client(rig):
    """One worker for the module's tests; each test loads the model it needs (``_use``), so
    that none depends on what an earlier test left loaded."""
    c = _start_client(rig)
    yield c
    c.stop()


def _next(client, after: int, timeout: float = 30, mode: str | None = None) -> OutputFrame:
    def newer():
        for f in reversed(client.frames[-5:]):
            if f.seq > after and (mode is None or f.mode == mode):
                return f
        return None

    return wait_for(newer, timeout, f"a frame after {after}" + (f" in mode {mode}" if mode else ""))


def _use(client, model_id: str, path) -> OutputFrame:
    """Load the model file ``path`` as ``model_id``; its first stitched frame."""
    report = client.load_model(model_id, str(path)).result(timeout=60)
    assert report.ok, report
    frame = _next(client, client.frames[-1].seq, mode="stitched")
    assert frame.model_id == model_id
    return frame


def test_preview_before_a_model(rig):
    unloaded = _start_client(rig)
    try:
        frame = _next(unloaded, 0, timeout=60)
    finally:
        unloaded.stop()
    assert frame.mode == "preview" and frame.model_id is None
    assert frame.size == (640, 960)  # the two cameras one above the other


def test_stitches_like_the_library(client, carpark_model_file, carpark):
    frame = _use(client, "m1", carpark_model_file)
    model = stitching.AlignmentModel.load(carpark_model_file)
    w, h = model.canvas_size
    assert frame.size == fit_size((w, h), (1280, 1280))
    # The worker stitches straight at the video's size (even, for I420): the library's frame
    # of the same model scaled to it (a one-row-shorter canvas shifts edges by up to 1 px,
    # 4.5 grey levels mean: too much to compare with).
    if frame.size != (w, h):
        model = model.scaled_to(frame.size)
    expected = stitching.Stitcher(model).stitch(*carpark)
    got = frame.bgr()
    # Through I420 (4:2:0 chroma) the frame is the library's stitched frame.
    diff = np.abs(got.astype(int) - expected.astype(int)).mean()
    assert diff < 4, diff
    assert frame.video_frame.format.name == "yuv420p"
    assert (frame.video_frame.width, frame.video_frame.height) == frame.size


def test_one_camera_down_goes_on_alone_with_a_banner(client, rig, carpark_model_file):
    seq = _use(client, "m1", carpark_model_file).seq
    rig.paused.add("df")
    rig.feeds["df"].set_state(CameraState.RECONNECTING, "connection refused")
    try:
        frame = _next(client, seq, mode="ff-only")
        model = stitching.AlignmentModel.load(carpark_model_file)
        image = frame.bgr()
        band = image[:20].reshape(-1, 3).mean(axis=0)
        assert band[2] > band[0] + 40  # the red banner
        # Below the banner, only FF's place on the canvas shows a picture.
        t = model.tables("df")
        ff_t = model.tables("ff")
        w, h = model.canvas_size
        df_only = np.zeros((h, w), bool)
        df_only[t.roi[1] : t.roi[3], t.roi[0] : t.roi[2]] = t.mask
        ffm = np.zeros((h, w), bool)
        ffm[ff_t.roi[1] : ff_t.roi[3], ff_t.roi[0] : ff_t.roi[2]] = ff_t.mask
        fw, fh = frame.size
        df_only, ffm = df_only[:fh, :fw], ffm[:fh, :fw]
        region = df_only & ~ffm
        region[:60] = False
        assert image[region].mean() < 8  # DF's own area is black
        assert image[ffm & (np.arange(fh)[:, None] > 60)].mean() > 30
    finally:
        rig.paused.discard("df")
    frame = _next(client, frame.seq, mode="stitched")  # recovers by itself


@contextlib.contextmanager
def _resized(rig, carpark, size):
    """Inside the block the rig's cameras give the carpark pair resized to ``size`` (w, h)."""
    old = dict(rig.images)
    rig.images.update(
        {n: cv2.resize(im, size) for n, im in zip(("ff", "df"), carpark, strict=True)}
    )
    try:
        yield
    finally:
        rig.images.update(old)


def test_frames_of_another_size_are_resized_to_the_model(client, rig, carpark, carpark_model_file):
    seq = _use(client, "m1", carpark_model_file).seq
    with _resized(rig, carpark, (1280, 960)):
        frame = _next(client, seq + 3, mode="stitched")
        assert client.stats.errors == 0
    assert frame.model_id == "m1"


def test_a_bad_model_is_refused_and_the_old_one_kept(client, tmp_path, carpark_model_file):
    _use(client, "m1", carpark_model_file)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a model")
    report = client.load_model("bad", str(bad)).result(timeout=60)
    assert not report.ok and "not a telestitch alignment model" in report.error
    frame = _next(client, client.frames[-1].seq, mode="stitched")
    assert frame.model_id == "m1"


def test_a_new_model_is_swapped_in(client, carpark_model_file, tmp_path):
    second = tmp_path / "m2.npz"
    second.write_bytes(carpark_model_file.read_bytes())
    _use(client, "m1", carpark_model_file)
    _use(client, "m2", second)
    seqs = [f.seq for f in client.frames]
    assert seqs == sorted(seqs)


def test_a_dead_worker_is_restarted_with_its_model(client, carpark_model_file):
    _use(client, "before-the-crash", carpark_model_file)
    pid = client.pid
    restarts = client.stats.restarts
    client.crash_for_test()
    wait_for(lambda: client.pid != pid and client.status()["alive"], 60, "a new worker")
    assert client.stats.restarts == restarts + 1
    frame = _next(client, client.frames[-1].seq, mode="stitched")
    assert frame.model_id == "before-the-crash"


def test_frames_of_another_aspect_are_flagged(client, rig, carpark, carpark_model_file):
    seq = _use(client, "m1", carpark_model_file).seq
    with _resized(rig, carpark, (1280, 720)):
        frame = _next(client, seq + 3, mode="stitched")
        band = frame.bgr()[:20].reshape(-1, 3).mean(axis=0)
        assert band[2] > band[0] + 40  # a banner: realign, the model is for another size
    frame = _next(client, frame.seq + 3, mode="stitched")
    band = frame.bgr()[:20].reshape(-1, 3).mean(axis=0)
    assert not band[2] > band[0] + 40


def test_the_feeder_survives_any_exception_and_restarts_the_worker(rig):
    """A frame callback that raises (a bug downstream: not the EOFError/OSError of a lost
    worker) once: the feeder thread goes on, restarts the worker, and frames come again."""
    frames: list[OutputFrame] = []
    failed = []

    def on_frame(frame: OutputFrame) -> None:
        if not failed:
            failed.append(frame.seq)
            raise ValueError("a bug downstream")
        frames.append(frame)

    c = WorkerClient(Pairer(rig.feeds, stale_after_s=0.3), rig.bus, on_frame)
    c.start()
    try:
        wait_for(lambda: failed, 60, "the first frame")
        wait_for(lambda: frames, 60, "frames after the failure")
        st = c.status()
        assert st["alive"] and st["restarts"] >= 1 and "a bug downstream" in st["last_error"]
    finally:
        c.stop()


def test_a_load_given_up_on_does_not_stay_in_use(client, carpark_model_file):
    """A realignment whose check timed out gives its load up; the worker swaps that model in
    all the same, and then the client has it go back to the model in use."""
    assert client.load_model("kept", str(carpark_model_file)).result(timeout=60).ok
    client.load_model("late", str(carpark_model_file))
    client.cancel_load("late")

    def stitched_with(model_id: str, after: int) -> OutputFrame:
        deadline = time.monotonic() + 60
        frame = _next(client, after, mode="stitched")
        while frame.model_id != model_id:
            assert time.monotonic() < deadline, f"no frame of model {model_id}"
            frame = _next(client, frame.seq, mode="stitched")
        return frame

    late = stitched_with("late", client.frames[-1].seq)
    assert client.status()["model_id"] == "kept"  # status never took it up
    stitched_with("kept", late.seq)
    assert client.status()["model_id"] == "kept"
