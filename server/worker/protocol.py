"""What the service and its stitching worker say to each other (through a pipe: the pixels go
through shared memory, laid out as :class:`Layout` says).

- service -> worker: :class:`Job` one frame pair to stitch; :class:`Load` a model to load beside
  the stream and swap in between two frames once it is built and checked; :class:`Crash`
  (tests); ``child.Stop``.
- worker -> service: :class:`ModelReport` a model swapped in (or refused, the old one kept);
  :class:`Stitched` or :class:`StitchFailed`, one job done; ``child.Ready``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import child
from ..decoding import MAX_INPUT_PIXELS
from ..pairing import NAMES

IN_CAPACITY = MAX_INPUT_PIXELS * 3  # bytes per camera per input slot

Shape = tuple[int, ...]


@dataclass(frozen=True)
class Layout:
    """Where the pixels are: input slot ``s``, camera ``c`` at ``(2 * s + c) * in_capacity``;
    output slot ``s`` at ``s * out_capacity`` (I420). With the worker's settings."""

    in_name: str
    out_name: str
    in_capacity: int
    out_capacity: int
    output_max: tuple[int, int]
    process_width: int
    latency_probe: bool

    def camera(self, buf: memoryview, slot: int, cam: int, shape: Shape) -> np.ndarray:
        return child.array(buf, (2 * slot + cam) * self.in_capacity, shape)

    def output(self, buf: memoryview, slot: int, size: tuple[int, int]) -> np.ndarray:
        w, h = size
        return child.array(buf, slot * self.out_capacity, (h * 3 // 2, w))


@dataclass(frozen=True)
class ModelRef:
    """A model by its id and the file it is loaded from."""

    id: str
    path: str


@dataclass(frozen=True)
class Job:
    """One frame pair in input ``slot`` (a camera's shape, or None when it is down, in
    ``NAMES`` order), to be written to output slot ``slot`` too."""

    seq: int
    slot: int
    shapes: tuple[Shape | None, Shape | None]
    captured: float | None
    notice: str | None

    def shape(self, name: str) -> Shape | None:
        return self.shapes[NAMES.index(name)]


@dataclass(frozen=True)
class Load:
    model: ModelRef


@dataclass(frozen=True)
class Crash:
    """Die as a segfault would (tests)."""

    code: int = 70


@dataclass(frozen=True)
class ModelReport:
    id: str
    ok: bool
    error: str | None = None
    path: str | None = None
    canvas_size: tuple[int, int] | None = None
    out_size: tuple[int, int] | None = None


@dataclass(frozen=True)
class Stitched:
    seq: int
    slot: int
    size: tuple[int, int]
    ms: float  # in all
    stitch_ms: float  # of which the composition (stitch, warp, preview); the rest is output
    mode: str
    model_id: str | None
    captured: float | None


@dataclass(frozen=True)
class StitchFailed:
    seq: int
    error: str
