"""Named telepresence-robot head rigs: two cameras, the scene they look at, the robot body.

Every rig has a forward-facing wide-angle camera (FF, 640x480) and a downward-facing fisheye
(DF, 640x480) on a head 1.0-1.5 m above the floor. The first seven use the lens families of the
lens prior's rotation-only start (division-model FF, equidistant DF); the others use families
that the prior's models only approximate, rendered exactly (Brown-Conrady, rational,
Kannala-Brandt mappings and published calibrations). The
floor just ahead of the robot, at the bottom of the FF image, is also seen by the forward part
of the DF (the overlap). Panorama rigs have both optical centres at one point (no parallax);
room rigs have them 5-15 cm apart. Where the DF's full image circle would see far up the
forward view, a "chin" of the head housing in front of the DF hides the upper part of its
forward field (visible as dark plastic in the DF image), as on real robots.
"""

from __future__ import annotations

import dataclasses
import types
from dataclasses import dataclass, field

import numpy as np

from .assets import PLAIN
from .geometry import LABEL_BODY, Box, CameraMount
from .lenses import (
    CALIBRATIONS,
    DivisionLens,
    EquidistantFisheye,
    KannalaBrandtFisheye,
    Lens,
    RadialTangentialLens,
)
from .panorama import PanoramaScene
from .room import RoomScene

__all__ = ["RIGS", "Camera", "Rig"]


@dataclass(frozen=True)
class Camera:
    """A lens at a mount (see ``geometry.CameraMount`` for the orientation convention)."""

    lens: Lens
    mount: CameraMount

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.lens.width, self.lens.height


@dataclass(frozen=True)
class Rig:
    """A robot head: ``ff`` and ``df`` cameras, the ``scene`` they see, the robot's own
    ``body`` parts (robot-frame boxes, flat colours; they hide part of the DF's view)."""

    name: str
    scene: PanoramaScene | RoomScene
    ff: Camera
    df: Camera
    body: tuple[Box, ...] = field(default_factory=tuple)
    description: str = ""

    @property
    def baseline(self) -> float:
        """Distance between the two optical centres, metres."""
        return float(np.linalg.norm(self.ff.mount.centre - self.df.mount.centre))

    @property
    def height(self) -> float:
        """FF optical centre's height above the floor, metres."""
        return float(self.ff.mount.position[2])

    def summary(self) -> dict[str, float | str]:
        """The rig's parameters for tables (degrees, metres)."""
        ff, df = self.ff.lens, self.df.lens
        return {
            "name": self.name,
            "scene": self.scene.kind,
            "ff_lens": type(ff).__name__,
            "df_lens": getattr(df, "mapping", type(df).__name__),
            "ff_hfov": round(ff.hfov_deg, 1),
            "ff_tilt": self.ff.mount.pitch_deg,
            "ff_roll": self.ff.mount.roll_deg,
            "df_fov": df.fov_deg,
            "df_circle": "full" if df.circle_inside_frame else "cropped",
            "df_tilt": round(90.0 - self.df.mount.pitch_deg, 1),
            "df_rot": self.df.mount.roll_deg,
            "baseline": round(self.baseline, 3),
            "height": self.height,
        }


def _chin(ff_pos, df_pos, drop: float, width: float) -> Box:
    """Lower lip of the head's front bezel, between the DF and the scene ahead: a 3 cm
    thick plate whose front face is 1 cm behind the FF's optical centre (so the FF, looking
    forward, never sees it), reaching ``drop`` m below the DF's centre, ``width`` m wide."""
    depth = 0.03
    front = ff_pos[0] - 0.01
    top = df_pos[2] + 0.03
    bottom = df_pos[2] - drop
    return Box(
        centre=(front - depth / 2, df_pos[1]),
        size=(depth, width, top - bottom),
        z0=bottom,
        texture=None,
        colour=(52, 50, 48),
        label=LABEL_BODY,
    )


