"""Ray casting of the scene's boxes: where each pixel's ray first meets a surface.

A box (:class:`~.room.FaceTable`: centre, half extents, yaw and per-face tables) is cast by
the slab test, vectorised over an image's rays in float32 (the fast path of the renders) or
float64 (the ground truth): per axis the distances at which the ray crosses the box's two
planes, the nearest exit for a room seen from inside, the farthest entry for a box seen from
outside. A hit records the distance along the ray, the level-0 atlas point the surface shows
there, the texture footprint for the mip level (:mod:`.texture`), the label and the shade.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from .geometry import LABEL_PANORAMA
from .room import FaceTable

_MIN_COS = 0.1  # grazing-angle clamp of the footprint stretch 1 / cos(incidence)
_EPS_T = 1e-6


@dataclass(frozen=True, eq=False)
class Hits:
    """What each pixel's ray hit, per pixel (H, W): its distance and what it shows there."""

    t: np.ndarray  # (H, W) distance along the ray
    a: np.ndarray  # level-0 atlas x
    b: np.ndarray  # level-0 atlas y
    fp: np.ndarray  # footprint, level-0 texels per pixel
    label: np.ndarray  # int8
    shade: np.ndarray  # float32 brightness factor

    def arrays(self) -> tuple[np.ndarray, ...]:
        return (self.t, self.a, self.b, self.fp, self.label, self.shade)

    def copy(self) -> Hits:
        return Hits(*(arr.copy() for arr in self.arrays()))

    def crop(self, region: tuple[slice, slice]) -> Hits:
        """The hits of an image region (views, not copies)."""
        return Hits(*(arr[region] for arr in self.arrays()))


def empty_hits(shape, dtype) -> Hits:
    """Hits of rays that meet nothing (the panorama at infinity), distances in ``dtype``."""
    return Hits(
        t=np.full(shape, np.inf, dtype),
        a=np.zeros(shape, np.float32),
        b=np.zeros(shape, np.float32),
        fp=np.ones(shape, np.float32),
        label=np.full(shape, LABEL_PANORAMA, np.int8),
        shade=np.ones(shape, np.float32),
    )


def lut(values, dtype=np.float32) -> np.ndarray:
    """A 256-entry ``cv2.LUT`` table starting with ``values`` (zeros after)."""
    out = np.zeros(256, dtype)
    out[: len(values)] = values
    return out


