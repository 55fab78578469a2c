"""Summaries of timing samples shared by the service's status and the benchmarks."""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from typing import Any


def percentiles(values: Iterable[float], ps: tuple[float, ...], digits: int) -> list[float | None]:
    """The ``ps`` quantiles (0-1, nearest rank) of ``values``, rounded to ``digits``; None
    for each when there are no values."""
    v = sorted(values)
    return [round(v[min(len(v) - 1, int(p * len(v)))], digits) if v else None for p in ps]


class Timings:
    """The newest ``keep`` durations of one stage (ms), added from one thread and read from
    another (a deque's append and copy are atomic)."""

    def __init__(self, keep: int = 300) -> None:
        self._ms: deque[float] = deque(maxlen=keep)

    def add(self, ms: float) -> None:
        self._ms.append(ms)

    def summary(self) -> dict[str, Any]:
        """Its median and 95th percentile (ms; None before any sample)."""
        p50, p95 = percentiles(list(self._ms), (0.5, 0.95), 2)
        return {"ms_p50": p50, "ms_p95": p95}
