"""`telestitch bench serve` judges its own figures: every bound it prints is PASS or FAIL, and
one FAIL makes the command exit 1 (as bench align and bench stitch do)."""

from __future__ import annotations

import pytest

from bench import serve


def _figures(**changes) -> dict:
    """The figures of a run that met every bound (as `bench serve --json` writes them)."""
    r = {
        "size": [640, 480], "fps_in": 30, "codec": "VP8", "cores": 2, "seconds": 20,
        "output_size": [608, 720], "fps_outside_realign": [30, 30, 29, 30],
        "fps_mean": 29.9, "fps_min": 29, "fps_per_second": [30, 30, 29, 30],
        "server_fps": 30.0, "camera_fps": {"ff": 30, "df": 30},
        "stitch_ms_p50": 6.0, "stitch_ms_p95": 9.0, "latency_p50_ms": 40.0,
        "latency_p95_ms": 60.0, "latency_samples": 500, "pipeline_ms_p50": 15,
        "latency_p95_outside_realign_ms": 52.5,
        "pipeline_ms_p95": 20, "pair_skew_ms_p50": 1, "pair_skew_ms_p95": 2,
        "received_to_display_p50_ms": 10, "received_to_display_p95_ms": 15,
        "cpu_service_pct": 80, "cpu_browser_pct": 40, "cpu_share_pct": 60,
        "realign": {"http": 202, "in_use_s": 2.0, "align_s": 1.5, "align_cpu_s": 0.9,
                    "fps_min_during": 28,
                    "fps_during": [29, 28, 30],
                    "phases": {"collected": 0.03, "aligned": 1.71, "in_use": 1.85},
                    "process": {"pid": 7, "nice": 10, "policy": "idle", "threads": 1}},
    }  # fmt: skip
    for key, value in changes.items():
        if key in r["realign"]:
            r["realign"] = {**r["realign"], key: value}
        else:
            r[key] = value
    return r


def test_a_run_within_every_bound_passes(capsys):
    assert serve.report(_figures()) is True
    out = capsys.readouterr().out
    assert "FAIL" not in out
    assert "steps ended at (s after it started): collected 0.03, aligned 1.71, in_use 1.85" in out
    assert "stitching.align 1.50 s (0.90 s of CPU) (in the alignment process: policy idle," in out


@pytest.mark.parametrize(
    "missed",
    [
        {"fps_outside_realign": [30, 30, 20, 30]},  # a second below 28 fps
        {"latency_p95_ms": 95.0},
        {"in_use_s": 3.5},  # the new model in use too late
        {"in_use_s": None},  # never
        {"fps_min_during": 12},
    ],
)
def test_one_missed_bound_fails_the_run(capsys, missed):
    assert serve.report(_figures(**missed)) is False
    assert "FAIL" in capsys.readouterr().out


def test_with_several_viewers_each_one_is_held_to_the_bounds(capsys):
    good = {
        "fps_mean": 30.0, "fps_min": 29, "latency_p50_ms": 40.0, "latency_p95_ms": 60.0,
        "latency_samples": 300,
    }  # fmt: skip
    assert serve.report(_figures(viewer_count=2, viewers=[good, good])) is True
    capsys.readouterr()
    for missed in ({"fps_mean": 25.0}, {"latency_p95_ms": 95.0}, {"latency_p95_ms": None}):
        assert serve.report(_figures(viewer_count=2, viewers=[good, {**good, **missed}])) is False
        assert "FAIL" in next(ln for ln in capsys.readouterr().out.splitlines() if "viewer 2" in ln)


def test_several_sizes_are_tabled_and_each_ones_cpu_held_to_the_720p_runs(capsys):
    """The 1080p run's service CPU within 1.3x of the 1280x720 run's in the same invocation."""
    small = _figures(size=[640, 480], cpu_service_pct=50)
    ref = _figures(size=[1280, 720], cpu_service_pct=80)
    assert serve.compare_sizes([small, ref, _figures(size=[1920, 1080], cpu_service_pct=100)])
    out = capsys.readouterr().out
    assert "| 1920x1080 |" in out and "1.25x 1280x720 [PASS" in out
    assert not serve.compare_sizes([ref, _figures(size=[1920, 1080], cpu_service_pct=110)])
    assert "1.38x 1280x720 [FAIL" in capsys.readouterr().out
    # Without a 1280x720 run there is nothing to hold it to, and the smaller size is not.
    assert serve.compare_sizes([small, _figures(size=[1920, 1080], cpu_service_pct=300)])


def test_the_report_says_the_conditions_decoding_and_stages(capsys):
    stages = {
        "decode": {"ff": {"ms_p50": 2.0, "ms_p95": 3.0}, "df": {"ms_p50": 2.1, "ms_p95": 3.1}},
        "stitch": {"ms_p50": 5.0, "ms_p95": 7.0},
        "encode": {"VP8": {"ms_p50": 4.0, "ms_p95": 6.0}},
    }
    decoding = {
        "codec": "mjpeg", "decoder": "libjpeg-turbo", "lowres": 1, "decoded_size": [960, 540],
        "frame_size": [640, 360],
    }  # fmt: skip
    figures = _figures(
        camera_codec="mjpeg", settings={"align_nice": "0"}, load_before=1.5, load_after=1.7,
        stages=stages, camera_decoding={"ff": decoding},
    )  # fmt: skip
    assert serve.report(figures) is True
    out = capsys.readouterr().out
    assert "mjpeg clips, align_nice=0, load average 1.5 before, 1.7 after" in out
    assert "mjpeg (libjpeg-turbo), lowres 1: decoded 960x540, handed on at 640x360" in out
    assert "decode ff 2.0/3.0" in out and "stitch 5.0/7.0" in out and "encode VP8 4.0/6.0" in out
