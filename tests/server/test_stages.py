"""What each frame costs, stage by stage, in ``/api/status`` and ``/metrics`` (a real service
with a real Chromium viewer, so that the encoder runs); and the alignment process behind the
stream: under SCHED_IDLE, niced, with one thread for numpy's BLAS (real processes, checked
through /proc)."""

from __future__ import annotations

import os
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
        finally:
            aligner.close()
    # numpy's OpenBLAS starts a thread per further core as it loads, unless told otherwise.
    assert counts[1] < counts[None]
    assert os.environ.get("OPENBLAS_NUM_THREADS") == before  # the service's own is untouched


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
