"""Box-room scene (parallax): floor, walls and ceiling carrying real photos, plus boxes.

Every surface is a face of a (yawed) box: the room is a box seen from inside, obstacles are
boxes seen from outside. A face's photo is centre-cropped to the face's aspect ratio and
printed upright as a viewer facing the face sees it (walls: top of the photo at the ceiling;
floor: top of the photo towards world +x). A box's four sides share one photo wrapped around
it like a label; its top carries a centre crop of the same photo.

Faces are numbered ``k = 2 * axis + (side > 0)`` in the box's own frame (axis 0 = x, 1 = y,
2 = z; side -1 / +1 = the face at ``-half`` / ``+half``). ``FaceTable`` holds, per face, the
affine map from the hit point's in-plane coordinate to level-0 atlas coordinates (see
``assets``) and the photo's texel density (texels per metre), used to pick the mip level.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .assets import Atlas
from .geometry import LABEL_CEILING, LABEL_FLOOR, LABEL_WALL, Box

__all__ = ["FaceTable", "RoomScene", "face_table"]


@dataclass(frozen=True)
class RoomScene:
    """A room ``[x0, x1] x [y0, y1] x [0, height]`` (world frame, metres) with a photo on
    each face and static ``boxes`` standing on the floor. ``front`` is the wall at ``x1``,
    ``left`` at ``y1``, ``back`` at ``x0``, ``right`` at ``y0``."""

    x0: float = -1.8
    x1: float = 3.2
    y0: float = -2.4
    y1: float = 2.4
    height: float = 2.7
    floor: str = "budapest1"
    ceiling: str = "boat4"
    front: str = "boat1"
    left: str = "weir1"
    back: str = "boat4"
    right: str = "exposure1"
    boxes: tuple[Box, ...] = field(default_factory=tuple)

    kind = "room"

    def as_box(self) -> Box:
        return Box(
            centre=((self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2),
            size=(self.x1 - self.x0, self.y1 - self.y0, self.height),
            texture=None,
            label=LABEL_WALL,
        )

    def face_textures(self) -> tuple[str, ...]:
        """Photo of each face k = 0..5 (x0, x1, y0, y1, floor, ceiling)."""
        return (self.back, self.front, self.right, self.left, self.floor, self.ceiling)


@dataclass(frozen=True, eq=False)
class FaceTable:
    """Per-face lookup tables of one box (arrays of length 6, float64)."""

    centre: np.ndarray  # (3,) box centre
    half: np.ndarray  # (3,) half extents
    cos_yaw: float
    sin_yaw: float
    alpha_a: np.ndarray  # A = alpha_a + beta_a * u_coord
    beta_a: np.ndarray
    alpha_b: np.ndarray  # B = alpha_b + beta_b * v_coord
    beta_b: np.ndarray
    density: np.ndarray  # level-0 texels per metre
    label: np.ndarray  # int8
    inside: bool
    shade: np.ndarray  # brightness factor of each face (fixed light, view-independent)


def _crop(tex_w: float, tex_h: float, face_w: float, face_h: float) -> tuple[float, ...]:
    """Normalised centre crop (u0, v0, u1, v1) of a photo matching the face's aspect."""
    r_face = face_w / face_h
    r_tex = tex_w / tex_h
    if r_tex > r_face:
        cw = r_face / r_tex
        return (0.5 - cw / 2, 0.0, 0.5 + cw / 2, 1.0)
    ch = r_tex / r_face
    return (0.0, 0.5 - ch / 2, 1.0, 0.5 + ch / 2)


def _in_plane(axis: int, side: int, inside: bool) -> tuple[int, float, int, float]:
    """(iu, sign_u, iv, sign_v) such that u_norm = (sign_u * p[iu] + h[iu]) / (2 h[iu])
    runs left to right and v_norm top to bottom as the face's viewer sees it."""
    if axis == 2:
        return 1, -1.0, 0, -1.0
    n_visible = np.zeros(3)
    n_visible[axis] = -side if inside else side
    right = np.cross(-n_visible, np.array([0.0, 0.0, 1.0]))
    iu = 1 - axis
    return iu, float(np.sign(right[iu])), 2, -1.0


