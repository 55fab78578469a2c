"""The offline commands ``telestitch align`` and ``telestitch stitch`` (called by server/cli.py).

Each ``add_*_command(subparsers)`` registers a sub-command whose ``func(args)`` returns the
process exit code: 0 done, 1 failed (I/O, decoding), 2 the inputs cannot be aligned or do not
fit the model, 130 interrupted (the output file is still finished and playable).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import AlignmentError, FrameSizeError

EXIT_OK, EXIT_FAILED, EXIT_ALIGN, EXIT_INTERRUPTED = 0, 1, 2, 130


def size_arg(text: str) -> tuple[int, int]:
    """An argparse type: ``WIDTHxHEIGHT`` (pixels) -> (width, height)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give WIDTHxHEIGHT, e.g. 1280x720") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: width and height must be positive")
    return w, h


def _err(message: str) -> None:
    print(f"telestitch: {message}", file=sys.stderr)


# --------------------------------------------------------------------------- align


def add_align_command(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "align",
        help="align an FF (wide-angle) and a DF (fisheye) image; save the model",
        description="Estimate the alignment model of an FF and a DF image and save it (.npz).",
    )
    p.add_argument("ff", help="forward-facing wide-angle image")
    p.add_argument("df", help="downward-facing fisheye image")
    p.add_argument("-o", "--output", default="model.npz", help="model file (default model.npz)")
    p.add_argument("--report", help="write a PNG report: matches, overlap, stitched preview")
    p.set_defaults(func=run_align)
    return p


def run_align(args) -> int:
    from . import align
    from .images import read_image

    try:
        ff = read_image(args.ff)
        df = read_image(args.df)
        model = align(ff, df)
    except AlignmentError as exc:
        _err(str(exc))
        return EXIT_ALIGN
    try:
        model.save(args.output)
    except OSError as exc:
        _err(f"cannot write {args.output}: {exc}")
        return EXIT_FAILED
    print(f"model: {args.output} (canvas {model.canvas_size[0]}x{model.canvas_size[1]})")
    for key, value in model.stats.items():
        if key == "holdout_px":  # its map is for the report, not the terminal
            value = {k: v for k, v in value.items() if k != "map"}
        print(f"  {key}: {_fmt(value)}")
    if args.report:
        try:
            report = alignment_report(model, ff, df)
        except AlignmentError as exc:  # e.g. no overlap to stitch
            _err(f"no report: {exc}")
            return EXIT_ALIGN
        if not cv2.imwrite(str(args.report), report):
            _err(f"cannot write {args.report}")
            return EXIT_FAILED
        print(f"report: {args.report}")
    return EXIT_OK


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.3f}"
    return json.dumps(value) if isinstance(value, (dict, list)) else str(value)


