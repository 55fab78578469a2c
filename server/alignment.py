"""Alignment at start and on request: load the saved model from the state directory, else align
on the first good frame pair; realignment jobs that run beside the stream (the old model serves
until the new one is built and checked by the worker; a failed one keeps the old model and says
why; a good one is saved).

``stitching.align`` runs in the alignment process (:mod:`server.aligner`), behind the stream,
on the frames the cameras hand on: already at the working size.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import shutil
import time
import uuid
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

from .aligner import AlignProcess, FramePair, nice_of, policy_of, read_model_info
from .atomic import replace_atomically
from .pairing import Pairer, describe_down
from .worker import WorkerClient
from .worker.protocol import ModelReport

log = logging.getLogger(__name__)

MODEL_FILE = "model.npz"
MODEL_INFO = "model.json"
RETRY_S = 5.0
KEEP_JOBS = 50
CHECK_TIMEOUT_S = 60.0
#: The most frame pairs and seconds one realignment may take (each pair adds ~0.3 s of
#: alignment; a longer span only waits).
MAX_REALIGN_FRAMES = 20
MAX_REALIGN_SECONDS = 30.0

JobState = Literal["queued", "running", "checking", "done", "failed"]


@dataclass
class RealignJob:
    id: str
    initial: bool = False
    frames: int = 1  # frame pairs asked for
    seconds: float = 0.0  # over this time
    state: JobState = "queued"
    error: str | None = None
    created: float = field(default_factory=time.time)
    started: float | None = None
    finished: float | None = None
    stats: dict | None = None
    #: Seconds after ``started`` at which each step ended: "collected" (the frame pairs
    #: taken), "aligned" (the model back from the alignment process), "in_use" (the worker
    #: checked it and stitches with it), "saved" (it is the model on disk).
    phases: dict[str, float] = field(default_factory=dict)

    def mark(self, phase: str) -> None:
        self.phases[phase] = round(time.time() - (self.started or self.created), 3)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if self.finished and self.started:
            d["seconds"] = round(self.finished - self.started, 3)
        return d


class AlignmentBusy(RuntimeError):
    def __init__(self, job: RealignJob) -> None:
        super().__init__(f"realignment {job.id} is {job.state}")
        self.job = job


class AlignmentManager:
    def __init__(
        self,
        state_dir: Path,
        pairer: Pairer,
        worker: WorkerClient,
        nice: int = 0,
        threads: int | None = None,
        idle: bool = False,
        idle_timeout_s: float = 20.0,
    ) -> None:
        self.state_dir = state_dir
        self.pairer = pairer
        self.worker = worker
        self.jobs: OrderedDict[str, RealignJob] = OrderedDict()
        self.current: dict[str, Any] | None = None
        self.notice: str | None = None
        self._aligner = AlignProcess(nice, threads, idle, idle_timeout_s)
        self._active: RealignJob | None = None
        self._tasks: set[asyncio.Task] = set()

    @property
    def model_path(self) -> Path:
        return self.state_dir / MODEL_FILE

    # -- start
    async def start(self) -> None:
        self.state_dir.mkdir(parents=True, exist_ok=True)
        candidates = self.state_dir / "candidates"
        candidates.mkdir(exist_ok=True)
        for stale in candidates.glob("*.npz"):  # left by a service that was stopped mid-job
            with contextlib.suppress(OSError):
                stale.unlink()
        self._spawn(self._startup())

    def _spawn(self, coro) -> asyncio.Task:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    async def _startup(self) -> None:
        # A realignment must not wait for a process to start and import OpenCV: start it now.
        await asyncio.to_thread(self._aligner.warm)
        if self.model_path.is_file() and await self._load_saved():
            return
        self.notice = "Aligning the cameras..."
        while True:
            pair = self.pairer.newest()
            if not pair.complete:
                await asyncio.sleep(0.2)
                continue
            try:
                job = self.realign(initial=True)
            except AlignmentBusy as busy:
                job = busy.job
            await self._wait(job)
            if self.current is not None:
                self.notice = None
                return
            self.notice = f"Alignment failed: {job.error} Retrying..."
            await asyncio.sleep(RETRY_S)

    async def _wait(self, job: RealignJob) -> None:
        while job.state not in ("done", "failed"):
            await asyncio.sleep(0.05)

    async def _load_saved(self) -> bool:
        path = str(self.model_path)
        try:
            info = await asyncio.to_thread(read_model_info, path)
        except Exception as exc:
            log.warning("the saved model %s is not usable (%s): aligning anew", path, exc)
            return False
        meta = {}
        with contextlib.suppress(OSError, ValueError):
            meta = json.loads((self.state_dir / MODEL_INFO).read_text())
        model_id = str(meta.get("id") or f"saved-{int(self.model_path.stat().st_mtime)}")
        report = await asyncio.wrap_future(self.worker.load_model(model_id, path))
        if not report.ok:
            log.warning("the saved model %s was refused: %s", path, report.error)
            return False
        self.current = {
            "id": model_id,
            "source": "saved",
            "path": path,
            "since": time.time(),
            "created": meta.get("created"),
            **info,
        }
        log.info("loaded the saved alignment model %s from %s", model_id, path)
        return True

    # -- realignment
    def realign(self, initial: bool = False, frames: int = 1, seconds: float = 0.0) -> RealignJob:
        """Start a realignment job on ``frames`` frame pairs taken over ``seconds``
        (``AlignmentBusy`` while one runs)."""
        if self._active is not None and self._active.state not in ("done", "failed"):
            raise AlignmentBusy(self._active)
        if not 1 <= frames <= MAX_REALIGN_FRAMES or not 0 <= seconds <= MAX_REALIGN_SECONDS:
            raise ValueError(
                f"frames must be 1-{MAX_REALIGN_FRAMES}, seconds 0-{MAX_REALIGN_SECONDS}"
            )
        job = RealignJob(uuid.uuid4().hex[:12], initial=initial, frames=frames, seconds=seconds)
        self.jobs[job.id] = job
        while len(self.jobs) > KEEP_JOBS:
            self.jobs.popitem(last=False)
        self._active = job
        self._spawn(self._run(job))
        return job

    def _fail(self, job: RealignJob, error: str) -> None:
        job.state, job.error, job.finished = "failed", error, time.time()
        log.warning("realignment %s failed: %s", job.id, error)

    async def _run(self, job: RealignJob) -> None:
        try:
            await self._realign(job)
        except Exception as exc:  # a job left running would refuse every later realign
            log.exception("realignment %s", job.id)
            await self._revert(job)
            self._fail(job, f"{type(exc).__name__}: {exc}")
        finally:
            if job.state not in ("done", "failed"):  # cancelled: the service stops
                self._fail(job, "the service stopped")

    async def _revert(self, job: RealignJob) -> None:
        """The worker back on the model in use, if the job's was swapped in: the worker,
        status and teleop then agree on the old model."""
        self.worker.cancel_load(job.id)
        old = self.current
        if old is None or self.worker.status()["model_id"] != job.id:
            return
        report = await self._swap_in(old["id"], old["path"])
        if not report.ok:
            log.error("could not go back to the model %s: %s", old["id"], report.error)

    async def _swap_in(self, model_id: str, path: str) -> ModelReport:
        """The worker's report on loading and checking the model (a refusal after
        ``CHECK_TIMEOUT_S``)."""
        try:
            return await asyncio.wait_for(
                asyncio.wrap_future(self.worker.load_model(model_id, path)), CHECK_TIMEOUT_S
            )
        except TimeoutError:
            return ModelReport(model_id, False, "the stitching worker did not load it in time")

    async def _collect(self, job: RealignJob) -> list[FramePair] | None:
        """``job.frames`` complete pairs, one every ``seconds / (frames - 1)`` (each a pair
        newer than the one before); None after failing the job when a camera is down."""
        pairs: list[FramePair] = []
        key = None
        step = job.seconds / (job.frames - 1) if job.frames > 1 else 0.0
        due = time.monotonic()
        while len(pairs) < job.frames:
            await asyncio.sleep(max(0.0, due - time.monotonic()))
            pair = self.pairer.newest()
            if not pair.complete:
                downs = [
                    describe_down(self.pairer.feeds[n], time.time(), self.pairer.stale_after_s)
                    for n in pair.missing
                ]
                self._fail(job, "both cameras must be live to align: " + "; ".join(downs))
                return None
            if pair.key == key:  # the same frames as the last pair: wait for new ones
                await asyncio.sleep(0.01)
                continue
            key = pair.key
            pairs.append((pair.ff.image, pair.df.image))
            due += step
        return pairs

    async def _realign(self, job: RealignJob) -> None:
        job.started = time.time()
        job.state = "running"
        pairs = await self._collect(job)
        if pairs is None:
            return
        job.mark("collected")
        candidate = self.state_dir / "candidates" / f"{job.id}.npz"
        result = await asyncio.to_thread(self._aligner.run, pairs, str(candidate))
        job.mark("aligned")
        if "error" in result:
            return self._fail(job, result["error"])
        job.stats = result["stats"]
        job.state = "checking"
        report = await self._swap_in(job.id, str(candidate))
        if not report.ok:
            await self._revert(job)
            with contextlib.suppress(OSError):
                candidate.unlink()
            return self._fail(job, f"the new model was refused: {report.error}")
        job.mark("in_use")
        try:
            await asyncio.to_thread(self._save, job, candidate)
        except OSError as exc:
            await self._revert(job)
            with contextlib.suppress(OSError):
                candidate.unlink()
            return self._fail(job, f"the new model could not be saved, the old one is kept: {exc}")
        job.mark("saved")
        self.current = {
            "id": job.id,
            "source": "aligned",
            "path": str(self.model_path),
            "since": time.time(),
            "created": job.started,
            **result,
        }
        job.state, job.finished = "done", time.time()
        log.info("realignment %s done in %.2f s", job.id, job.finished - job.started)

    def _save(self, job: RealignJob, candidate: Path) -> None:
        """The description first, then the model: a failure on the way leaves the old model
        on disk under the old description (put back), never a model with another's id."""
        info_path = self.state_dir / MODEL_INFO
        old_info = None
        with contextlib.suppress(OSError):
            old_info = info_path.read_text()
        text = json.dumps({"id": job.id, "created": job.started, "stats": job.stats}, indent=1)
        replace_atomically(info_path, lambda tmp: tmp.write_text(text))
        try:
            replace_atomically(self.model_path, lambda tmp: shutil.copyfile(candidate, tmp))
        except OSError:
            if old_info is not None:
                with contextlib.suppress(OSError):
                    replace_atomically(info_path, lambda tmp: tmp.write_text(old_info))
            raise
        self.worker.set_model_path(job.id, str(self.model_path))
        with contextlib.suppress(OSError):
            candidate.unlink()

    async def close(self) -> None:
        for task in list(self._tasks):
            task.cancel()
        await asyncio.to_thread(self._aligner.close)

    def status(self) -> dict[str, Any]:
        pid = self._aligner.pid
        return {
            "model": self.current,
            "notice": self.notice,
            "job": None if self._active is None else self._active.as_dict(),
            "process": {
                "pid": pid,
                "nice": nice_of(pid),
                "policy": policy_of(pid),
                "fallback": self._aligner.fallback,
                "threads": self._aligner.threads,
            },
        }
