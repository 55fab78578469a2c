"""Tap-to-go's controller: a goal (a floor point to drive to, or a heading to face) and the
speeds that reach it within the speed and acceleration limits, turning on the spot first when
it lies far to the side."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from stitching.scenes.geometry import Pose

from ..settings import Settings
from .view import VideoView

GOAL_TOLERANCE_M = 0.03
FACE_TOLERANCE_RAD = 0.02
#: Beyond this heading error the robot turns on the spot before driving to a goal.
TURN_FIRST_RAD = 0.35
GAIN_LINEAR = 1.2  # 1/s
GAIN_ANGULAR = 2.5  # 1/s


def wrap(angle: float) -> float:
    """``angle`` in (-pi, pi]."""
    return math.atan2(math.sin(angle), math.cos(angle))


def limit(value: float, bound: float) -> float:
    return max(-bound, min(bound, value))


def approach(current: float, target: float, step: float) -> float:
    """``current`` moved toward ``target`` by at most ``step``."""
    return current + limit(target - current, step)


@dataclass
class Goal:
    """A tap-to-go target in the world frame: ``goto`` a floor point (x, y metres) or
    ``face`` a heading (radians); (u, v) is where it was tapped in the video."""

    kind: Literal["goto", "face"]
    x: float
    y: float
    heading: float
    u: float
    v: float

    def as_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "x": round(self.x, 4),
            "y": round(self.y, 4),
            "heading": round(self.heading, 4),
            "u": round(self.u, 1),
            "v": round(self.v, 1),
        }


def toward(goal: Goal, pose: tuple[float, float, float], s: Settings) -> tuple[float, float] | None:
    """(linear, angular) from ``pose`` (x, y, heading) toward ``goal``; None once reached."""
    x, y, heading = pose
    if goal.kind == "goto":
        dx, dy = goal.x - x, goal.y - y
        distance = math.hypot(dx, dy)
        if distance < GOAL_TOLERANCE_M:
            return None
        error = wrap(math.atan2(dy, dx) - heading)
        angular = _turn(error, s)
        if abs(error) > TURN_FIRST_RAD:
            return 0.0, angular
        # Slow enough to stop at the goal: v <= sqrt(2 a d).
        linear = min(
            s.max_linear, GAIN_LINEAR * distance, math.sqrt(2 * s.max_linear_accel * distance)
        )
        return linear * math.cos(error), angular
    error = wrap(goal.heading - heading)
    if abs(error) < FACE_TOLERANCE_RAD:
        return None
    return 0.0, _turn(error, s)


def _turn(error: float, s: Settings) -> float:
    rate = min(
        s.max_angular,
        GAIN_ANGULAR * abs(error),
        math.sqrt(2 * s.max_angular_accel * abs(error)),
    )
    return math.copysign(rate, error)


def planned_path(
    goal: Goal | None, pose: tuple[float, float, float], view: VideoView | None
) -> list[list[float]]:
    """The straight way to a ``goto`` goal as video pixels (for the page to draw), or []."""
    if goal is None or goal.kind != "goto" or view is None or view.ground is None:
        return []
    x, y, h = pose
    t = np.linspace(0.0, 1.0, 16)[:, None]
    world = np.array([x, y, 0.0]) + t * np.array([goal.x - x, goal.y - y, 0.0])
    pixels = view.ground.to_pixels(Pose(x, y, h).to_robot(world)[:, :2])
    return np.round(pixels[np.isfinite(pixels).all(axis=1)], 1).tolist()
