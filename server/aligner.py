"""The alignment process: ``stitching.align`` in a process of its own, never on the event
loop, behind the stream: under Linux's ``SCHED_IDLE`` policy (``align_idle``), else niced
(``align_nice``), and with one thread for OpenCV and numpy's BLAS (``align_threads``), so that
a realignment takes the CPU the stream leaves and the stream keeps its rate; and how the
service describes a model.

Why ``SCHED_IDLE`` and not a nice value alone: a niced process still competes for the core.
With a 1080p stream and its browser on the 2 cores, an alignment loop niced by 10 took the
stream's p95 capture-to-display from 50 to 145 ms and a second's frame rate down to 22; under
``SCHED_IDLE`` it left them at 62 ms and 28 fps, and aligned at the same pace (2.4-2.9 s a pair
beside the stream, 1.2 s alone).
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from .child import Channel, ChildFailed, ChildProcess, ChildTimeout, reason, serve
from .procfs import cpu_seconds

log = logging.getLogger(__name__)

#: The thread-pool sizes of numpy's BLAS and of OpenMP, set in the alignment process.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")
#: glibc's malloc keeps the alignment's large arrays' memory from job to job instead of
#: unmapping it: a demo alignment took ~31 000 page faults (~120 MB of pages the kernel
#: zeroes, memory traffic beside the stream) each time, and 300 so; its CPU fell by 3-5 %,
#: its RSS grew from 103 to 130 MB. Other allocators ignore the variables.
MALLOC_VARIABLES = {
    "MALLOC_MMAP_THRESHOLD_": str(1 << 30),
    "MALLOC_TRIM_THRESHOLD_": str(1 << 32),
    "MALLOC_TOP_PAD_": str(256 << 20),
}
#: A SCHED_IDLE alignment that gets under this share of a core is starved, not slow: beside
#: a busy stream and its browser it got 25-50 %, beside a busy loop on every core ~0.3 %.
STARVED_SHARE = 0.1
FramePair = tuple[np.ndarray, np.ndarray]


@dataclass(frozen=True)
class AlignRequest:
    """service -> alignment process: align these pairs (at the working size: the cameras
    are decoded at it), save the model to ``path``."""

    pairs: list[FramePair]
    path: str


@dataclass(frozen=True)
class AlignResult:
    """alignment process -> service: :func:`align_and_save`'s description of the model, or
    ``{"error": ...}``."""

    result: dict[str, Any]


class AlignProcess:
    """``stitching.align`` in a process of its own (daemonic: it ends with the service),
    started ahead of the first job so that a realignment does not wait for Python to start
    and import OpenCV; restarted if it dies. ``warm`` and ``run`` block: call them in a
    thread.

    Under ``SCHED_IDLE`` (``idle``) a job whose process got under STARVED_SHARE of a core
    for ``idle_timeout_s`` is started again in a process that is only niced, and later jobs
    stay there: a stream that leaves no core idle would otherwise starve it for minutes (an
    idle thread gets ~0.3 % of a busy core), and an unprivileged process cannot leave
    ``SCHED_IDLE``. A long job that gets its share (many frame pairs) goes on."""

    def __init__(
        self,
        nice: int = 0,
        threads: int | None = None,
        idle: bool = False,
        idle_timeout_s: float = 20.0,
    ) -> None:
        # The thread counts are read as the libraries load, before the child's first line.
        env = dict(MALLOC_VARIABLES)
        if threads is not None:
            env.update({v: str(threads) for v in THREAD_VARIABLES})
        self._child = ChildProcess(_align_main, "telestitch-align", nice=nice, idle=idle, env=env)
        self.threads = threads
        self.idle_timeout_s = idle_timeout_s
        #: Why the process left SCHED_IDLE (None while it has not).
        self.fallback: str | None = None
        self._lock = threading.Lock()

    @property
    def pid(self) -> int | None:
        return self._child.pid if self._child.alive else None

    def _ensure(self) -> None:
        if self._child.alive:
            return
        if not self._child.idle:
            self._child.start(self.threads)
            return
        try:
            self._child.start(self.threads, timeout=self.idle_timeout_s)
        except ChildTimeout:  # starved as it imports (a child that died says why instead)
            self._leave_idle(
                f"the alignment process did not start within {self.idle_timeout_s:g} s under "
                "SCHED_IDLE"
            )

    def warm(self) -> None:
        with self._lock:
            try:
                self._ensure()
            except ChildFailed as exc:  # the first job tries again
                log.warning("the alignment process did not start: %s", exc)

    def run(self, pairs: list[FramePair], path: str) -> dict[str, Any]:
        request = AlignRequest(pairs, path)
        with self._lock:
            try:
                self._ensure()
                self._child.send(request)
                if self._child.idle and not self._answered_unstarved():
                    self._leave_idle(
                        f"a realignment got under {STARVED_SHARE:.0%} of a core for "
                        f"{self.idle_timeout_s:g} s under SCHED_IDLE"
                    )
                    self._child.send(request)
                return self._child.recv().result
            except (ChildFailed, OSError) as exc:
                return {"error": f"the alignment process died: {exc}"}

    def _answered_unstarved(self) -> bool:
        """Wait for the answer to the job sent; False as soon as the process got under
        STARVED_SHARE of a core over ``idle_timeout_s`` without answering."""
        pid = self._child.pid
        while True:
            before = None if pid is None else cpu_seconds(pid)
            if self._child.poll(self.idle_timeout_s):
                return True
            after = None if pid is None else cpu_seconds(pid)
            if before is None or after is None:
                return False  # no /proc to tell: the answer is overdue all the same
            if after - before < STARVED_SHARE * self.idle_timeout_s:
                return False

    def _leave_idle(self, why: str) -> None:
        self.fallback = f"{why}: the stream leaves no core idle; the alignment runs niced now"
        log.warning("%s", self.fallback)
        self._child.kill()
        self._child.idle = False
        self._child.start(self.threads)

    def close(self) -> None:
        self._child.stop()


def _align_main(channel: Channel, threads: int | None) -> None:
    import cv2

    import stitching  # noqa: F401 - imported ahead of the first job

    if threads is not None:
        cv2.setNumThreads(threads)

    def align(request: AlignRequest) -> AlignResult:
        try:
            return AlignResult(align_and_save(request.pairs, request.path))
        except Exception as exc:  # a bug, not an AlignmentError: report it all the same
            return AlignResult({"error": reason(exc)})

    channel.ready()
    serve(channel, align)


def align_and_save(pairs: list[FramePair], path: str) -> dict[str, Any]:
    """In the alignment process: align (the first pair with the others as ``more_pairs``),
    save; the stats (or ``{"error": AlignmentError text}``)."""
    import stitching

    (ff, df), *more = pairs
    cpu = time.process_time()
    try:
        model = stitching.align(ff, df, more_pairs=more)
    except stitching.AlignmentError as exc:
        return {"error": str(exc)}
    cpu = time.process_time() - cpu
    model.save(path)
    result = describe_model(model)
    result["stats"]["pairs"] = len(pairs)
    # Beside "seconds" (wall): what it cost, and so what share of a core it got.
    result["stats"]["cpu_seconds"] = round(cpu, 3)
    return result


def read_model_info(path: str) -> dict[str, Any]:
    """Load a saved model (checks it is one) and describe it."""
    import stitching

    return describe_model(stitching.AlignmentModel.load(path))


def describe_model(model: Any) -> dict[str, Any]:
    """What status tells of a model: its stats (the held-out error as its RMS, p90 and
    count: the per-cell map is for ``align --report``), canvas and image sizes."""
    stats = dict(model.stats)
    if isinstance(stats.get("holdout_px"), dict):
        stats["holdout_px"] = {k: v for k, v in stats["holdout_px"].items() if k != "map"}
    return {
        "stats": _jsonable(stats),
        "canvas_size": list(model.canvas_size),
        "image_size": {n: list(model.image_size(n)) for n in ("ff", "df")},
    }


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value, default=lambda o: getattr(o, "tolist", str)(o)))


#: ``os.sched_getscheduler``'s policies by the name status gives them.
POLICIES = {
    getattr(os, f"SCHED_{name.upper()}"): name
    for name in ("other", "batch", "idle", "fifo", "rr")
    if hasattr(os, f"SCHED_{name.upper()}")
}


def policy_of(pid: int | None) -> str | None:
    """The process's scheduling policy ("other", "idle", ...; None when it is not running
    or the system does not say)."""
    if pid is None or not hasattr(os, "sched_getscheduler"):
        return None
    try:
        return POLICIES.get(os.sched_getscheduler(pid), "unknown")
    except OSError:
        return None


def nice_of(pid: int | None) -> int | None:
    """The process's nice value (None when it is not running)."""
    if pid is None:
        return None
    try:
        return os.getpriority(os.PRIO_PROCESS, pid)
    except OSError:
        return None
