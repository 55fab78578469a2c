"""``telestitch bench drive``: realignment from several frame pairs taken along a drive.

The two cameras are rigid on the robot, so every frame pair taken while it drives obeys the
one warp, and together the pairs cover floor texture that one frame lacks. For each rig (by
default those whose floor is plain in the overlap) and each seed, the true alignment error
(``quality.alignment_errors`` at the first pose: RMSE and p90, in DF pixels at the local
scale of its map) of a model aligned on the first pair alone, against one aligned on
``--frames`` pairs taken along a straight drive of ``--metres`` (``stitching.align``'s
``more_pairs``), and both alignments' seconds. Every view goes through a camera response of
its own (exposure, white balance, noise, JPEG: ``scenes.camera``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from stitching import quality
from stitching.align import align
from stitching.errors import AlignmentError

#: Seconds one pair may take, and each further pair (the acceptance bounds).
ONE_PAIR_S = 2.0
PER_EXTRA_PAIR_S = 0.3


@dataclass
class Result:
    """One rig and seed: true error (px) and seconds for one pair and for ``pairs``."""

    rig: str
    seed: int
    pairs: int
    one: tuple[float, float, float] | str  # (RMSE, p90, seconds), or the AlignmentError
    many: tuple[float, float, float] | str

    def fast_enough(self) -> bool:
        limits = (ONE_PAIR_S, ONE_PAIR_S + PER_EXTRA_PAIR_S * (self.pairs - 1))
        return all(
            not isinstance(r, str) and r[2] <= limit
            for r, limit in zip((self.one, self.many), limits, strict=True)
        )


def drive_pairs(rig, frames: int, metres: float, seed: int):
    """``frames`` rendered pairs of ``rig`` at poses evenly spaced along ``metres`` straight
    ahead of the start pose, each view through a random camera response; the first pair's
    truth (true FF and DF pixel of each point both see)."""
    from stitching.scenes import Pose, Renderer, render_pair
    from stitching.scenes.camera import random_response

    renderer = Renderer(rig)
    rng = np.random.default_rng(seed)
    ff_camera, df_camera = random_response(rng, max_ev=0.0), random_response(rng)
    step = metres / max(1, frames - 1)
    images, truth = [], None
    for i in range(frames):
        pair = render_pair(rig, Pose(x=i * step), renderer=renderer)
        truth = truth or (pair.truth_ff, pair.truth_df)
        images.append((ff_camera.apply(pair.ff, rng), df_camera.apply(pair.df, rng)))
    return images, truth


def _error(pairs, truth) -> tuple[float, float, float] | str:
    t0 = time.perf_counter()
    try:
        model = align(*pairs[0], more_pairs=pairs[1:])
    except AlignmentError as exc:
        return str(exc)[:70]
    seconds = time.perf_counter() - t0
    errors = quality.alignment_errors(model, *truth)
    errors = errors[np.isfinite(errors)]
    return float(np.sqrt(np.mean(errors**2))), float(np.percentile(errors, 90)), seconds


def measure(rig_name: str, frames: int, metres: float, seed: int) -> Result:
    from stitching.scenes import RIGS

    pairs, truth = drive_pairs(RIGS[rig_name], frames, metres, seed)
    return Result(rig_name, seed, frames, _error(pairs[:1], truth), _error(pairs, truth))


def _cell(r: tuple[float, float, float] | str) -> str:
    if isinstance(r, str):
        return f"{'failed':>24s}"
    return f"{r[0]:7.2f} {r[1]:7.2f} {r[2]:7.2f} s"


def main(args) -> int:
    from stitching.scenes import RIGS

    cv2.setNumThreads(1)
    names = args.rig or [n for n in RIGS if "plain" in n]
    unknown = [n for n in names if n not in RIGS]
    if unknown:
        print(f"unknown rig(s) {', '.join(unknown)}; known: {', '.join(RIGS)}")
        return 2
    print(
        f"telestitch bench drive: true error (px, RMSE and p90) at the first pose of a model "
        f"from 1 pair and from {args.frames} pairs along a {args.metres:g} m drive; one core; "
        f"bounds {ONE_PAIR_S:g} s for one pair, + {PER_EXTRA_PAIR_S:g} s per extra pair"
    )
    head = f"{'rig':32s} {'seed':>4s}  {'1 pair: rmse':>12s} {'p90':>7s} {'time':>9s}   "
    head += f"{args.frames} pairs: rmse {'p90':>7s} {'time':>9s}  ok"
    print(head)
    print("-" * len(head))
    ok = True
    for name in names:
        for seed in range(args.seeds):
            r = measure(name, args.frames, args.metres, seed)
            fine = r.fast_enough()
            ok &= fine
            print(
                f"{name:32s} {seed:4d}  {_cell(r.one)}   {_cell(r.many)}  {'yes' if fine else 'NO'}"
            )
            for label, outcome in (("1 pair", r.one), (f"{r.pairs} pairs", r.many)):
                if isinstance(outcome, str):
                    print(f"{'':38s}{label}: {outcome}")
    return 0 if ok else 1


def add_command(bench_subparsers) -> None:
    p = bench_subparsers.add_parser(
        "drive", help="realignment from frame pairs along a drive: true error, 1 pair vs N"
    )
    p.add_argument("--rig", action="append", help="only this rig (default: the plain floors)")
    p.add_argument("--frames", type=int, default=10, help="frame pairs along the drive")
    p.add_argument("--metres", type=float, default=1.0, help="length of the straight drive")
    p.add_argument("--seeds", type=int, default=3, help="camera-response seeds per rig")
    p.set_defaults(func=main)