def cast_box(
    table: FaceTable,
    origin: np.ndarray,
    rays: np.ndarray,
    heading: float,
    hits: Hits | None,
    apix: np.ndarray | None,
    rect: tuple[int, int, int, int] | None = None,
    want_face: bool = False,
    z_slab: tuple[np.ndarray, np.ndarray] | None = None,
):
    """Intersect rays (3, H, W), given in a frame turned by ``heading`` from the world (the
    robot frame; 0 for world rays), from the world point ``origin``, with one box; write the
    nearer hits into ``hits`` (inside the image rectangle ``rect`` = (x0, y0, x1, y1) only,
    if given). ``hits`` None: a room cast into nothing, returns new :class:`Hits`. ``z_slab``:
    precomputed (exit distance, direction > 0) of the z slab for a room (it does not depend
    on the pose). Returns (hit mask or None for all, face index)."""
    if rect is not None:
        x0, y0, x1, y1 = rect
        sl = (slice(y0, y1), slice(x0, x1))
        dx, dy, dz = rays[0][sl], rays[1][sl], rays[2][sl]
        out = hits.crop(sl)
        apix = apix[sl] if apix is not None else None
    else:
        dx, dy, dz = rays[0], rays[1], rays[2]
        out = hits
    # ray directions in the box's own frame: turn by heading - yaw
    phi = heading - math.atan2(table.sin_yaw, table.cos_yaw)
    c, s = math.cos(phi), math.sin(phi)
    if abs(s) < 1e-12 and c > 0:
        dlx, dly = dx, dy
    else:
        dlx = cv2.addWeighted(dx, c, dy, -s, 0.0)
        dly = cv2.addWeighted(dx, s, dy, c, 0.0)
    dlz = dz
    rel = origin - table.centre
    # python floats: NumPy 2 keeps the rays' dtype (float32 on the fast path)
    ol = (
        float(table.cos_yaw * rel[0] + table.sin_yaw * rel[1]),
        float(-table.sin_yaw * rel[0] + table.cos_yaw * rel[1]),
        float(rel[2]),
    )
    h = tuple(float(v) for v in table.half)
    inside = table.inside
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        tn, tf, axes = [], [], ((dlx, ol[0], h[0]), (dly, ol[1], h[1]), (dlz, ol[2], h[2]))
        for i, (d, o, hh) in enumerate(axes):
            if i == 2 and z_slab is not None:
                tf.append(z_slab[0])
                break
            inv = 1.0 / d
            t1 = inv * (-hh - o)
            t2 = inv * (hh - o)
            tf.append(cv2.max(t1, t2))
            if not inside:
                tn.append(cv2.min(t1, t2))
        if inside:
            t = cv2.min(cv2.min(tf[0], tf[1]), tf[2])
            is_x = t == tf[0]
            is_y = (t == tf[1]) & ~is_x
            is_z = ~(is_x | is_y)
            up = z_slab[1] if z_slab is not None else dlz > 0
            pos = (is_x & (dlx > 0)) | (is_y & (dly > 0)) | (is_z & up)
            hit = None if out is None or _all_inf(out.t) else (t < out.t)
        else:
            t = cv2.max(cv2.max(tn[0], tn[1]), tn[2])
            t_exit = cv2.min(cv2.min(tf[0], tf[1]), tf[2])
            is_x = t == tn[0]
            is_y = (t == tn[1]) & ~is_x
            is_z = ~(is_x | is_y)
            pos = (is_x & (dlx < 0)) | (is_y & (dly < 0)) | (is_z & (dlz < 0))
            hit = (t <= t_exit) & (t > _EPS_T) & (t < out.t)
        k = (is_y.view(np.uint8) << 1) | (is_z.view(np.uint8) << 2) | pos.view(np.uint8)
        if want_face:
            _write(out.t, t, hit)
            return hit, k
        # in-plane coordinates of the hit: u from y (x faces, top/bottom) or x (y faces),
        # v from z (side faces) or x (top/bottom)
        px = cv2.multiply(t, dlx)
        px += ol[0]
        pu = cv2.multiply(t, dly)
        pu += ol[1]
        cv2.copyTo(px, is_y.view(np.uint8), pu)
        pv = cv2.multiply(t, dlz)
        pv += ol[2]
        cv2.copyTo(px, is_z.view(np.uint8), pv)
        a = cv2.LUT(k, lut(table.beta_a))
        a *= pu
        a += cv2.LUT(k, lut(table.alpha_a))
        b = cv2.LUT(k, lut(table.beta_b))
        b *= pv
        b += cv2.LUT(k, lut(table.alpha_b))
        # footprint (texels per pixel): density * t * apix, stretched along the surface by
        # 1 / cos(incidence) = t / (distance to the plane) in one direction only; the mip
        # level takes the geometric mean of the two axes (sqrt of the stretch, capped), a
        # compromise between blur (major axis) and aliasing (minor axis) that is closest to
        # a supersampled render (tests/test_scenes.py)
        plane = np.abs(np.array([-1.0, 1.0] * 3) * np.repeat(h, 2) - np.repeat(ol, 2))
        stretch = cv2.LUT(k, lut(1.0 / np.maximum(plane, 1e-9)))
        stretch *= t
        np.minimum(stretch, 1.0 / _MIN_COS, out=stretch)
        fp = cv2.sqrt(stretch)
        fp *= cv2.LUT(k, lut(table.density))
        fp *= t
        if apix is not None:
            fp *= apix
        label = cv2.LUT(k, lut(table.label.view(np.uint8), np.uint8)).view(np.int8)
        shade = cv2.LUT(k, lut(table.shade))
    if out is None:
        return Hits(t=t, a=a, b=b, fp=fp, label=label, shade=shade)
    _write(out.shade, shade, hit)
    _write(out.t, t, hit)
    _write(out.a, a, hit)
    _write(out.b, b, hit)
    _write(out.fp, fp, hit)
    _write(out.label, label, hit)
    return hit, k


def room_z_slab(room: FaceTable, origin_z: float, dz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A room's z slab for rays from the height ``origin_z`` (world) with z components
    ``dz``: (exit distance, direction up) per ray, for :func:`cast_box`. It depends on the
    camera height alone, not on the pose."""
    oz = float(origin_z - room.centre[2])
    hz = float(room.half[2])
    with np.errstate(divide="ignore"):
        inv = 1.0 / dz
    return cv2.max(inv * (-hz - oz), inv * (hz - oz)), dz > 0


def surface_distance(
    tables: Sequence[FaceTable], origin: np.ndarray, rays: np.ndarray
) -> np.ndarray:
    """float64 distance to the first surface along world rays (3, ...) (inf: nothing)."""
    shape = rays.shape[1:]
    # OpenCV returns a 1-D input as a column (N, 1): cast on 2-D (rows, cols) arrays so
    # that OpenCV's and NumPy's results keep one shape and never broadcast to (N, N).
    flat = np.ascontiguousarray(rays.reshape(3, -1, 1) if len(shape) == 1 else rays)
    hits = empty_hits(flat.shape[1:], np.float64)
    for table in tables:
        cast_box(table, origin, flat, 0.0, hits, None, want_face=True)
    return hits.t.reshape(shape)


def _all_inf(t: np.ndarray) -> bool:
    return bool(np.isinf(t.flat[0])) and bool(np.isinf(t).all())


def _write(dst: np.ndarray, src: np.ndarray, mask: np.ndarray | None) -> None:
    """dst[mask] = src (everywhere when mask is None), in place."""
    if mask is None:
        dst[...] = src
    elif dst.dtype == src.dtype and dst.dtype != np.float64:
        cv2.copyTo(src, mask.view(np.uint8), dst)
    else:
        np.copyto(dst, src, where=mask, casting="unsafe")
