"""``telestitch bench stitch``: per-frame speed of the Stitcher and the seam's temporal jitter.

For each rig and input size (640x480 rendered; 1280x720 by upscaling the rendered views --
the alignment is re-estimated on the upscaled pair): the median ms per ``Stitcher.stitch``
call on one core (``cv2.setNumThreads(1)``) on consecutive frames, fps, the median of one
full-canvas ``cv2.remap`` of the DF image measured in blocks alternating with the stitch calls
(same run, same load), their ratio, the median of one full-canvas remap through a
cache-friendly map (a plain scaling of the DF image: the fastest any warp can be, the floor of
a warp-based stitcher) and the stitch's ratio to it, the stitch's median right after a remap
block (cold caches), each stage's share of the stitch time, and the seam jitter
(docs/design.md: pixels whose seam label flips between consecutive frames, per canvas column,
mean over frames) on the noisy moving-obstacle sequence with and without the temporal term (eq. 14).
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from stitching import quality
from stitching.align import align
from stitching.commands import size_arg
from stitching.errors import AlignmentError
from stitching.images import fit_size
from stitching.stitcher import DEFAULT_TEMPORAL_WEIGHT, STAGES, Stitcher

#: The stitcher's acceptance bounds: ms per call, ratio to a full-canvas remap, jitter.
BOUNDS = {"ms_640": 6.0, "ratio": 2.5, "ms_1280": 20.0, "jitter": 1.0, "jitter_ratio": 1 / 3}
#: The stitch's ratio to the cache-friendly remap (the floor), on the demo rig at 640x480.
FLOOR_RATIO = 2.5
PAPER_FPS = 15.0  # the paper, 640x480, i5-2410M laptop
SIZES = ((640, 480), (1280, 720))
DEFAULT_RIG = "pano_level"


@dataclass
class Row:
    rig: str
    size: tuple[int, int]
    canvas: tuple[int, int] = (0, 0)
    ms: float = float("nan")
    cpu_ms: float = float("nan")  # thread CPU time per call (less sensitive to other load)
    cold_ms: float = float("nan")  # right after a block of full-canvas remaps
    remap_ms: float = float("nan")
    floor_ms: float = float("nan")  # full-canvas remap through a plain scaling map
    runs_ms: list = field(default_factory=list)  # the median of every repeat
    shares: dict = field(default_factory=dict)
    video: tuple[int, int] | None = None  # canvas scaled to the video size (--video)
    video_ms: float = float("nan")
    video_remap_ms: float = float("nan")
    jitter_t: float = float("nan")
    jitter_free: float = float("nan")
    error: str = ""

    @property
    def fps(self) -> float:
        return 1e3 / self.ms if self.ms > 0 else float("nan")

    @property
    def ratio(self) -> float:
        return self.ms / self.remap_ms

    @property
    def floor_ratio(self) -> float:
        return self.ms / self.floor_ms

    def passes(self) -> bool:
        if self.error:
            return False
        ok_speed = (
            self.ms <= BOUNDS["ms_640"] and self.ratio <= BOUNDS["ratio"]
            if self.size == (640, 480)
            else self.ms <= BOUNDS["ms_1280"]
        )
        if self.rig == DEFAULT_RIG and self.size == (640, 480):
            ok_speed &= self.floor_ratio <= FLOOR_RATIO
        ok_jitter = (
            self.jitter_t <= BOUNDS["jitter"]
            and self.jitter_t <= BOUNDS["jitter_ratio"] * self.jitter_free
        )
        return ok_speed and ok_jitter


def obstacle_frames(rig, n_frames: int, noise_sigma: float, seed: int):
    """The noisy moving-obstacle sequence of ``stitching.scenes`` as a list of (ff, df)."""
    from stitching.scenes import moving_obstacle_sequence

    return list(
        moving_obstacle_sequence(rig, n_frames=n_frames, noise_sigma=noise_sigma, seed=seed)
    )


def _resize(pair, size):
    if pair[0].shape[1::-1] == tuple(size):
        return pair
    return tuple(cv2.resize(im, size, interpolation=cv2.INTER_LINEAR) for im in pair)


#: Stitch and remap calls alternate in blocks of this many: both are timed in the same run
#: (same load), and the stitch runs as it does in use, one frame after another.
BLOCK = 10


@dataclass
class Timing:
    """Medians of one timing run, in seconds; ``stages`` sums each stage over the run."""

    stitch: float
    cpu: float  # thread CPU time per stitch call (less sensitive to other load)
    cold: float  # the first stitch call after a block of full-canvas remaps
    remap: float
    floor: float  # full-canvas remap through a plain scaling map (cache-friendly)
    stages: dict


def scaling_maps(canvas: tuple[int, int], image: tuple[int, int]):
    """Fixed-point remap tables (as the stitcher's) that stretch an ``image``-sized picture
    over the whole ``canvas`` (both (width, height), px): pixel centres to pixel centres,
    x' = (x + 0.5) w_i / w_c - 0.5. Neighbouring canvas pixels read neighbouring image pixels
    in order, so the remap streams through memory: the fastest a full-canvas warp can be."""
    (cw, ch), (iw, ih) = canvas, image
    mx = np.broadcast_to(((np.arange(cw) + 0.5) * iw / cw - 0.5).astype(np.float32), (ch, cw))
    my = np.broadcast_to(
        ((np.arange(ch) + 0.5) * ih / ch - 0.5).astype(np.float32)[:, None], (ch, cw)
    )
    return cv2.convertMaps(np.ascontiguousarray(mx), np.ascontiguousarray(my), cv2.CV_16SC2)


def time_stitch(model, seq, calls: int, repeat: int, temporal_weight: float):
    """Best of ``repeat`` runs of ``calls`` stitch calls on consecutive frames of ``seq``, in
    blocks of :data:`BLOCK` alternating with as many full-canvas remaps of the DF image
    through the model's DF tables and as many through :func:`scaling_maps`: (the best run's
    :class:`Timing`, every run's median stitch s). A remap block leaves the caches full of
    its 12-17 MB of tables and canvas, so each block's first stitch call is timed apart as
    the cold one."""
    st = Stitcher(model, temporal_weight=temporal_weight)
    mx, my = model.float_maps("df")
    m1, m2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
    w, h = model.canvas_size
    f1, f2 = scaling_maps((w, h), seq[0][1].shape[1::-1])
    canvas = np.empty((h, w, 3), np.uint8)

    def remap(df, maps) -> float:
        t0 = time.perf_counter()
        cv2.remap(df, *maps, cv2.INTER_LINEAR, dst=canvas, borderMode=cv2.BORDER_CONSTANT)
        return time.perf_counter() - t0

    for ff, df in seq[:5]:  # warm-up
        st.stitch(ff, df)
        remap(df, (m1, m2))
        remap(df, (f1, f2))
    clock, cpu = time.perf_counter, time.thread_time
    best, runs = None, []
    for _ in range(repeat):
        t_stitch, t_cpu, t_cold, t_remap, t_floor = [], [], [], [], []
        stages = dict.fromkeys(STAGES, 0.0)
        for b0 in range(0, calls, BLOCK):
            block = range(b0, min(calls, b0 + BLOCK))
            for k in block:
                ff, df = seq[k % len(seq)]
                c0 = cpu()
                t0 = clock()
                st.stitch(ff, df)
                t1 = clock()
                c1 = cpu()
                t_stitch.append(t1 - t0)
                t_cpu.append(c1 - c0)
                if k == b0:
                    t_cold.append(t1 - t0)
                for s in STAGES:
                    stages[s] += st.timings[s]
            for k in block:
                t_remap.append(remap(seq[k % len(seq)][1], (m1, m2)))
            for k in block:
                t_floor.append(remap(seq[k % len(seq)][1], (f1, f2)))
        run = Timing(
            *(float(np.median(t)) for t in (t_stitch, t_cpu, t_cold, t_remap, t_floor)),
            stages=stages,
        )
        runs.append(run.stitch)
        if best is None or run.stitch < best.stitch:
            best = run
    return best, runs


def measure(
    rig_name: str,
    size,
    frames,
    clean,
    calls: int,
    temporal_weight: float,
    repeat: int = 1,
    video_max: tuple[int, int] | None = None,
) -> Row:
    """One row: speed (best of ``repeat`` runs of ``calls`` interleaved stitch + remap calls,
    each run's median) and jitter, for ``rig_name`` at input ``size``; with ``video_max``,
    also the speed on the canvas scaled to fit it (as the live service stitches)."""
    row = Row(rig_name, tuple(size))
    ff0, df0 = _resize(clean, size)
    try:
        # As given, not at align's 640 px working width: the 1280x720 pairs are the 640x480
        # renders stretched (pixels 1.5 times wider than tall, unlike any camera's), and
        # narrowed back to 640x360 room_wide_rot270 no longer aligns (5.5 px residual).
        model = align(ff0, df0, max_width=None)
    except AlignmentError as exc:
        row.error = f"alignment failed: {exc}"
        return row
    row.canvas = tuple(model.canvas_size)
    seq = [_resize(f, size) for f in frames]
    timing, runs = time_stitch(model, seq, calls, repeat, temporal_weight)
    row.ms, row.cpu_ms = 1e3 * timing.stitch, 1e3 * timing.cpu
    row.cold_ms, row.remap_ms = 1e3 * timing.cold, 1e3 * timing.remap
    row.floor_ms = 1e3 * timing.floor
    row.runs_ms = [1e3 * v for v in runs]
    total = sum(timing.stages.values())
    row.shares = {s: timing.stages[s] / total for s in STAGES}
    if video_max is not None:
        row.video = fit_size(row.canvas, video_max)
        small = model.scaled_to(row.video) if row.video != row.canvas else model
        video, _ = time_stitch(small, seq, calls, repeat, temporal_weight)
        row.video_ms, row.video_remap_ms = 1e3 * video.stitch, 1e3 * video.remap
    for temporal in (True, False):
        s2 = Stitcher(model, temporal=temporal, temporal_weight=temporal_weight)
        masks = []
        for ff, df in seq:
            s2.stitch(ff, df)
            masks.append(s2.seam_mask)
        j = quality.seam_jitter(masks)
        if temporal:
            row.jitter_t = j
        else:
            row.jitter_free = j
    return row


def print_table(rows: list[Row], calls: int, frames: int, repeat: int, load: tuple) -> None:
    print(
        f"telestitch bench stitch: one core (cv2.setNumThreads(1)); ms = best of {repeat} "
        f"run(s) of the median of {calls} stitch calls on consecutive frames, in blocks of "
        f"{BLOCK} alternating with as many full-canvas cv2.remap calls (remap: their median; "
        "cold: the median of each block's first stitch, right after the remaps); jitter over "
        f"{frames} noisy moving-obstacle frames; "
        f"load average {load[0]:.2f} before, {os.getloadavg()[0]:.2f} after, "
        f"{os.cpu_count()} cores"
    )
    head = (
        f"{'rig':18s} {'input':>9s} {'canvas':>9s} {'ms':>6s} {'cpu ms':>6s} {'cold':>6s} "
        f"{'fps':>6s} "
        f"{'remap':>6s} "
        f"{'ratio':>5s} {'floor':>6s} {'xflr':>5s}  "
        + " ".join(f"{s[:7]:>7s}" for s in STAGES)
        + f"  {'jit(t)':>6s} {'jit(0)':>6s} {'t/0':>5s}  ok"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        size = f"{r.size[0]}x{r.size[1]}"
        if r.error:
            print(f"{r.rig:18s} {size:>9s}  {r.error}")
            continue
        canvas = f"{r.canvas[0]}x{r.canvas[1]}"
        shares = " ".join(f"{100 * r.shares[s]:6.1f}%" for s in STAGES)
        jr = r.jitter_t / r.jitter_free if r.jitter_free > 0 else float("nan")
        print(
            f"{r.rig:18s} {size:>9s} {canvas:>9s} {r.ms:6.2f} {r.cpu_ms:6.2f} {r.cold_ms:6.2f} "
            f"{r.fps:6.1f} "
            f"{r.remap_ms:6.2f} "
            f"{r.ratio:5.2f} {r.floor_ms:6.2f} {r.floor_ratio:5.2f}  {shares}  "
            f"{r.jitter_t:6.3f} {r.jitter_free:6.3f} {jr:5.2f}  "
            f"{'yes' if r.passes() else 'NO'}"
        )
    for r in rows:
        if r.rig == DEFAULT_RIG and r.size == (640, 480) and not r.error:
            verdict = "PASS" if r.floor_ratio <= FLOOR_RATIO else "FAIL"
            print(
                f"the per-frame floor, {r.rig} {r.size[0]}x{r.size[1]}: stitch {r.ms:.2f} ms, "
                f"one full-canvas remap through a plain scaling {r.floor_ms:.2f} ms (in blocks "
                f"alternating with the stitch): {r.floor_ratio:.2f}x  "
                f"[{verdict} <= {FLOOR_RATIO:g}x]"
            )
    scaled = [r for r in rows if r.video is not None and not r.error]
    if scaled:
        print(
            "on the canvas scaled to the video (--video; the live service stitches straight "
            "at its output size; the ok column above stays on the model's own canvas):"
        )
        for r in scaled:
            print(
                f"  {r.rig:18s} {r.size[0]}x{r.size[1]:<4d} video {r.video[0]}x{r.video[1]}: "
                f"{r.video_ms:6.2f} ms ({1e3 / r.video_ms:5.1f} fps), remap {r.video_remap_ms:5.2f}"
                f" ms, ratio {r.video_ms / r.video_remap_ms:4.2f}"
            )
    if repeat > 1:
        for r in rows:
            if r.runs_ms:
                runs = ", ".join(f"{v:.2f}" for v in r.runs_ms)
                print(f"  {r.rig} {r.size[0]}x{r.size[1]} run medians (ms): {runs}")
    print(
        f"paper: {PAPER_FPS:.0f} fps at 640x480 (i5-2410M, whole pipeline); acceptance: "
        f"640x480 <= {BOUNDS['ms_640']:g} ms and <= {BOUNDS['ratio']:g}x remap ({DEFAULT_RIG}: "
        f"and <= {FLOOR_RATIO:g}x floor, the remap through a plain scaling), 1280x720 <= "
        f"{BOUNDS['ms_1280']:g} ms, jitter <= {BOUNDS['jitter']:g} px/column and <= 1/3 of "
        "the jitter without the temporal term"
    )


def main(args) -> int:
    from stitching.scenes import RIGS, render_pair

    cv2.setNumThreads(1)
    names = args.rig or [DEFAULT_RIG]
    if "all" in names:
        names = list(RIGS)
    unknown = [n for n in names if n not in RIGS]
    if unknown:
        print(f"unknown rig(s) {', '.join(unknown)}; known: {', '.join(RIGS)}")
        return 2
    sizes = args.size or SIZES
    rows = []
    load = os.getloadavg()
    for name in names:
        rig = RIGS[name]
        pair = render_pair(rig, noise_sigma=args.noise, seed=1)
        frames = obstacle_frames(rig, args.frames, args.noise, seed=0)
        for size in sizes:
            rows.append(
                measure(
                    name,
                    size,
                    frames,
                    (pair.ff, pair.df),
                    args.calls,
                    args.temporal_weight,
                    args.repeat,
                    args.video,
                )
            )
    print_table(rows, args.calls, args.frames, args.repeat, load)
    ok = all(r.passes() for r in rows)
    if args.offline:
        ok &= offline(args.offline, names[0])
    return 0 if ok else 1


def offline(frames: int, rig_name: str, min_fps: float = 30.0) -> bool:
    """``telestitch stitch`` end to end on a recorded ``frames``-frame 640x480 pair.

    Renders the robot turning slowly in ``rig_name`` to two H.264 files, aligns on the first
    frame pair (not timed), then times the whole command with ``--model``: decode, pairing,
    stitching and encode. Prints fps; True when it reaches ``min_fps``.
    """
    import tempfile
    from pathlib import Path

    from stitching import commands
    from stitching.scenes import RIGS, turning_sequence
    from stitching.video import VideoWriter

    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        first = None
        with (
            VideoWriter(d / "ff.mp4", (640, 480), 30) as wf,
            VideoWriter(d / "df.mp4", (640, 480), 30) as wd,
        ):
            for ff, df in turning_sequence(RIGS[rig_name], n_frames=frames, deg_per_frame=0.3):
                first = first or (ff, df)
                wf.write(ff)
                wd.write(df)
        align(*first).save(d / "model.npz")
        parser = argparse.ArgumentParser()
        commands.add_stitch_command(parser.add_subparsers())
        argv = ["stitch", "--ff", str(d / "ff.mp4"), "--df", str(d / "df.mp4")]
        argv += ["--model", str(d / "model.npz"), "-o", str(d / "fdf.mp4"), "--quiet"]
        args = parser.parse_args(argv)
        started = time.perf_counter()
        code = args.func(args)
        seconds = time.perf_counter() - started
    fps = frames / seconds
    print(
        f"offline telestitch stitch, {frames} frames 640x480 ({rig_name}), decode + stitch + "
        f"encode: {seconds:.2f} s = {fps:.1f} fps (need >= {min_fps:g}); exit code {code}"
    )
    return code == 0 and fps >= min_fps


def add_command(bench_subparsers) -> None:
    p = bench_subparsers.add_parser(
        "stitch", help="per-frame stitch speed (one core) and seam jitter"
    )
    p.add_argument(
        "--rig",
        action="append",
        help=f"rig to measure (repeatable, or 'all'; default {DEFAULT_RIG})",
    )
    p.add_argument(
        "--size",
        action="append",
        type=size_arg,
        help="input size WxH (repeatable; default 640x480 and 1280x720)",
    )
    p.add_argument("--frames", type=int, default=60, help="frames of the obstacle sequence")
    p.add_argument(
        "--offline",
        type=int,
        default=0,
        metavar="N",
        help="also time `telestitch stitch` end to end on an N-frame recorded pair (e.g. 300)",
    )
    p.add_argument(
        "--video",
        type=size_arg,
        metavar="WxH",
        help="also time the stitch on the canvas scaled to fit this video size (the live "
        "service's output, e.g. 1280x720)",
    )
    p.add_argument("--calls", type=int, default=200, help="timed stitch calls per run")
    p.add_argument(
        "--repeat",
        type=int,
        default=3,
        help="timing runs per row; the best run's medians are reported (default 3)",
    )
    p.add_argument("--noise", type=float, default=2.0, help="sensor noise sigma, grey levels")
    p.add_argument(
        "--temporal-weight",
        type=float,
        default=DEFAULT_TEMPORAL_WEIGHT,
        help="eq. 14 weight per working row (default %(default)s)",
    )
    p.set_defaults(func=main)
