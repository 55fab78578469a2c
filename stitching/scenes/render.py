"""Rendering of a rig's two head cameras: the fast path, images only.

``Renderer(rig)`` precomputes, per camera (:class:`CameraView`), every pixel's ray (robot
frame), its angular footprint and what the rigid robot body hides; ``render(pose)`` then
ray-casts the scene (:mod:`.raycast`: vectorised slab tests, float32), picks a mip level per
pixel from the footprint on the surface, and fetches the colours from the scene's atlas
(:mod:`.texture`: two ``cv2.remap`` calls blended trilinearly). The ground truth of a pair
(correspondences, depths, labels) is :func:`.truth.render_pair`'s, from
:meth:`Renderer.render_views` and :meth:`Renderer.scene_tables`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from .assets import PLAIN, Atlas, get_atlas
from .geometry import LABEL_PANORAMA, Box, Pose
from .lenses import pixel_grid
from .panorama import equirect_coords
from .raycast import Hits, cast_box, empty_hits, room_z_slab
from .rigs import Camera, Rig
from .room import FaceTable, face_table
from .texture import TEXTURE_LOD_BIAS, angular_footprint, atlas_maps, level_luts, sample

__all__ = ["CameraView", "RenderedView", "Renderer", "expose"]


@dataclass(frozen=True, eq=False)
class RenderedView:
    """One camera's view before exposure and noise: ``image`` (H, W, 3) uint8 BGR and
    ``hits``, what each pixel's ray hit (distance, label, ...)."""

    image: np.ndarray
    hits: Hits


class CameraView:
    """Everything about one camera that does not change from frame to frame: per pixel its ray
    (robot frame; float64 and float32, (3, H, W)), angular footprint and validity, and the
    robot body's pixels (mask, colours, depths)."""

    def __init__(self, camera: Camera, body_tables: Sequence[FaceTable], body: Sequence[Box]):
        lens = camera.lens
        self.lens = lens
        self.width, self.height = lens.width, lens.height
        self.rot = camera.mount.rotation  # camera -> robot
        self.centre = camera.mount.centre  # robot frame
        grid = pixel_grid(lens.width, lens.height)
        rays_cam, valid = lens.unproject(grid)
        rays_cam[~valid] = (0.0, 0.0, 1.0)
        self.valid = valid
        rays = rays_cam @ self.rot.T  # robot frame, (H, W, 3)
        self.rays64 = np.ascontiguousarray(np.moveaxis(rays, -1, 0))
        self.rays32 = self.rays64.astype(np.float32)
        self.apix = angular_footprint(lens, grid).astype(np.float32)
        self.apix_tex = (self.apix * 2.0**TEXTURE_LOD_BIAS).astype(np.float32)
        # Beyond 90 degrees: only then is the unseen set (the cone behind it) convex.
        self.is_fisheye = lens.theta_max > math.pi / 2
        # the robot's body is rigid with the cameras: cast it once, in the robot frame
        self.body_mask = np.zeros((lens.height, lens.width), bool)
        self.body_image = np.zeros((lens.height, lens.width, 3), np.uint8)
        self.body_depth = np.full((lens.height, lens.width), np.inf, np.float32)
        if body_tables:
            self._cast_body(body_tables, body)
        # pixels painted over the scene: the body's colours, black outside the lens image
        self.overlay = np.where(self.body_mask[..., None], self.body_image, 0).astype(np.uint8)
        self.overlay_mask = (self.body_mask | ~valid).astype(np.uint8)

    def _cast_body(self, tables: Sequence[FaceTable], body: Sequence[Box]) -> None:
        shape = (self.height, self.width)
        hits = empty_hits(shape, np.float64)
        normal_k = np.full(shape, -1, np.int8)
        owner = np.full(shape, -1, np.int16)
        o = self.centre
        for i, table in enumerate(tables):
            hit, k = cast_box(table, o, self.rays64, 0.0, hits, None, want_face=True)
            normal_k[hit] = k[hit]
            owner[hit] = i
        mask = owner >= 0
        self.body_mask = mask & self.valid
        self.body_depth = np.where(self.body_mask, hits.t, np.inf).astype(np.float32)
        light = np.array([0.4, 0.3, 0.87])
        for i, (table, box) in enumerate(zip(tables, body, strict=True)):
            for k in range(6):
                sel = self.body_mask & (owner == i) & (normal_k == k)
                if not sel.any():
                    continue
                axis, side = divmod(k, 2)
                n_local = np.zeros(3)
                n_local[axis] = 1.0 if side else -1.0
                c, s = table.cos_yaw, table.sin_yaw
                n = np.array(
                    [c * n_local[0] - s * n_local[1], s * n_local[0] + c * n_local[1], n_local[2]]
                )
                shade = 0.55 + 0.45 * max(0.0, float(n @ light))
                self.body_image[sel] = np.clip(np.array(box.colour) * shade, 0, 255)


