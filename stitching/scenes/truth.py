"""Ground truth of a rendered pair: the true FF -> DF pixel correspondences, depths, labels.

:func:`render_pair` renders both views (:meth:`.render.Renderer.render_views`), then casts
the FF rays in float64 (:mod:`.raycast`), checks in float64 whether the DF sees each FF
pixel's 3D point (a ray cast from the DF's optical centre towards the point, compared with
the point's depth: occlusion by obstacles or the robot's body removes it) and projects it
into the DF.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .geometry import LABEL_BODY, LABEL_NONE, Box, Pose
from .raycast import surface_distance
from .render import Renderer, expose
from .rigs import Rig
from .room import FaceTable

__all__ = ["RenderedPair", "render_pair"]


@dataclass(frozen=True, eq=False)
class RenderedPair:
    """One rendered FF/DF frame pair with ground truth.

    ``ff``, ``df``: (H, W, 3) uint8 BGR. ``ff_valid``, ``df_valid``: (H, W) bool, True where
    the pixel images the scene (False outside the fisheye's image circle and on the robot's
    own body). ``truth_ff``, ``truth_df``: (N, 2) float64 (x, y) pixel coordinates (pixel
    centres at integers): every FF pixel (stride 1, row-major order) whose 3D point the DF
    also sees, and the DF pixel that sees that point. ``ff_depth``, ``df_depth``: (H, W)
    float32 distance (metres) from the optical centre along each pixel's ray, ``inf`` for
    the panorama. ``ff_label``, ``df_label``: (H, W) int8 ``LABEL_*`` codes of what each pixel
    images (``geometry.LABEL_*``). ``truth_depth``: (N,) float64 FF depth (metres) of each
    truth point, ``inf`` on the panorama. Truth, depths and labels do not depend on the
    noise or the gains the images were rendered with.
    """

    rig: Rig
    pose: Pose
    ff: np.ndarray
    df: np.ndarray
    ff_valid: np.ndarray
    df_valid: np.ndarray
    truth_ff: np.ndarray
    truth_df: np.ndarray
    truth_depth: np.ndarray
    ff_depth: np.ndarray
    df_depth: np.ndarray
    ff_label: np.ndarray
    df_label: np.ndarray

    @property
    def overlap_fraction(self) -> float:
        """Share of the FF image's pixels that have a true DF correspondence."""
        return len(self.truth_ff) / float(self.ff.shape[0] * self.ff.shape[1])


def render_pair(
    rig: Rig,
    pose: Pose = Pose(),  # noqa: B008 - frozen dataclass, safe default
    noise_sigma: float = 0.0,
    seed: int = 0,
    ff_gain: float = 1.0,
    df_gain: float = 1.0,
    obstacles: Sequence[Box] | None = None,
    renderer: Renderer | None = None,
) -> RenderedPair:
    """Render both views of ``rig`` at ``pose`` and the true FF -> DF correspondences.

    ``noise_sigma``: std of additive Gaussian sensor noise in grey levels (per channel,
    independent per pixel; seeded by ``seed``); ``ff_gain``/``df_gain``: exposure factors
    applied before the noise; ``obstacles``: extra world-frame boxes; ``renderer``: reuse a
    ``Renderer(rig)`` built earlier (saves the per-rig precomputation)."""
    r = renderer if renderer is not None and renderer.rig is rig else Renderer(rig)
    ff_view, df_view = r.render_views(pose, obstacles)
    ff, df = ff_view.image, df_view.image
    ff_hits, df_hits = ff_view.hits, df_view.hits
    rng = np.random.default_rng(seed)
    if noise_sigma > 0 or ff_gain != 1.0 or df_gain != 1.0:
        ff = expose(ff, ff_gain, noise_sigma, rng)
        df = expose(df, df_gain, noise_sigma, rng)

    ff_label = np.where(r.ff.body_mask, LABEL_BODY, ff_hits.label).astype(np.int8)
    df_label = np.where(r.df.body_mask, LABEL_BODY, df_hits.label).astype(np.int8)
    ff_label[~r.ff.valid] = LABEL_NONE
    df_label[~r.df.valid] = LABEL_NONE
    ff_valid = r.ff.valid & ~r.ff.body_mask
    df_valid = r.df.valid & ~r.df.body_mask
    ff_depth = np.where(r.ff.body_mask, r.ff.body_depth, ff_hits.t).astype(np.float32)
    df_depth = np.where(r.df.body_mask, r.df.body_depth, df_hits.t).astype(np.float32)

    truth_ff, truth_df, truth_depth = _correspondences(
        r, r.scene_tables(pose, obstacles), pose, ff_valid
    )
    return RenderedPair(
        rig=rig,
        pose=pose,
        ff=ff,
        df=df,
        ff_valid=ff_valid,
        df_valid=df_valid,
        truth_ff=truth_ff,
        truth_df=truth_df,
        truth_depth=truth_depth,
        ff_depth=ff_depth,
        df_depth=df_depth,
        ff_label=ff_label,
        df_label=df_label,
    )


def _correspondences(
    r: Renderer, world_tables: Sequence[FaceTable], pose: Pose, ff_valid: np.ndarray
):
    """True correspondences (float64 throughout): every valid FF pixel's 3D point (or, for
    the panorama, direction) among the ``world_tables``' surfaces, kept if the DF's ray
    towards it reaches it unoccluded."""
    ys, xs = np.nonzero(ff_valid)
    d = r.ff.rays64[:, ys, xs].T @ pose.rotation.T  # (N, 3) world directions
    o_ff = pose.to_world(r.ff.centre)
    o_df = pose.to_world(r.df.centre)
    t = surface_distance(world_tables, o_ff, np.ascontiguousarray(d.T))
    finite = np.isfinite(t)
    points = o_ff + d * np.where(finite, t, 0.0)[:, None]
    # direction from the DF centre: towards the point, or along the ray for the panorama
    v = np.where(finite[:, None], points - o_df, d)
    norm = np.linalg.norm(v, axis=1)
    dist = np.where(finite, norm, np.inf)
    u = v / norm[:, None]
    v_cam = (u @ pose.rotation) @ r.df.rot  # world -> robot -> DF camera
    pix, in_df = r.df.lens.project(v_cam)
    # depth test: the first surface along the DF's ray must be the point itself
    idx = np.nonzero(in_df)[0]
    t_df = surface_distance(world_tables, o_df, np.ascontiguousarray(u[idx].T))
    seen = np.where(
        np.isfinite(dist[idx]), t_df >= dist[idx] * (1.0 - 1e-6) - 1e-7, ~np.isfinite(t_df)
    )
    keep = idx[seen]
    truth_ff = np.stack([xs[keep], ys[keep]], axis=1).astype(np.float64)
    return truth_ff, pix[keep].astype(np.float64), np.where(finite, t, np.inf)[keep]
