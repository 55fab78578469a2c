"""Frame sequences for the compositing benchmark (seam jitter, temporal coherence).

Both generators yield ``(ff, df)`` pairs of (H, W, 3) uint8 BGR frames with fresh Gaussian
sensor noise of ``noise_sigma`` grey levels in every frame (one ``numpy`` Generator seeded by
``seed`` for the whole sequence, so a sequence is reproducible).
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from .geometry import LABEL_PERSON, Box, Pose
from .render import Renderer
from .rigs import Rig
from .truth import render_pair

__all__ = [
    "moving_obstacle_path",
    "moving_obstacle_sequence",
    "overlap_floor_region",
    "turning_sequence",
]

PERSON_SIZE = (0.5, 0.5, 1.7)  # metres: a person-sized box


def overlap_floor_region(rig: Rig, renderer: Renderer | None = None) -> dict[str, float]:
    """Where the overlap lies on the floor (robot frame, robot at ``Pose()``), from the FF
    rays of the true correspondences met with the floor plane ``z = 0``: ``x_near`` (35th
    percentile of the distance ahead), and the 5-95 % lateral range ``y_lo``, ``y_hi`` of
    the overlap's floor points within 0.3 m of ``x_near`` (metres)."""
    r = renderer if renderer is not None and renderer.rig is rig else Renderer(rig)
    pair = render_pair(rig, renderer=r)
    xs = pair.truth_ff[:, 0].astype(int)
    ys = pair.truth_ff[:, 1].astype(int)
    d = r.ff.rays64[:, ys, xs]
    down = d[2] < -1e-3
    c = r.ff.centre
    t = -c[2] / d[2, down]
    fx = c[0] + t * d[0, down]
    fy = c[1] + t * d[1, down]
    x_near = float(np.percentile(fx, 35))
    band = np.abs(fx - x_near) < 0.3
    return {
        "x_near": x_near,
        "y_lo": float(np.percentile(fy[band], 5)),
        "y_hi": float(np.percentile(fy[band], 95)),
    }


def _person_texture(rig: Rig) -> str:
    scene = rig.scene
    used = {getattr(scene, "floor", None)}
    for name in ("exposure1", "boat1", "newspaper1"):
        if name not in used:
            return name
    return "boat4"


def moving_obstacle_path(rig: Rig, n_frames: int = 60, renderer: Renderer | None = None):
    """The person-sized box of ``moving_obstacle_sequence``, one ``Box`` per frame (world
    frame = robot frame at ``Pose()``): its front face on the near part of the overlap's
    floor (``overlap_floor_region``), it walks from the robot's left to its right across
    the overlap, starting and ending 0.4 m beyond the overlap's lateral extent."""
    region = overlap_floor_region(rig, renderer)
    y_start = region["y_hi"] + 0.4
    y_end = region["y_lo"] - 0.4
    texture = _person_texture(rig)
    boxes = []
    for i in range(n_frames):
        s = i / max(n_frames - 1, 1)
        y = y_start + (y_end - y_start) * s
        boxes.append(
            Box(
                centre=(region["x_near"] + PERSON_SIZE[0] / 2, y),
                size=PERSON_SIZE,
                yaw_deg=10.0 * math.sin(2 * math.pi * s),
                texture=texture,
                label=LABEL_PERSON,
            )
        )
    return boxes


def moving_obstacle_sequence(
    rig: Rig,
    n_frames: int = 60,
    noise_sigma: float = 2.0,
    seed: int = 0,
    renderer: Renderer | None = None,
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Static head at ``Pose()``; a person-sized box (0.5 x 0.5 x 1.7 m) crosses the
    overlap region from left to right over ``n_frames``; fresh sensor noise each frame."""
    r = renderer if renderer is not None and renderer.rig is rig else Renderer(rig)
    rng = np.random.default_rng(seed)
    for box in moving_obstacle_path(rig, n_frames, renderer=r):
        yield r.render(Pose(), [box], noise_sigma=noise_sigma, rng=rng)


def turning_sequence(
    rig: Rig,
    n_frames: int = 60,
    deg_per_frame: float = 0.5,
    noise_sigma: float = 2.0,
    seed: int = 0,
    renderer: Renderer | None = None,
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """The robot turns in place (left, counter-clockwise) by ``deg_per_frame`` degrees per
    frame from heading 0; fresh sensor noise each frame."""
    r = renderer if renderer is not None and renderer.rig is rig else Renderer(rig)
    rng = np.random.default_rng(seed)
    for i in range(n_frames):
        pose = Pose(heading=math.radians(i * deg_per_frame))
        yield r.render(pose, noise_sigma=noise_sigma, rng=rng)