class Renderer:
    """Fast renderer of one rig's two views (the ground truth is :func:`~.truth.render_pair`'s).

    >>> r = Renderer(RIGS["room_a"])
    >>> ff, df = r.render(Pose(x=0.5, heading=0.2))

    Construction precomputes per-pixel rays (robot frame), angular footprints, the robot
    body's pixels, the floor/ceiling distances (the camera height never changes) and, for
    panorama scenes, the whole lookup at heading 0 (a heading change is then a shift of one
    map coordinate). A moving frame costs one vectorised ray cast (room, and boxes inside
    their image bounding rectangles only) and two remaps per view. The background of the
    last pose is kept, so a static head with moving obstacles re-renders only the
    obstacles' rectangle. ``parallel=True`` renders the DF in a worker thread while the
    calling thread renders the FF (NumPy and OpenCV release the GIL), so on two cores the
    views render at once. Not thread-safe: one Renderer per thread.
    """

    def __init__(self, rig: Rig, parallel: bool = False):
        self.rig = rig
        scene = rig.scene
        if scene.kind == "panorama":
            self.atlas: Atlas = get_atlas(scene.panorama)
        else:
            plain = tuple(sorted({t for t in scene.face_textures() if t.startswith(PLAIN)}))
            self.atlas = get_atlas(None, plain)
        self._luts = level_luts(self.atlas)
        body_tables = [face_table(b, self.atlas) for b in rig.body]
        self.ff = CameraView(rig.ff, body_tables, rig.body)
        self.df = CameraView(rig.df, body_tables, rig.body)
        self.room_table = (
            face_table(scene.as_box(), self.atlas, inside=True, textures=scene.face_textures())
            if scene.kind == "room"
            else None
        )
        self.box_tables = [face_table(b, self.atlas) for b in scene.boxes]
        views = {"ff": self.ff, "df": self.df}
        # The camera height never changes: a room's floor and ceiling distances are fixed.
        self._z_slab = {}
        if self.room_table is not None:
            self._z_slab = {
                n: room_z_slab(self.room_table, v.centre[2], v.rays32[2]) for n, v in views.items()
            }
        # A panorama's whole lookup at heading 0 (hits and atlas maps with their scales).
        self._pano = {}
        if scene.kind == "panorama":
            item = self.atlas.items[scene.panorama]
            self._pano_width = item.w
            self._pano = {
                n: _panorama_lookup(v, item, scene.forward_u, self._luts) for n, v in views.items()
            }
        self._cache: dict[str, tuple[Pose, Hits, np.ndarray]] = {}
        self._pool = ThreadPoolExecutor(max_workers=1) if parallel else None

    def close(self) -> None:
        """Stop the worker thread of a ``parallel`` renderer (idempotent)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ public
    def render(
        self,
        pose: Pose = Pose(),  # noqa: B008 - frozen dataclass, safe default
        obstacles: Sequence[Box] | None = None,
        *,
        noise_sigma: float = 0.0,
        rng: np.random.Generator | None = None,
        ff_gain: float = 1.0,
        df_gain: float = 1.0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Render (ff, df), (H, W, 3) uint8 BGR each (new arrays), at robot ``pose`` with
        extra world-frame ``obstacles`` (boxes). ``ff_gain``/``df_gain`` multiply the
        exposure; ``noise_sigma`` (grey levels) adds Gaussian sensor noise drawn from
        ``rng`` (FF first, then DF; a fresh unseeded Generator if None)."""
        ff_view, df_view = self.render_views(pose, obstacles)
        ff, df = ff_view.image, df_view.image
        if noise_sigma > 0 or ff_gain != 1.0 or df_gain != 1.0:
            rng = rng if rng is not None else np.random.default_rng()
            ff = expose(ff, ff_gain, noise_sigma, rng)
            df = expose(df, df_gain, noise_sigma, rng)
        return ff, df

    def render_views(
        self,
        pose: Pose = Pose(),  # noqa: B008 - frozen dataclass, safe default
        obstacles: Sequence[Box] | None = None,
    ) -> tuple[RenderedView, RenderedView]:
        """The FF and DF views at ``pose`` with ``obstacles``, before exposure and noise, and
        what each pixel's ray hit (read-only: the hits may be the renderer's cache)."""
        tables = [face_table(b, self.atlas) for b in obstacles or ()]
        if self._pool is not None:
            job = self._pool.submit(self._render_view, "df", pose, tables)
            return self._render_view("ff", pose, tables), job.result()
        return self._render_view("ff", pose, tables), self._render_view("df", pose, tables)

    def scene_tables(
        self,
        pose: Pose = Pose(),  # noqa: B008 - frozen dataclass, safe default
        obstacles: Sequence[Box] | None = None,
    ) -> list[FaceTable]:
        """Every surface of the world at ``pose``, in world coordinates: the room, the
        scene's boxes, the ``obstacles`` and the robot's own body."""
        tables = [self.room_table] if self.room_table is not None else []
        tables += self.box_tables + [face_table(b, self.atlas) for b in obstacles or ()]
        tables += [face_table(b.moved(pose), self.atlas) for b in self.rig.body]
        return tables

    # ------------------------------------------------------------------ internals
    def _view(self, name: str) -> CameraView:
        return self.ff if name == "ff" else self.df

    def _background(self, name: str, pose: Pose) -> tuple[Hits, np.ndarray]:
        """Hits and image of the static scene (room or panorama, static boxes) at
        ``pose``; the last pose's are kept (read-only: copy before changing)."""
        cached = self._cache.get(name)
        if cached is not None and cached[0] == pose:
            return cached[1], cached[2]
        view = self._view(name)
        origin = pose.to_world(view.centre)
        maps = None
        pano = self._pano.get(name)
        if pano is not None:
            hits, (x0, y0, x1, y1, w0, w1, s0, s1) = pano
            shift = (-pose.heading / (2.0 * math.pi) * self._pano_width) % self._pano_width
            if shift:
                hits = dataclasses.replace(hits, a=hits.a + np.float32(shift))
                x0 = cv2.scaleAdd(s0, shift, x0)
                x1 = cv2.scaleAdd(s1, shift, x1)
            maps = (x0, y0, x1, y1, w0, w1)
        else:
            hits = cast_box(
                self.room_table,
                origin,
                view.rays32,
                pose.heading,
                None,
                view.apix_tex,
                z_slab=self._z_slab.get(name),
            )
        if self.box_tables:
            hits = hits.copy() if pano is not None else hits
            for table in self.box_tables:
                self._cast_box(view, table, origin, pose, hits)
            maps = None
        image = sample(self.atlas, maps if maps is not None else atlas_maps(self._luts, hits))
        cv2.copyTo(view.overlay, view.overlay_mask, image)
        self._cache[name] = (pose, hits, image)
        return hits, image

    def _cast_box(self, view: CameraView, table: FaceTable, origin, pose: Pose, hits: Hits):
        """Cast one box into ``hits``; returns the image rectangle it may cover (None:
        not in the image)."""
        rect = _box_rect(view, table, pose)
        if rect is None:
            return None
        rect = (0, 0, view.width, view.height) if rect == "full" else rect
        cast_box(table, origin, view.rays32, pose.heading, hits, view.apix_tex, rect)
        return rect

    def _render_view(self, name: str, pose: Pose, tables: Sequence[FaceTable]) -> RenderedView:
        """One view: a new image, hits possibly shared with the cache."""
        view = self._view(name)
        hits, background = self._background(name, pose)
        image = background.copy()
        if not tables:
            return RenderedView(image, hits)
        hits = hits.copy()
        origin = pose.to_world(view.centre)
        rects = [self._cast_box(view, table, origin, pose, hits) for table in tables]
        rects = [r for r in rects if r is not None]
        if rects:
            x0 = min(r[0] for r in rects)
            y0 = min(r[1] for r in rects)
            x1 = max(r[2] for r in rects)
            y1 = max(r[3] for r in rects)
            sl = (slice(y0, y1), slice(x0, x1))
            image[sl] = sample(self.atlas, atlas_maps(self._luts, hits.crop(sl)))
            cv2.copyTo(view.overlay[sl], view.overlay_mask[sl], image[sl])
        return RenderedView(image, hits)