def face_table(
    box: Box, atlas: Atlas, inside: bool = False, textures: tuple[str, ...] | None = None
) -> FaceTable:
    """Face tables of ``box`` (a room when ``inside``, with one photo per face given by
    ``textures`` in face order) for lookups in ``atlas``."""
    half = box.half
    alpha_a = np.zeros(6)
    beta_a = np.zeros(6)
    alpha_b = np.zeros(6)
    beta_b = np.zeros(6)
    density = np.zeros(6)
    label = np.full(6, box.label, np.int8)

    if not inside and box.texture is None:
        # flat-coloured robot part: geometry only (its pixels are painted, not looked up)
        return _table(box, alpha_a, beta_a, alpha_b, beta_b, density, label, inside)
    if not inside:
        item = atlas.items[box.texture]
        widths = {0: 2 * half[1], 1: 2 * half[0]}  # side faces' horizontal extent
        perimeter = 2 * (widths[0] + widths[1])
        side_crop = _crop(item.w, item.h, perimeter, 2 * half[2])
        order = [(0, 1), (1, 1), (0, -1), (1, -1)]  # +x, +y, -x, -y: walking to the right
    for k in range(6):
        axis, side = divmod(k, 2)
        side = 1 if side else -1
        iu, su, iv, sv = _in_plane(axis, side, inside)
        fw, fh = 2 * half[iu], 2 * half[iv]
        if inside:
            item = atlas.items[textures[k]]
            crop = _crop(item.w, item.h, fw, fh)
            if axis == 2:
                label[k] = LABEL_FLOOR if side < 0 else LABEL_CEILING
        elif axis == 2:
            crop = _crop(item.w, item.h, fw, fh)
            crop = _shrink(crop, 0.6)
        else:
            idx = order.index((axis, side))
            u_start = sum(widths[a] for a, _ in order[:idx]) / perimeter
            span = widths[axis] / perimeter
            u0 = side_crop[0] + (side_crop[2] - side_crop[0]) * u_start
            u1 = u0 + (side_crop[2] - side_crop[0]) * span
            crop = (u0, side_crop[1], u1, side_crop[3])
        cu = (crop[2] - crop[0]) * item.w
        cv = (crop[3] - crop[1]) * item.h
        alpha_a[k] = item.x + crop[0] * item.w + cu / 2
        beta_a[k] = cu * su / (2 * half[iu])
        alpha_b[k] = item.y + crop[1] * item.h + cv / 2
        beta_b[k] = cv * sv / (2 * half[iv])
        density[k] = max(cu / fw, cv / fh)
    return _table(box, alpha_a, beta_a, alpha_b, beta_b, density, label, inside)


# soft light from above, slightly from the front left (world frame): faces get
# 0.8 + 0.2 * (n . light), so corners and box sides read as 3D, identically in every view
_LIGHT = np.array([0.3, 0.2, 0.933])


def _table(box, alpha_a, beta_a, alpha_b, beta_b, density, label, inside) -> FaceTable:
    yaw = math.radians(box.yaw_deg)
    shade = np.zeros(6)
    for k in range(6):
        axis, side = divmod(k, 2)
        n = np.zeros(3)
        n[axis] = (1.0 if side else -1.0) * (-1.0 if inside else 1.0)
        n = np.array(
            [
                math.cos(yaw) * n[0] - math.sin(yaw) * n[1],
                math.sin(yaw) * n[0] + math.cos(yaw) * n[1],
                n[2],
            ]
        )
        shade[k] = 0.8 + 0.2 * float(n @ _LIGHT)
    return FaceTable(
        shade=shade,
        centre=box.centre3,
        half=box.half,
        cos_yaw=math.cos(yaw),
        sin_yaw=math.sin(yaw),
        alpha_a=alpha_a,
        beta_a=beta_a,
        alpha_b=alpha_b,
        beta_b=beta_b,
        density=density,
        label=label,
        inside=inside,
    )


def _shrink(crop: tuple[float, ...], factor: float) -> tuple[float, ...]:
    cu, cv = (crop[0] + crop[2]) / 2, (crop[1] + crop[3]) / 2
    hu, hv = (crop[2] - crop[0]) * factor / 2, (crop[3] - crop[1]) * factor / 2
    return (cu - hu, cv - hv, cu + hu, cv + hv)
