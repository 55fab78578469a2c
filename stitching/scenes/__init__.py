"""Ground-truth scenes: a telepresence robot head's forward wide-angle camera (FF) and
downward fisheye (DF) rendered looking at a real scene, with the true FF -> DF pixel
correspondences. numpy + OpenCV only; the photos ship in ``stitching/data``.

>>> rig = RIGS["room_a"]                      # read-only mapping name -> Rig
>>> pair = render_pair(rig, Pose(), noise_sigma=0.0, seed=0, ff_gain=1.0, df_gain=1.0)
>>> pair.ff, pair.df                          # (480, 640, 3) uint8 BGR
>>> pair.truth_ff, pair.truth_df              # (N, 2) float64 (x, y) pixels
>>> ff, df = Renderer(rig).render(Pose(x=0.3, heading=0.1))   # fast path, no truth
>>> for ff, df in moving_obstacle_sequence(rig, n_frames=60, noise_sigma=2.0, seed=0): ...
>>> for ff, df in turning_sequence(rig, n_frames=60, deg_per_frame=0.5): ...

Conventions (all modules):

- pixels: ``(x, y)``, pixel centres at integer coordinates (OpenCV), origin at the centre of
  the top-left pixel;
- camera frame: ``x`` right, ``y`` down, ``z`` forward along the optical axis (OpenCV);
- robot frame: origin on the floor under the robot, ``x`` forward, ``y`` left, ``z`` up;
- world frame: floor at ``z = 0``, ``z`` up; ``Pose(x, y, heading)`` puts the robot at
  ``(x, y)`` metres turned ``heading`` radians counter-clockwise (left) about ``z``;
- lengths in metres, angles in radians unless a name ends in ``_deg``; noise in grey levels
  (0-255 scale), gains are exposure factors.

Modules: ``geometry`` (poses, boxes, labels), ``lenses``, ``rigs`` and ``camera`` (the
cameras), ``room``, ``panorama`` and ``assets`` (the scenes and their texture atlas),
``raycast``, ``texture`` and ``render`` (the renderer: ray casting, texture sampling, the
two views), ``truth`` (``render_pair``: the ground truth), ``sequences``, ``preview``.

Scenes: a panorama at infinity (both optical centres at one point: no parallax, the truth
is the pure rotation mapping) or a photo-textured box room with box obstacles (centres 5-15
cm apart: parallax). Rendering is anti-aliased by per-pixel mip-level selection from each
pixel's footprint on the surface (trilinear lookups in a mip atlas), so the views look like
real camera images where the fisheye compresses the scene.
"""

from .camera import CameraResponse, random_response
from .geometry import (
    LABEL_BODY,
    LABEL_CEILING,
    LABEL_FLOOR,
    LABEL_NONE,
    LABEL_OBSTACLE,
    LABEL_PANORAMA,
    LABEL_PERSON,
    LABEL_WALL,
    Box,
    CameraMount,
    Pose,
)
from .lenses import DivisionLens, EquidistantFisheye, KannalaBrandtFisheye, RadialTangentialLens
from .panorama import PanoramaScene
from .render import Renderer
from .rigs import RIGS, Camera, Rig
from .room import RoomScene
from .sequences import moving_obstacle_path, moving_obstacle_sequence, turning_sequence
from .truth import RenderedPair, render_pair

__all__ = [
    "LABEL_BODY",
    "LABEL_CEILING",
    "LABEL_FLOOR",
    "LABEL_NONE",
    "LABEL_OBSTACLE",
    "LABEL_PANORAMA",
    "LABEL_PERSON",
    "LABEL_WALL",
    "RIGS",
    "Box",
    "Camera",
    "CameraMount",
    "CameraResponse",
    "DivisionLens",
    "EquidistantFisheye",
    "KannalaBrandtFisheye",
    "PanoramaScene",
    "Pose",
    "RadialTangentialLens",
    "RenderedPair",
    "Renderer",
    "Rig",
    "RoomScene",
    "moving_obstacle_path",
    "moving_obstacle_sequence",
    "random_response",
    "render_pair",
    "turning_sequence",
]