def _panorama_lookup(view: CameraView, item, forward_u: float, luts):
    """(hits, atlas maps with scales) of a view of the panorama atlas ``item`` at heading 0
    (read-only)."""
    a0, b0 = equirect_coords(*view.rays64, item.w, item.h, forward_u)
    fp = (view.apix * (item.h / math.pi)).astype(np.float32)
    shape = (view.height, view.width)
    hits = Hits(
        t=np.full(shape, np.inf, np.float32),
        a=(a0 + item.x).astype(np.float32),
        b=(b0 + item.y).astype(np.float32),
        fp=fp,
        label=np.full(shape, LABEL_PANORAMA, np.int8),
        shade=np.ones(shape, np.float32),
    )
    for arr in hits.arrays():
        arr.setflags(write=False)
    return hits, atlas_maps(luts, hits, with_scales=True)


def _box_rect(view: CameraView, table: FaceTable, pose: Pose):
    """Conservative image rectangle (x0, y0, x1, y1) holding the box's silhouette, None if
    the box is certainly not in the image, "full" when no safe bound is known."""
    h = table.half
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    local = signs * h
    c, s = table.cos_yaw, table.sin_yaw
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    corners = local @ rot.T + table.centre
    pts = [corners]
    for i in range(8):
        for j in range(i + 1, 8):
            if bin(i ^ j).count("1") == 1:
                tt = np.linspace(0.0, 1.0, 24)[:, None]
                pts.append(corners[i] * (1 - tt) + corners[j] * tt)
    pts = np.concatenate(pts)
    rel = pose.to_world(view.centre) - table.centre
    local = np.array([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], rel[2]])
    if np.all(np.abs(local) < table.half + 0.01):
        return "full"  # the camera is inside the box
    cam = pose.to_robot(pts) - view.centre
    cam = cam @ view.rot  # robot -> camera: v_cam = R^T v_robot
    x, y, _, theta = view.lens.project_raw(cam)
    # the invisible region is convex (the FF's back half-space, the cone behind the
    # fisheye's field of view): a box with all its corners there is not seen at all
    hidden = theta > (view.lens.theta_max if view.is_fisheye else math.pi / 2)
    if hidden[:8].all():
        return None
    limit = math.pi - 0.2 if view.is_fisheye else math.pi / 2 - 0.02
    if not np.all(theta < limit):
        return "full"
    margin = 3
    x0 = max(int(math.floor(x.min())) - margin, 0)
    y0 = max(int(math.floor(y.min())) - margin, 0)
    x1 = min(int(math.ceil(x.max())) + margin + 1, view.width)
    y1 = min(int(math.ceil(y.max())) + margin + 1, view.height)
    if x0 >= x1 or y0 >= y1:
        return None
    return (x0, y0, x1, y1)


def expose(image: np.ndarray, gain: float, sigma: float, rng: np.random.Generator):
    """image * gain + N(0, sigma^2), rounded and saturated to uint8."""
    img = image.astype(np.float32)
    if sigma > 0:
        noise = rng.standard_normal(image.shape, dtype=np.float32)
        return cv2.addWeighted(img, gain, noise, sigma, 0.0, dtype=cv2.CV_8U)
    return cv2.convertScaleAbs(img, alpha=gain)