def alignment_report(model, ff: np.ndarray, df: np.ndarray, max_matches: int = 300) -> np.ndarray:
    """One BGR image: FF | DF with the inlier matches (top), the stitched preview with the
    overlap outlined in yellow and the seam in red (bottom), and the key figures."""
    from .stitcher import Stitcher

    st = Stitcher(model)
    frame = st.stitch(ff, df)
    # Top: the two inputs side by side, matches as lines.
    h = max(ff.shape[0], df.shape[0])
    top = np.zeros((h, ff.shape[1] + df.shape[1], 3), np.uint8)
    top[: ff.shape[0], : ff.shape[1]] = _unsure_overlay(ff, model.stats)
    top[: df.shape[0], ff.shape[1] :] = df
    pts_ff, pts_df = (np.asarray(p, float) for p in getattr(model, "inlier_matches", ((), ())))
    if len(pts_ff):
        rng = np.random.default_rng(0)
        pick = rng.permutation(len(pts_ff))[:max_matches]
        for i in pick:
            a = tuple(int(round(v)) for v in pts_ff[i])
            b = (int(round(pts_df[i][0])) + ff.shape[1], int(round(pts_df[i][1])))
            colour = tuple(int(c) for c in rng.integers(64, 256, 3))
            cv2.line(top, a, b, colour, 1, cv2.LINE_AA)
            cv2.circle(top, a, 2, colour, -1)
            cv2.circle(top, b, 2, colour, -1)
    # Bottom: the stitched frame, overlap contour, seam.
    preview = frame.copy()
    W, H = model.canvas_size
    ffm = np.zeros((H, W), np.uint8)
    dfm = np.zeros((H, W), np.uint8)
    for name, m in (("ff", ffm), ("df", dfm)):
        t = model.tables(name)
        x0, y0, x1, y1 = t.roi
        m[y0:y1, x0:x1] = t.mask
    overlap = ffm & dfm
    contours, _ = cv2.findContours(overlap, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(preview, contours, -1, (0, 255, 255), 2)
    seam = st.seam_mask
    edge = (seam ^ np.roll(seam, 1, axis=0)) & overlap.astype(bool)
    edge |= (seam ^ np.roll(seam, 1, axis=1)) & overlap.astype(bool)
    preview[cv2.dilate(edge.view(np.uint8), np.ones((2, 2), np.uint8)) > 0] = (0, 0, 255)
    scale = top.shape[1] / preview.shape[1]
    if scale < 1:
        preview = cv2.resize(preview, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    bottom = np.zeros((preview.shape[0], top.shape[1], 3), np.uint8)
    x = (top.shape[1] - preview.shape[1]) // 2
    bottom[:, x : x + preview.shape[1]] = preview
    s = model.stats
    lines = [
        f"matches {s.get('matches', '?')}  inliers {s.get('inliers', '?')}  "
        f"residual {s.get('residual_px', float('nan')):.2f} px RMS",
        f"canvas {W}x{H}  overlap {int(overlap.sum())} px  seconds {s.get('seconds', 0):.2f}",
    ]
    holdout = s.get("holdout_px")
    if holdout:
        lines.append(
            f"held-out error {holdout['rms']:.2f} px RMS, p90 {holdout['p90']:.2f} "
            "(on FF: green < 1 px, yellow 1-3, red > 3 where the model is unsure)"
        )
    text = np.zeros((24 * len(lines) + 8, top.shape[1], 3), np.uint8)
    for i, line in enumerate(lines):
        cv2.putText(
            text,
            line,
            (8, 22 + 24 * i),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.6,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
    return np.vstack([text, top, bottom])


def _unsure_overlay(ff: np.ndarray, stats: dict) -> np.ndarray:
    """FF with each cell of the held-out error map (stats["holdout_px"]["map"], in the
    pixels the model was aligned at: stats["input_scale"] scales it to ``ff``) tinted green
    (< 1 px), yellow (1-3 px) or red (> 3 px); cells without correspondences stay as they are."""
    holdout = stats.get("holdout_px") or {}
    if "map" not in holdout:
        return ff
    tint = ff.copy()
    size = holdout["map"]["cell"] * stats.get("input_scale", {}).get("ff", 1.0)
    for r, row in enumerate(holdout["map"]["rows"]):
        for c, err in enumerate(row):
            if err is None:
                continue
            colour = (0, 200, 0) if err < 1 else (0, 220, 255) if err <= 3 else (0, 0, 255)
            corners = [
                (round(c * size), round(r * size)),
                (round((c + 1) * size) - 1, round((r + 1) * size) - 1),
            ]
            cv2.rectangle(tint, *corners, colour, -1)
    return cv2.addWeighted(ff, 0.6, tint, 0.4, 0.0)


# --------------------------------------------------------------------------- stitch


def add_stitch_command(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "stitch",
        help="stitch recorded FF and DF videos (or images) into one FDF video",
        description=(
            "Stitch an FF and a DF recording (anything PyAV reads, or images) into one FDF "
            "video (H.264 MP4) or image. Frames are paired by timestamp. Without --model the "
            "alignment is estimated on the first frame pair."
        ),
    )
    p.add_argument("--ff", required=True, help="forward-facing wide-angle video or image")
    p.add_argument("--df", required=True, help="downward-facing fisheye video or image")
    p.add_argument("--model", help="alignment model (.npz from `telestitch align`)")
    p.add_argument("-o", "--output", required=True, help="output .mp4 (or .png/.jpg: one frame)")
    p.add_argument(
        "--max-skew",
        type=float,
        default=0.1,
        help="largest FF-DF time difference of a pair, seconds (default 0.1)",
    )
    p.add_argument(
        "--df-offset",
        type=float,
        default=0.0,
        help="seconds added to DF times before pairing (default 0)",
    )
    p.add_argument("--max-frames", type=int, help="stop after this many output frames")
    p.add_argument(
        "--no-temporal",
        action="store_true",
        help="turn the seam's temporal propagation (eq. 14) off",
    )
    p.add_argument("--codec", help="encoder (default libx264, else what PyAV has)")
    p.add_argument("--crf", type=int, default=20, help="x264 quality (default 20)")
    p.add_argument("--preset", default="veryfast", help="x264 preset (default veryfast)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run_stitch)
    return p


@dataclass
class _StitchRun:
    """The state of one ``telestitch stitch`` run: readers, stitcher, writer, progress, timing.

    ``run()`` stitches the pairs (it may raise; ``code`` and ``done`` say how far it got),
    ``close()`` releases everything (always called), ``report()`` prints the summary.
    """

    args: argparse.Namespace
    out_path: Path
    model: object = None
    image_out: bool = False
    readers: list = field(default_factory=list)
    writer: object = None
    bar: object = None
    stitcher: object = None
    done: int = 0
    code: int = EXIT_OK
    started: float = field(default_factory=time.perf_counter)
    stitch_seconds: list[float] = field(default_factory=list)
    align_seconds: float = 0.0
    stats: object = None

    def run(self) -> None:
        from .video import PairingStats, VideoReader, pair_frames

        args = self.args
        self.stats = PairingStats()
        ff_reader = VideoReader(args.ff, name="FF")
        self.readers.append(ff_reader)
        df_reader = VideoReader(args.df, name="DF")
        self.readers.append(df_reader)
        pairs = pair_frames(ff_reader, df_reader, args.max_skew, args.df_offset, self.stats)
        total = ff_reader.frame_count
        if args.max_frames:
            total = min(total or args.max_frames, args.max_frames)
        for ff, df in pairs:
            if self.stitcher is None:
                self.start(ff, df, ff_reader.fps, total)
            if self.put(ff, df):
                break
        if self.stitcher is None:
            _err("no frame pair to stitch (no DF frame within --max-skew of an FF frame?)")
            self.code = EXIT_FAILED

    def start(self, ff, df, fps, total) -> None:
        """On the first pair: align (unless a model was given), make the stitcher, the writer
        and the progress bar."""
        from tqdm import tqdm

        from . import align
        from .stitcher import Stitcher
        from .video import VideoWriter

        args = self.args
        if self.model is None:
            t0 = time.perf_counter()
            self.model = align(ff.image, df.image)
            self.align_seconds = time.perf_counter() - t0
            model = self.model
            print(
                f"aligned on the first frames: canvas {model.canvas_size[0]}x"
                f"{model.canvas_size[1]}, {model.stats.get('inliers')} inliers, "
                f"residual {model.stats.get('residual_px', float('nan')):.2f} px",
                file=sys.stderr,
            )
        self.stitcher = Stitcher(self.model, temporal=not args.no_temporal)
        if not self.image_out:
            self.writer = VideoWriter(
                self.out_path,
                self.model.canvas_size,
                fps or 30.0,
                codec=args.codec,
                crf=args.crf,
                preset=args.preset,
            )
        self.bar = tqdm(
            total=total,
            unit="frame",
            disable=args.quiet or self.image_out,
            dynamic_ncols=True,
            desc="stitch",
        )

    def put(self, ff, df) -> bool:
        """Stitch one pair and write it; True when no more pairs are wanted."""
        t0 = time.perf_counter()
        frame = self.stitcher.stitch(ff.image, df.image)
        self.stitch_seconds.append(time.perf_counter() - t0)
        if self.image_out:
            if not cv2.imwrite(str(self.out_path), frame):
                raise OSError(f"cannot write {self.out_path}")
            self.done = 1
            return True
        self.writer.write(frame)
        self.done += 1
        self.bar.update(1)
        return bool(self.args.max_frames and self.done >= self.args.max_frames)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        for r in self.readers:
            r.close()
        if self.writer is not None:
            try:
                self.writer.close()
            except (OSError, RuntimeError) as exc:
                if self.code in (EXIT_OK, EXIT_INTERRUPTED):
                    _err(str(exc))
                    self.code = EXIT_FAILED

    def report(self) -> None:
        elapsed = time.perf_counter() - self.started - self.align_seconds
        if not (self.done and self.code in (EXIT_OK, EXIT_INTERRUPTED)):
            return
        done, stats, align_s = self.done, self.stats, self.align_seconds
        fps = done / elapsed if elapsed > 0 else float("inf")
        secs = self.stitch_seconds
        med = 1e3 * float(np.median(secs)) if secs else float("nan")
        print(
            f"{done} frames -> {self.out_path} in {elapsed:.2f} s: {fps:.1f} fps including decode "
            f"and encode (stitch {med:.2f} ms/frame median"
            + (f"; alignment {align_s:.2f} s not counted)" if align_s else ")")
        )
        if stats.dropped or stats.ended_early:
            print(
                f"  {stats.dropped} FF frames without a DF frame within {self.args.max_skew} s"
                + ("; DF ended before FF" if stats.ended_early else "")
            )


def run_stitch(args) -> int:
    import av

    from .model import AlignmentModel
    from .video import is_image_path

    out_path = Path(args.output)
    if not out_path.parent.is_dir():
        _err(f"cannot write {out_path}: no directory {out_path.parent}")
        return EXIT_FAILED
    model = None
    if args.model:
        try:
            model = AlignmentModel.load(args.model)
        except AlignmentError as exc:
            _err(str(exc))
            return EXIT_ALIGN
    run = _StitchRun(args, out_path, model, image_out=is_image_path(out_path))
    try:
        run.run()
    except KeyboardInterrupt:
        _err(f"interrupted after {run.done} frames; finishing {out_path}")
        run.code = EXIT_INTERRUPTED
    except (AlignmentError, FrameSizeError) as exc:
        _err(str(exc))
        run.code = EXIT_ALIGN
    except (OSError, ValueError, RuntimeError, av.error.FFmpegError) as exc:
        _err(str(exc))
        run.code = EXIT_FAILED
    finally:
        run.close()
    run.report()
    return run.code
