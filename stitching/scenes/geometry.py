"""Frames, poses, camera mounts and box geometry of the ground-truth scenes.

Frames (all right-handed, metres, radians unless a name ends in ``_deg``):

- world: ``x`` and ``y`` on the floor, ``z`` up, floor at ``z = 0``.
- robot: origin on the floor under the robot's centre, ``x`` forward, ``y`` left, ``z`` up.
  ``Pose(x, y, heading)`` places the robot frame in the world: translation ``(x, y, 0)`` and
  a turn ``heading`` about ``z`` (counter-clockwise seen from above, i.e. positive = left).
  ``Pose()`` makes robot and world frames coincide.
- camera: OpenCV convention, ``x`` right, ``y`` down, ``z`` forward (optical axis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "LABEL_BODY",
    "LABEL_CEILING",
    "LABEL_FLOOR",
    "LABEL_NONE",
    "LABEL_OBSTACLE",
    "LABEL_PANORAMA",
    "LABEL_PERSON",
    "LABEL_WALL",
    "Box",
    "CameraMount",
    "Pose",
    "rot_x",
    "rot_z",
]

# what a pixel images (the ``*_label`` maps of a RenderedPair)
LABEL_NONE = -1  # outside the lens's image (fisheye corners)
LABEL_PANORAMA = 0  # the panorama, at infinity
LABEL_FLOOR = 1
LABEL_CEILING = 2
LABEL_WALL = 3
LABEL_OBSTACLE = 4  # a static box of the scene
LABEL_PERSON = 5  # a moving obstacle (sequences)
LABEL_BODY = 6  # the robot's own body (not scene: never valid, never truth)


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# camera axes expressed in the robot frame for a camera looking straight forward, level:
# camera x (right) = robot -y, camera y (down) = robot -z, camera z (forward) = robot +x
_CAM_TO_ROBOT_LEVEL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class Pose:
    """Robot pose on the floor: position ``(x, y)`` in metres (world frame) and ``heading``
    in radians about the world ``z`` axis, counter-clockwise from world ``+x``."""

    x: float = 0.0
    y: float = 0.0
    heading: float = 0.0

    @property
    def rotation(self) -> np.ndarray:
        """3x3 robot-to-world rotation."""
        return rot_z(self.heading)

    @property
    def translation(self) -> np.ndarray:
        return np.array([self.x, self.y, 0.0])

    def to_world(self, points_robot: np.ndarray) -> np.ndarray:
        """``(..., 3)`` robot-frame points -> world frame."""
        return np.asarray(points_robot) @ self.rotation.T + self.translation

    def to_robot(self, points_world: np.ndarray) -> np.ndarray:
        """``(..., 3)`` world-frame points -> robot frame."""
        return (np.asarray(points_world) - self.translation) @ self.rotation


@dataclass(frozen=True)
class CameraMount:
    """Where a camera sits on the robot head and where it looks.

    ``position``: optical centre in the robot frame (metres). Orientation, applied in this
    order to a camera that looks straight forward with its image upright:
    ``yaw_deg`` turn left about robot ``z``; ``pitch_deg`` tilt DOWN about the camera ``x``
    axis (90 = looking straight down, image top towards the robot's front); ``roll_deg``
    rotation about the optical axis, positive turns the camera's ``x`` axis towards its ``y``
    axis, so the scene appears rotated counter-clockwise by ``roll_deg`` in the image.
    """

    position: tuple[float, float, float]
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    yaw_deg: float = 0.0

    @property
    def rotation(self) -> np.ndarray:
        """3x3 camera-to-robot rotation: ``v_robot = R @ v_camera``."""
        return (
            rot_z(math.radians(self.yaw_deg))
            @ _CAM_TO_ROBOT_LEVEL
            @ rot_x(-math.radians(self.pitch_deg))
            @ _rot_optical(math.radians(self.roll_deg))
        )

    @property
    def centre(self) -> np.ndarray:
        return np.asarray(self.position, dtype=np.float64)


def _rot_optical(a: float) -> np.ndarray:
    """Rotation about the camera z axis, turning camera x towards camera y by ``a``."""
    return rot_z(a)


@dataclass(frozen=True)
class Box:
    """An axis-aligned (up to ``yaw_deg``) box standing at height ``z0`` above the floor.

    ``centre``: (x, y) of the footprint centre in metres (world frame for scene obstacles,
    robot frame for parts of the robot); ``size``: (sx, sy, sz) extents along the box's own
    x, y, z before the yaw; ``yaw_deg``: turn about z (counter-clockwise seen from above).
    ``texture``: name of a shipped photo printed around the sides (and, centre-cropped, on
    the top); ``colour``: flat BGR colour used when ``texture`` is None (robot parts).
    ``label``: what the truth maps call it (the ``LABEL_*`` codes above).
    """

    centre: tuple[float, float]
    size: tuple[float, float, float]
    yaw_deg: float = 0.0
    z0: float = 0.0
    texture: str | None = "newspaper1"
    colour: tuple[int, int, int] = (60, 60, 60)
    label: int = LABEL_OBSTACLE

    @property
    def half(self) -> np.ndarray:
        return 0.5 * np.asarray(self.size, dtype=np.float64)

    @property
    def centre3(self) -> np.ndarray:
        return np.array([self.centre[0], self.centre[1], self.z0 + 0.5 * self.size[2]])

    @property
    def yaw(self) -> float:
        return math.radians(self.yaw_deg)

    def moved(self, pose: Pose) -> Box:
        """This box, given in the robot frame, expressed in the world frame for ``pose``."""
        c = pose.to_world(np.array([self.centre[0], self.centre[1], 0.0]))
        return Box(
            centre=(float(c[0]), float(c[1])),
            size=self.size,
            yaw_deg=self.yaw_deg + math.degrees(pose.heading),
            z0=self.z0,
            texture=self.texture,
            colour=self.colour,
            label=self.label,
        )

    def corners(self) -> np.ndarray:
        """(8, 3) corners in the frame the box is given in."""
        h = self.half
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        local = signs * h
        return local @ rot_z(self.yaw).T + self.centre3