def _rig(
    name: str,
    scene,
    *,
    height: float,
    ff_hfov: float,
    ff_kappa: float,
    df_fov: float,
    df_radius: float,
    ff_principal: tuple[float, float] = (0.0, 0.0),
    df_centre: tuple[float, float] = (0.0, 0.0),
    **mounting,
) -> Rig:
    """A rig of the prior's rotation-only families (division FF, equidistant DF)."""
    return _lens_rig(
        name,
        scene,
        DivisionLens.from_fov(ff_hfov, ff_kappa, principal_offset=ff_principal),
        EquidistantFisheye.from_circle(df_fov, df_radius, centre_offset=df_centre),
        height=height,
        **mounting,
    )


def _lens_rig(
    name: str,
    scene,
    ff_lens: Lens,
    df_lens: Lens,
    *,
    height: float,
    ff_tilt: float,
    ff_roll: float = 0.0,
    df_tilt: float,
    df_rot: float,
    df_offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
    chin: tuple[float, float] | None = None,
    description: str = "",
) -> Rig:
    ff_pos = (0.12, 0.0, height)
    df_pos = (ff_pos[0] + df_offset[0], ff_pos[1] + df_offset[1], ff_pos[2] + df_offset[2])
    ff = Camera(ff_lens, CameraMount(ff_pos, pitch_deg=ff_tilt, roll_deg=ff_roll))
    df = Camera(df_lens, CameraMount(df_pos, pitch_deg=90.0 - df_tilt, roll_deg=df_rot))
    body = (_chin(ff_pos, df_pos, *chin),) if chin is not None else ()
    return Rig(name, scene, ff, df, body, description)


_ROOM_A = RoomScene(
    x0=-1.8,
    x1=3.2,
    y0=-2.4,
    y1=2.4,
    height=2.7,
    floor="weir1",
    ceiling="boat4",
    front="boat1",
    left="budapest1",
    back="boat4",
    right="exposure1",
    boxes=(
        Box(centre=(1.25, 0.45), size=(0.6, 0.5, 0.45), yaw_deg=20.0, texture="newspaper1"),
        Box(centre=(2.3, -1.2), size=(0.8, 0.8, 0.9), yaw_deg=-12.0, texture="boat1"),
        Box(centre=(0.9, -1.3), size=(0.45, 0.9, 0.7), yaw_deg=5.0, texture="exposure1"),
    ),
)

_ROOM_B = RoomScene(
    x0=-2.2,
    x1=2.8,
    y0=-2.9,
    y1=2.1,
    height=2.5,
    floor="newspaper1",
    ceiling="budapest1",
    front="exposure1",
    left="boat4",
    back="weir1",
    right="boat1",
    boxes=(
        Box(centre=(1.1, -0.35), size=(0.5, 0.7, 0.55), yaw_deg=-25.0, texture="weir1"),
        Box(centre=(1.9, 0.9), size=(0.7, 0.5, 1.1), yaw_deg=10.0, texture="budapest1"),
        Box(centre=(0.7, 1.2), size=(0.4, 0.4, 0.35), yaw_deg=40.0, texture="boat1"),
        Box(centre=(-1.0, -1.6), size=(0.9, 0.6, 0.8), yaw_deg=0.0, texture="newspaper1"),
    ),
)

