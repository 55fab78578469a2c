"""``telestitch bench align``: alignment quality on the ground-truth rigs, ours beside references.

Every rig is rendered once; each of ``--seeds`` runs then gives its FF and DF a camera of its
own (exposure +-1 EV, white balance, read and shot noise, JPEG: ``scenes.camera``). Per rig and
run: RMSE and p90 of the scale-normalised alignment error over every true correspondence,
the far-field anisotropy of FF and DF, FF's tilt and scale far from the overlap, coverage
and folded share (det J <= 0) of both images, seconds, and the model's own held-out error
estimate beside the true error. The bounds must hold on every run. References on the first
run, on the same putative matches: one global homography (SIFT + MAGSAC) and plain APAP
(Moving DLT without integration).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from stitching import quality
from stitching.align import Aligner
from stitching.errors import AlignmentError
from stitching.images import read_image, valid_mask
from stitching.integration import IntegratedWarp

#: The acceptance bounds, printed beside the figures.
BOUNDS = {
    "rmse": 1.5,
    "p90": 2.0,
    "aniso": 0.15,
    "coverage": 0.98,
    "folded": 0.002,
    "tilt": 10.0,
    "seconds": 2.0,
}


@dataclass
class Row:
    rig: str
    method: str
    rmse: float = float("nan")
    p90: float = float("nan")
    lost: float = float("nan")  # share of true pairs that miss the canvas
    aniso_ff: float = float("nan")
    aniso_df: float = float("nan")
    ff_scale: float = float("nan")
    ff_tilt: float = float("nan")
    cov_ff: float = float("nan")
    cov_df: float = float("nan")
    fold_ff: float = float("nan")
    fold_df: float = float("nan")
    ff_above: bool = False
    seconds: float = float("nan")
    holdout_rms: float = float("nan")
    holdout_p90: float = float("nan")
    seed: int = 0
    error: str = ""

    def passes(self) -> bool:
        return (
            not self.error
            and self.rmse <= BOUNDS["rmse"]
            and self.p90 <= BOUNDS["p90"]
            and self.aniso_ff <= BOUNDS["aniso"]
            and self.aniso_df <= BOUNDS["aniso"]
            and min(self.cov_ff, self.cov_df) >= BOUNDS["coverage"]
            and max(self.fold_ff, self.fold_df) <= BOUNDS["folded"]
            and abs(self.ff_tilt) <= BOUNDS["tilt"]
            and 0.8 <= self.ff_scale <= 1.25
            and self.ff_above
            and self.seconds <= BOUNDS["seconds"]
        )


def measure(rig_name: str, method: str, mapper, pair, seconds: float, seed: int = 0) -> Row:
    err = quality.alignment_errors(mapper, pair.truth_ff, pair.truth_df)
    finite = err[np.isfinite(err)]
    ff_far = quality.far_field(mapper, "ff", pair.ff_valid, pair.truth_ff)
    df_far = quality.far_field(mapper, "df", pair.df_valid, pair.truth_df)
    ff_c = mapper.map_points("ff", quality.valid_points(pair.ff_valid, 8))
    df_c = mapper.map_points("df", quality.far_field_points(pair.df_valid, pair.truth_df, 8))
    above = bool(np.nanmean(ff_c[:, 1]) < np.nanmean(df_c[:, 1])) if len(df_c) else True
    return Row(
        rig_name,
        method,
        rmse=float(np.sqrt(np.mean(finite**2))) if len(finite) else float("nan"),
        p90=float(np.percentile(finite, 90)) if len(finite) else float("nan"),
        lost=float(1 - len(finite) / max(len(err), 1)),
        aniso_ff=ff_far.anisotropy,
        aniso_df=df_far.anisotropy,
        ff_scale=ff_far.scale,
        ff_tilt=ff_far.tilt_deg,
        cov_ff=quality.coverage(mapper, "ff", pair.ff_valid),
        cov_df=quality.coverage(mapper, "df", pair.df_valid),
        fold_ff=quality.folded_share(mapper, "ff", pair.ff_valid),
        fold_df=quality.folded_share(mapper, "df", pair.df_valid),
        ff_above=above,
        seconds=seconds,
        holdout_rms=getattr(mapper, "stats", {}).get("holdout_px", {}).get("rms", float("nan")),
        holdout_p90=getattr(mapper, "stats", {}).get("holdout_px", {}).get("p90", float("nan")),
        seed=seed,
    )


def references(rig_name: str, pair, aligner: Aligner) -> list[Row]:
    """The global-homography and plain-APAP rows, on our putative matches."""
    ff_valid, df_valid = valid_mask(pair.ff), valid_mask(pair.df)
    try:
        matches, selection = aligner.match(pair.ff, pair.df, ff_valid, df_valid)
    except AlignmentError as exc:
        return [Row(rig_name, m, error=str(exc)[:60]) for m in ("global H (MAGSAC)", "APAP (MDLT)")]
    ff_size = pair.ff.shape[1::-1]
    df_size = pair.df.shape[1::-1]
    rows = []
    t = time.perf_counter()
    reference = quality.global_homography(matches, ff_size, df_size)
    seconds = time.perf_counter() - t
    if reference is None:
        rows.append(Row(rig_name, "global H (MAGSAC)", error="MAGSAC found no homography"))
    else:
        rows.append(measure(rig_name, "global H (MAGSAC)", reference, pair, seconds))
    inl = matches.subset(selection.mask)
    t = time.perf_counter()
    # weight="none": w = 1 everywhere, FF stays the identity.
    apap = quality.MeshPair(
        *IntegratedWarp(weight="none").build(inl.df, inl.ff, None, df_size, ff_size, df_valid)
    )
    seconds = time.perf_counter() - t
    rows.append(measure(rig_name, "APAP (MDLT)", apap, pair, seconds))
    return rows


def through_cameras(clean, seed: int):
    """The rendered ``clean`` pair as two cameras of seed ``seed`` deliver it: FF at its own
    exposure, DF within +-1 EV of it, each with its white balance, noise and JPEG
    (:func:`stitching.scenes.camera.random_response`)."""
    from stitching.scenes.camera import random_response

    rng = np.random.default_rng(seed)
    return replace(
        clean,
        ff=random_response(rng, max_ev=0.0).apply(clean.ff, rng),
        df=random_response(rng).apply(clean.df, rng),
    )


def run(
    rig_names: list[str] | None = None,
    seeds: int = 5,
    paper: bool = True,
    references_too: bool = True,
) -> list[Row]:
    """Rows of every rig x seed for telestitch (and, on seed 0, the paper's integration and
    the references)."""
    from stitching.scenes import RIGS, Renderer, render_pair

    rows: list[Row] = []
    for name in rig_names or list(RIGS):
        clean = render_pair(RIGS[name], renderer=Renderer(RIGS[name]))
        for seed in range(seeds):
            pair = through_cameras(clean, seed)
            methods = [("telestitch", Aligner())]
            if paper and seed == 0:
                methods.append(
                    ("paper eqs. 8-9", Aligner(warp=IntegratedWarp(far="global", weight="u-axis")))
                )
            for label, aligner in methods:
                t = time.perf_counter()
                try:
                    model = aligner.align(pair.ff, pair.df)
                except AlignmentError as exc:
                    rows.append(Row(name, label, seed=seed, error=str(exc)[:60]))
                    continue
                rows.append(measure(name, label, model, pair, time.perf_counter() - t, seed))
            if references_too and seed == 0:
                rows.extend(references(name, pair, Aligner()))
    return rows


def format_rows(rows: list[Row]) -> str:
    head = (
        f"{'rig':<31}{'method':<18}{'seed':>4}{'RMSE':>7}{'p90':>7}{'hold':>6}{'lost':>6}"
        f"{'anisoFF':>8}{'anisoDF':>8}{'FFscale':>8}{'FFtilt':>7}{'covFF':>6}{'covDF':>6}"
        f"{'fold%FF':>8}{'fold%DF':>8}{'FFup':>5}{'sec':>6}  ok"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        start = f"{r.rig:<31}{r.method:<18}{r.seed:>4}"
        if r.error:
            lines.append(f"{start}  failed: {r.error}")
            continue
        ok = "PASS" if r.passes() else ("-" if r.method != "telestitch" else "FAIL")
        lines.append(
            f"{start}{r.rmse:7.2f}{r.p90:7.2f}{r.holdout_rms:6.2f}{r.lost:6.2f}"
            f"{r.aniso_ff:8.3f}{r.aniso_df:8.3f}{r.ff_scale:8.2f}{r.ff_tilt:7.1f}{r.cov_ff:6.3f}"
            f"{r.cov_df:6.3f}{100 * r.fold_ff:8.2f}{100 * r.fold_df:8.2f}"
            f"{'yes' if r.ff_above else 'no':>5}{r.seconds:6.2f}  {ok}"
        )
    lines.append(
        "bounds: RMSE<=1.5 px, p90<=2.0 px, aniso<=0.15, coverage>=0.98, folded<=0.2 %, "
        "|FF tilt|<=10 deg, FF scale 0.8-1.25, FF above DF, align<=2.0 s (one core); "
        "hold = the model's own held-out error estimate (RMS px)"
    )
    return "\n".join(lines)


def format_summary(rows: list[Row]) -> str:
    """Per rig: runs that pass every bound, and the self-estimated against the true error."""
    ours = [r for r in rows if r.method == "telestitch"]
    lines = [
        f"{'rig':<31}{'pass':>6}{'worst RMSE':>11}{'worst p90':>10}"
        f"  {'true RMSE / held-out RMS per seed (* = true > 1 px and not within 2x)'}"
    ]
    for name in dict.fromkeys(r.rig for r in ours):
        runs = [r for r in ours if r.rig == name]
        passed = sum(r.passes() for r in runs)
        worst = max((r.rmse for r in runs if not r.error), default=float("nan"))
        worst90 = max((r.p90 for r in runs if not r.error), default=float("nan"))
        pairs = " ".join(
            "error" if r.error else f"{r.rmse:.2f}/{r.holdout_rms:.2f}{'*' if disagrees(r) else ''}"
            for r in runs
        )
        lines.append(f"{name:<31}{passed:>3}/{len(runs):<2}{worst:11.2f}{worst90:10.2f}  {pairs}")
    total = sum(r.passes() for r in ours)
    lines.append(f"all rigs: {total}/{len(ours)} runs pass")
    return "\n".join(lines)


def disagrees(row: Row) -> bool:
    """Where the true error is over 1 px, the estimate must be within a factor of 2 of it."""
    if row.error or row.rmse <= 1.0:
        return False
    return not (row.rmse / 2 <= row.holdout_rms <= 2 * row.rmse)


def main(args) -> int:
    # Acceptance is for one core: pin the process and OpenCV's thread pool to it.
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    cv2.setNumThreads(1)
    rows = run(args.rig or None, args.seeds, paper=not args.no_paper)
    print(format_rows(rows))
    print()
    print(format_summary(rows))
    if args.pairs and args.pairs.is_dir():
        print("\nreal pairs (640 px wide): NCC of the warped images over the overlap")
        print(f"{'pair':<12}{'telestitch':>12}  global H (MAGSAC)")
        for name, ours, reference in real_pairs(args.pairs):
            print(f"{name:<12}{ours:>12}  {reference}")
    ours = [r for r in rows if r.method == "telestitch"]
    return 0 if all(r.passes() and not disagrees(r) for r in ours) else 1


def add_command(bench_subparsers) -> None:
    p = bench_subparsers.add_parser(
        "align", help="alignment accuracy and shape on ground-truth rigs"
    )
    p.add_argument("--rig", action="append", help="only this rig (repeatable)")
    p.add_argument("--seeds", type=int, default=5, help="camera-response seeds per rig")
    p.add_argument("--no-paper", action="store_true", help="skip the paper-integration row")
    p.add_argument(
        "--pairs",
        type=Path,
        default=Path(__file__).resolve().parents[1] / "tests" / "data" / "pairs",
        help="folder of the real image pairs (default: the checkout's tests/data/pairs)",
    )
    p.set_defaults(func=main)


REAL_PAIRS = (
    ("football", "football_a.jpg", "football_b.jpg"),
    ("railtracks", "railtracks_a.jpg", "railtracks_b.jpg"),
    ("carpark", "carpark_a.jpg", "carpark_b.jpg"),
    ("fusion", "fusion_front.jpg", "fusion_back.jpg"),
)


def real_pairs(folder, only: str | None = None) -> list[tuple[str, str, str]]:
    """(pair, ours, global H) NCC over the overlap for the real pairs in ``folder``
    (or only the pair named ``only``)."""
    out = []
    for name, a, b in REAL_PAIRS:
        if not (folder / a).is_file() or only not in (None, name):
            continue
        ff, df = (_resized(read_image(folder / f)) for f in (a, b))
        try:
            ours, reference = quality.overlap_ncc_against_global_homography(ff, df)
        except AlignmentError as exc:
            out.append((name, f"AlignmentError: {str(exc)[:70]}", "-"))
            continue
        global_text = "no global homography" if reference is None else f"{reference:.3f}"
        out.append((name, f"{ours:.3f}", global_text))
    return out


def _resized(image: np.ndarray, width: int = 640) -> np.ndarray:
    scale = width / image.shape[1]
    return cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
