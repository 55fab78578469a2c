"""What each frame costs, stage by stage, in ``/api/status`` and ``/metrics`` (a real service
with a real Chromium viewer, so that the encoder runs); and the alignment process behind the
stream: under SCHED_IDLE, niced, with one thread for numpy's BLAS (real processes, checked
through /proc)."""

from __future__ import annotations

import concurrent.futures
import contextlib
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from server.aligner import AlignProcess

from .harness import file_server, playing_page, wait_for


def _threads(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/task"))


def _policies(pid: int) -> set[int]:
    """The scheduling policy of each of the process's threads."""
    return {os.sched_getscheduler(int(tid)) for tid in os.listdir(f"/proc/{pid}/task")}


def _environ(pid: int) -> list[bytes]:
    return Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="one core: BLAS starts no thread anyway")
def test_the_alignment_process_runs_idle_niced_with_one_thread():
    own = os.getpriority(os.PRIO_PROCESS, 0)
    before = os.environ.get("OPENBLAS_NUM_THREADS")
    counts = {}
    for threads in (1, None):
        idle = threads == 1
        aligner = AlignProcess(nice=10, threads=threads, idle=idle)
        aligner.warm()
        try:
            pid = aligner.pid
            assert pid is not None and pid != os.getpid()
            assert os.getpriority(os.PRIO_PROCESS, pid) == min(19, own + 10)
            # Every thread, those OpenCV and OpenBLAS start too, under the process's policy.
            assert _policies(pid) == {os.SCHED_IDLE if idle else os.SCHED_OTHER}
            counts[threads] = _threads(pid)
            if threads == 1:
                assert b"OPENBLAS_NUM_THREADS=1" in _environ(pid)
            # malloc keeps the large arrays' memory from job to job
            assert b"MALLOC_MMAP_THRESHOLD_=1073741824" in _environ(pid)
        finally:
            aligner.close()
    # numpy's OpenBLAS starts a thread per further core as it loads, unless told otherwise.
    assert counts[1] < counts[None]
    assert os.environ.get("OPENBLAS_NUM_THREADS") == before  # the service's own is untouched
    assert "MALLOC_MMAP_THRESHOLD_" not in os.environ


@contextlib.contextmanager
def _every_core_busy() -> Iterator[None]:
    """A busy loop at the service's own priority on every core, as a stream that leaves no
    core idle would."""
    loops = [
        subprocess.Popen([sys.executable, "-c", "while True: pass"])
        for _ in range(os.cpu_count() or 1)
    ]
    try:
        yield
    finally:
        for loop in loops:
            loop.kill()
            loop.wait()


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="no SCHED_IDLE on this system")
def test_an_alignment_starved_under_sched_idle_is_run_again_niced(carpark, tmp_path):
    """With every core busy the SCHED_IDLE process gets next to nothing; after the timeout
    the job runs again in a niced process, which answers."""
    aligner = AlignProcess(nice=10, threads=1, idle=True, idle_timeout_s=1.0)
    aligner.warm()
    try:
        with concurrent.futures.ThreadPoolExecutor(1) as pool, _every_core_busy():
            job = pool.submit(aligner.run, [carpark], str(tmp_path / "model.npz"))
            # The niced process then aligns with the cores free again (else ~30 s here).
            wait_for(lambda: aligner.fallback, 30, "the fallback from SCHED_IDLE", 0.1)
        result = job.result(timeout=120)
        assert "error" not in result, result
        assert (tmp_path / "model.npz").is_file()
        assert "got under 10% of a core for 1 s under SCHED_IDLE" in aligner.fallback
        assert _policies(aligner.pid) == {os.SCHED_OTHER}  # niced from now on
        assert os.getpriority(os.PRIO_PROCESS, aligner.pid) == min(
            19, os.getpriority(os.PRIO_PROCESS, 0) + 10
        )
    finally:
        aligner.close()


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="no SCHED_IDLE on this system")
def test_an_alignment_longer_than_the_timeout_that_gets_a_core_stays_idle(carpark, tmp_path):
    """Slow is not starved: the carpark pair takes over the 0.3 s timeout to align, on a
    core nothing else wants, and its process stays under SCHED_IDLE."""
    aligner = AlignProcess(nice=10, threads=1, idle=True, idle_timeout_s=0.3)
    aligner.warm()
    try:
        result = aligner.run([carpark], str(tmp_path / "model.npz"))
        assert "error" not in result, result
        assert result["stats"]["seconds"] > 0.3  # the timeout passed while it aligned
        assert aligner.fallback is None
        assert _policies(aligner.pid) == {os.SCHED_IDLE}
    finally:
        aligner.close()


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="no SCHED_IDLE on this system")
def test_an_alignment_process_starved_as_it_starts_is_started_niced():
    """With every core busy the SCHED_IDLE child gets next to no CPU to import Python and
    OpenCV with (half a second of it on a free core): its start times out after 1 s and the
    process is started niced instead."""
    aligner = AlignProcess(nice=10, threads=1, idle=True, idle_timeout_s=1.0)
    try:
        with concurrent.futures.ThreadPoolExecutor(1) as pool, _every_core_busy():
            started = pool.submit(aligner.warm)
            wait_for(lambda: aligner.fallback, 30, "the fallback from SCHED_IDLE", 0.1)
        started.result(timeout=60)
        assert "did not start within 1 s under SCHED_IDLE" in aligner.fallback
        assert aligner.pid is not None and _policies(aligner.pid) == {os.SCHED_OTHER}
    finally:
        aligner.close()


@pytest.mark.slow
@pytest.mark.browser
def test_status_and_metrics_give_each_stage_its_cost(tmp_path, carpark_videos):
    server = file_server(tmp_path, carpark_videos)
    with playing_page(server, 30):

        def encoded() -> dict | None:
            status = server.status()
            vp8 = status["stages"]["encode"].get("VP8")
            return status if vp8 and vp8["ms_p50"] else None

        status = wait_for(encoded, 30, "encoded frames")
        stages = status["stages"]
        for stage in ("decode", "resample"):
            for camera in ("ff", "df"):
                ms = stages[stage][camera]
                # Files decode with frame threads: the decode figure is the wait, at times ~0.
                assert ms["ms_p50"] is not None and ms["ms_p95"] >= ms["ms_p50"], (stage, camera)
        assert all(stages["resample"][camera]["ms_p50"] > 0 for camera in ("ff", "df"))
        for stage in ("copy_in", "stitch", "output", "copy_out"):
            assert stages[stage]["ms_p50"] > 0, stage
        assert status["cameras"]["ff"]["codec"] == "h264"
        assert status["cameras"]["ff"]["frame_size"] == [640, 480]
        metrics = server.client.get("/metrics").text
        assert 'telestitch_stage_milliseconds{part="ff",quantile="0.5",stage="decode"}' in metrics
        assert 'telestitch_stage_milliseconds{part="VP8",quantile="0.95",stage="encode"}' in metrics
        assert 'telestitch_stage_milliseconds{part="",quantile="0.5",stage="stitch"}' in metrics
        process = status["alignment"]["process"]
        service = os.getpriority(os.PRIO_PROCESS, server.proc.pid)
        assert process["nice"] == min(19, service + 10) and process["threads"] == 1
        assert process["policy"] == "idle"  # SCHED_IDLE: a core only when the stream leaves one