_RIGS = [
    _rig(
        "pano_level",
        PanoramaScene("deck", forward_u=0.72),
        height=1.25,
        ff_hfov=110.0,
        ff_kappa=-0.25,
        ff_tilt=10.0,
        df_fov=190.0,
        df_radius=440.0,
        df_tilt=0.0,
        df_rot=0.0,
        description="deck panorama, moderate wide-angle, full-frame DF upright",
    ),
    _rig(
        "pano_odd35",
        PanoramaScene("deck", forward_u=0.30),
        height=1.1,
        ff_hfov=95.0,
        ff_kappa=-0.15,
        ff_tilt=8.0,
        ff_roll=-4.0,
        df_fov=200.0,
        df_radius=440.0,
        df_tilt=5.0,
        df_rot=35.0,
        ff_principal=(-3.0, 2.0),
        description="deck panorama, mild wide-angle, cropped-circle DF rotated 35 deg",
    ),
    _rig(
        "pano_pond_rot180",
        PanoramaScene("jordan_pond", forward_u=0.42),
        height=1.4,
        ff_hfov=125.0,
        ff_kappa=-0.4,
        ff_tilt=12.0,
        ff_roll=3.0,
        df_fov=185.0,
        df_radius=460.0,
        df_tilt=5.0,
        df_rot=180.0,
        ff_principal=(4.0, -3.0),
        df_centre=(3.0, -2.0),
        description="pond panorama, strong wide-angle, cropped-circle DF upside down",
    ),
    _rig(
        "room_a",
        _ROOM_A,
        height=1.2,
        ff_hfov=120.0,
        ff_kappa=-0.35,
        ff_tilt=20.0,
        df_fov=190.0,
        df_radius=234.0,
        df_tilt=10.0,
        df_rot=0.0,
        df_offset=(-0.09, 0.0, -0.06),
        chin=(0.035, 0.3),
        description="room A, full-circle DF upright behind the bezel, 11 cm baseline",
    ),
    _rig(
        "room_rot90",
        _ROOM_B,
        height=1.35,
        ff_hfov=105.0,
        ff_kappa=-0.25,
        ff_tilt=15.0,
        ff_roll=2.0,
        df_fov=185.0,
        df_radius=236.0,
        df_tilt=20.0,
        df_rot=90.0,
        df_offset=(-0.08, 0.02, -0.07),
        chin=(0.03, 0.3),
        df_centre=(-2.0, 1.0),
        description="room B, full-circle DF rotated 90 deg, 11 cm baseline",
    ),
    _rig(
        "room_wide_rot270",
        _ROOM_A,
        height=1.05,
        ff_hfov=130.0,
        ff_kappa=-0.45,
        ff_tilt=30.0,
        ff_roll=-5.0,
        df_fov=195.0,
        df_radius=236.0,
        df_tilt=5.0,
        df_rot=270.0,
        df_offset=(-0.10, 0.03, -0.10),
        chin=(0.05, 0.32),
        description="room A, very wide FF steeply tilted, full-circle DF rotated 270 deg",
    ),
    _rig(
        "room_odd35",
        _ROOM_B,
        height=1.5,
        ff_hfov=90.0,
        ff_kappa=-0.1,
        ff_tilt=8.0,
        df_fov=190.0,
        df_radius=460.0,
        df_tilt=10.0,
        df_rot=35.0,
        df_offset=(-0.025, 0.0, -0.045),
        description="room B, narrow FF, cropped-circle DF rotated 35 deg, 5 cm baseline",
    ),
]

_KB = KannalaBrandtFisheye
_BROWN = RadialTangentialLens

