"""``telestitch bench encode``: the service's VP8 encoder beside aiortc's own, on FDF video.

Renders the robot turning in a rig, stitches each frame pair, scales the canvas to fit the
service's largest video size, adds sensor noise (sigma in grey levels, one row per
``--noise``) and encodes the frames at the service's start bitrate with
:class:`server.aiortc_shim.FastVp8Encoder` and with aiortc's ``Vp8Encoder``, run by run
alternately (the host's speed drifts), through ``encode()`` as a sender calls it. Per encoder:
the encoding thread's CPU ms a frame (median of the runs), Mbit/s, and the PSNR (dB) of
libvpx's decoding against the noise-free frames, after the first second (rate control
settling).
"""

from __future__ import annotations

import fractions
import time

import av
import cv2
import numpy as np

FPS = 30
#: Sensor noise sigmas (grey levels) without ``--noise``: none, a lit room, a dim one.
DEFAULT_NOISE = (0.0, 3.0, 8.0)


def fdf_frames(rig_name: str, frames: int, max_size: tuple[int, int]) -> list[np.ndarray]:
    """``frames`` stitched FDF frames (BGR) of the robot turning 0.5 degree a frame."""
    from stitching import align
    from stitching.images import fit_size
    from stitching.scenes import RIGS, turning_sequence
    from stitching.stitcher import Stitcher

    pairs = list(turning_sequence(RIGS[rig_name], n_frames=frames, deg_per_frame=0.5))
    stitcher = Stitcher(align(*pairs[0]))
    size = fit_size(stitcher.model.canvas_size, max_size)
    return [
        cv2.resize(stitcher.stitch(ff, df), size, interpolation=cv2.INTER_AREA) for ff, df in pairs
    ]


def sent(encoder, frames):
    """What ``encoder`` makes of each BGR frame, called as an aiortc sender calls it (frames
    at FPS on the 90 kHz RTP clock): (the encoded frame, depayloaded; the encoding thread's CPU
    seconds) per frame."""
    from aiortc.codecs import vpx

    for i, image in enumerate(frames):
        frame = av.VideoFrame.from_ndarray(image, format="bgr24")
        frame.pts, frame.time_base = i * 90000 // FPS, fractions.Fraction(1, 90000)
        started = time.thread_time()
        payloads, _ = encoder.encode(frame)
        cpu = time.thread_time() - started
        yield b"".join(vpx.vp8_depayload(p) for p in payloads), cpu


def encode(
    encoder, frames: list[np.ndarray], clean: list[np.ndarray]
) -> tuple[float, float, float]:
    """(CPU ms a frame, Mbit/s, PSNR dB against ``clean``) of ``encoder`` on ``frames``."""
    decoder = av.CodecContext.create("libvpx", "r")
    cpu, bits, psnr = 0.0, 0, []
    for i, (data, seconds) in enumerate(sent(encoder, frames)):
        cpu += seconds
        bits += 8 * len(data)
        for out in decoder.decode(av.Packet(data)):
            if i >= FPS:
                error = out.to_ndarray(format="bgr24").astype(np.float32) - clean[i]
                psnr.append(10 * np.log10(255.0**2 / max(float(np.mean(error**2)), 1e-9)))
    return 1000 * cpu / len(frames), bits * FPS / len(frames) / 1e6, float(np.mean(psnr))


def main(args) -> int:
    from aiortc.codecs import vpx

    from server import aiortc_shim
    from server.settings import Settings

    cv2.setNumThreads(1)
    settings = Settings()
    aiortc_shim.configure_encoders(settings.bitrate, settings.max_bitrate, settings.h264_preset)
    clean = fdf_frames(args.rig, args.frames, settings.output_max)
    h, w = clean[0].shape[:2]
    print(
        f"bench encode: {args.frames} FDF frames {w}x{h} of {args.rig}, "
        f"{settings.bitrate / 1e6:g} Mbit/s start bitrate, {args.runs} runs per encoder"
    )
    encoders = {"telestitch": aiortc_shim.FastVp8Encoder, "aiortc": vpx.Vp8Encoder}
    rng = np.random.default_rng(0)
    print("| noise sigma | encoder | CPU ms a frame | Mbit/s | PSNR dB |")
    print("| --- | --- | --- | --- | --- |")
    for sigma in args.noise or DEFAULT_NOISE:
        noisy = [
            np.clip(f + rng.normal(0.0, sigma, f.shape), 0, 255).astype(np.uint8) for f in clean
        ]
        runs = {name: [] for name in encoders}
        for run in range(args.runs):
            for name in encoders if run % 2 == 0 else list(encoders)[::-1]:
                runs[name].append(encode(encoders[name](), noisy, clean))
        for name, results in runs.items():
            ms = np.median([r[0] for r in results])
            _, mbps, psnr = results[0]  # the encoders are deterministic: only the time varies
            print(f"| {sigma:g} | {name} | {ms:.2f} | {mbps:.2f} | {psnr:.2f} |")
    return 0


def add_command(bench_subparsers) -> None:
    p = bench_subparsers.add_parser(
        "encode", help="CPU and quality of the service's VP8 encoder against aiortc's own"
    )
    p.add_argument("--rig", default="pano_level", help="rig to render (default %(default)s)")
    p.add_argument("--frames", type=int, default=120, help="frames per run (default 120)")
    p.add_argument("--runs", type=int, default=3, help="runs per encoder (default 3)")
    p.add_argument(
        "--noise",
        type=float,
        action="append",
        help="sensor noise sigma in grey levels (repeatable; default 0, 3 and 8)",
    )
    p.set_defaults(func=main)
