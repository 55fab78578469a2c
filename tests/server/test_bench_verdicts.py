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
        "pipeline_ms_p95": 20, "pair_skew_ms_p50": 1, "pair_skew_ms_p95": 2,
        "received_to_display_p50_ms": 10, "received_to_display_p95_ms": 15,
        "cpu_service_pct": 80, "cpu_browser_pct": 40, "cpu_share_pct": 60,
        "realign": {"http": 202, "in_use_s": 2.0, "align_s": 1.5, "fps_min_during": 28,
                    "fps_during": [29, 28, 30]},
    }  # fmt: skip
    for key, value in changes.items():
        if key in r["realign"]:
            r["realign"] = {**r["realign"], key: value}
        else:
            r[key] = value
    return r


def test_a_run_within_every_bound_passes(capsys):
    assert serve.report(_figures()) is True
    assert "FAIL" not in capsys.readouterr().out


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