# Rigs of lens families the prior does not hold exactly: Brown-Conrady, rational and
# fisheye-like wide FFs; equisolid, stereographic, orthographic-like and polynomial DFs;
# principal points up to 3 % of the width off centre, pixel aspect up to 1.02; published
# calibrations (docs/lenses.md); plain floors in the overlap.
_RIGS += [
    _lens_rig(
        "pano_brown_equisolid",
        PanoramaScene("deck", forward_u=0.62),
        _BROWN.from_fov(110.0, -0.28, 0.07, p1=2e-4, p2=-3e-4, principal_offset=(-9.0, 10.0)),
        _KB.from_circle(190.0, 440.0, "equisolid", centre_offset=(11.0, -9.0)),
        height=1.25,
        ff_tilt=10.0,
        df_tilt=0.0,
        df_rot=0.0,
        description="deck panorama, Brown-Conrady FF, cropped-circle equisolid DF",
    ),
    _lens_rig(
        "room_brown_stereo_rot90",
        _ROOM_B,
        _BROWN.from_fov(105.0, -0.26, 0.06, principal_offset=(10.0, -9.0)),
        _KB.from_circle(185.0, 228.0, "stereographic", centre_offset=(-10.0, 9.0)),
        height=1.35,
        ff_tilt=15.0,
        ff_roll=2.0,
        df_tilt=20.0,
        df_rot=90.0,
        df_offset=(-0.08, 0.02, -0.07),
        chin=(0.03, 0.3),
        description="room B, Brown FF, full-circle stereographic DF rotated 90 deg, parallax",
    ),
    _lens_rig(
        "room_plain_floor_equisolid",
        dataclasses.replace(_ROOM_A, floor=PLAIN + "weir1"),
        _BROWN.from_fov(120.0, -0.30, 0.065, principal_offset=(12.0, 9.0)),
        _KB.from_circle(190.0, 228.0, "equisolid", centre_offset=(9.0, 10.0)),
        height=1.2,
        ff_tilt=20.0,
        df_tilt=10.0,
        df_rot=0.0,
        df_offset=(-0.09, 0.0, -0.06),
        chin=(0.035, 0.3),
        description="room A with a plain floor, Brown FF, full-circle equisolid DF, parallax",
    ),
    _lens_rig(
        "pano_rational_tumvi_rot180",
        PanoramaScene("jordan_pond", forward_u=0.42),
        _BROWN(640, 480, 306.0, 306.0, 325.0, 236.0, k1=0.4, k2=0.02, k4=0.75, k5=0.1),
        _KB.scaled(CALIBRATIONS["tum_vi_cam0"], 195.0),
        height=1.4,
        ff_tilt=5.0,
        ff_roll=3.0,
        df_tilt=5.0,
        df_rot=180.0,
        description="pond panorama, rational FF, TUM VI polynomial fisheye upside down",
    ),
    _lens_rig(
        "room_t265_aspect_odd35",
        _ROOM_B,
        _BROWN.from_fov(
            90.0, -0.25, 0.06, k3=-0.004, p1=8e-4, p2=-6e-4,
            principal_offset=(19.0, -10.0), aspect=1.02,
        ),
        _KB.scaled(CALIBRATIONS["t265_fisheye1"], 190.0),
        height=1.5,
        ff_tilt=5.0,
        df_tilt=0.0,
        df_rot=35.0,
        df_offset=(-0.025, 0.0, -0.045),
        description="room B, Brown FF (k3, tangential, aspect 1.02), T265 fisheye at 35 deg",
    ),
    _lens_rig(
        "room_flir_ortho_rot270",
        _ROOM_A,
        _KB.scaled(CALIBRATIONS["flir_fisheye"], 120.0),
        _KB.from_circle(195.0, 227.0, "orthographic-like", centre_offset=(-9.0, -11.0)),
        height=1.05,
        ff_tilt=25.0,
        ff_roll=-4.0,
        df_tilt=5.0,
        df_rot=270.0,
        df_offset=(-0.10, 0.03, -0.10),
        chin=(0.05, 0.32),
        description="room A, FLIR fisheye-like wide FF, orthographic-like DF at 270 deg",
    ),
    _lens_rig(
        "pano_kbwide_equisolid_rot120",
        PanoramaScene("deck", forward_u=0.15),
        _KB(640, 480, 305.6, 305.6, 329.0, 231.0, 160.0, "equidistant", k1=-0.02),
        _KB.from_circle(190.0, 440.0, "equisolid", centre_offset=(-12.0, 6.0)),
        height=1.1,
        ff_tilt=8.0,
        df_tilt=5.0,
        df_rot=120.0,
        description="deck panorama, fisheye-like wide FF, equisolid DF rotated 120 deg",
    ),
    _lens_rig(
        "room_euroc_plain_stereo_rot200",
        dataclasses.replace(_ROOM_B, floor=PLAIN + "boat4"),
        _BROWN.scaled(CALIBRATIONS["euroc_cam0"]),
        _KB.from_circle(190.0, 460.0, "stereographic", centre_offset=(10.0, 9.0)),
        height=1.3,
        ff_tilt=12.0,
        df_tilt=0.0,
        df_rot=200.0,
        df_offset=(-0.05, 0.0, -0.06),
        description="room B with a plain floor, EuRoC FF, cropped-circle stereographic DF",
    ),
]  # fmt: skip

#: Read-only mapping name -> Rig.
RIGS: types.MappingProxyType[str, Rig] = types.MappingProxyType({r.name: r for r in _RIGS})
