"""Pairing: the newest fresh frame of each camera, and what to tell the viewer about the others.

A camera counts as present when it is live and its newest frame is younger than
``stale_after_s``; a pair may hold one camera only (degraded mode) or none.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from .sources import CameraFeed, CameraState, Frame

NAMES = ("ff", "df")


@dataclass(frozen=True)
class Pair:
    ff: Frame | None
    df: Frame | None
    #: Changes whenever either camera has a new frame (or comes or goes).
    key: tuple[int, int]
    #: Capture time of the older frame of the pair (``time.time()``), None without frames.
    captured: float | None
    #: What the viewer should be told about missing cameras (None when both are there).
    notice: str | None

    @property
    def complete(self) -> bool:
        return self.ff is not None and self.df is not None

    @property
    def present(self) -> list[str]:
        return [n for n in NAMES if getattr(self, n) is not None]

    @property
    def missing(self) -> list[str]:
        return [n for n in NAMES if getattr(self, n) is None]


def describe_down(feed: CameraFeed, now: float, stale_after_s: float) -> str:
    """'DF camera reconnecting: connection refused' and the like."""
    label = f"{feed.name.upper()} camera"
    if feed.state is CameraState.LIVE:
        frame = feed.latest()
        age = now - frame.captured if frame is not None else float("inf")
        return f"{label}: no frame for {age:.1f} s" if age > stale_after_s else f"{label} live"
    reason = f": {feed.error}" if feed.error else ""
    return f"{label} {feed.state}{reason}"


class Pairer:
    """Takes the newest frame of each camera."""

    def __init__(self, feeds: dict[str, CameraFeed], stale_after_s: float) -> None:
        self.feeds = feeds
        self.stale_after_s = stale_after_s

    def newest(self, now: float | None = None) -> Pair:
        now = time.time() if now is None else now
        frames = {n: self.feeds[n].fresh(self.stale_after_s, now) for n in NAMES}
        key = tuple(0 if f is None else f.seq for f in (frames["ff"], frames["df"]))
        present = [f for f in frames.values() if f is not None]
        captured = min(f.captured for f in present) if present else None
        missing = [n for n in NAMES if frames[n] is None]
        notice = None
        if missing:
            downs = [describe_down(self.feeds[n], now, self.stale_after_s) for n in missing]
            if len(missing) == 2:
                notice = "No camera. " + "; ".join(downs)
            else:
                other = "DF" if missing[0] == "ff" else "FF"
                notice = f"{downs[0]} - showing {other} only"
        return Pair(frames["ff"], frames["df"], key, captured, notice)  # type: ignore[arg-type]


class PairGate:
    """When a pair is worth stitching: once every present camera has a newer frame than in
    the last pair stitched; or, ``window_s`` after the first camera moved on, with what there
    is (a camera that is slower or stalls); or at once when a camera came or went. Stitching
    on every single camera's frame would stitch twice per frame period for nothing: the
    output is never fresher than the older of its two frames."""

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self.last_key: tuple[int, int] | None = None
        self._since: float | None = None

    def ready(self, pair: Pair, now: float) -> tuple[bool, float]:
        """(stitch it now?, else how long to wait at most)."""
        last = self.last_key
        if pair.key == last or not any(pair.key):
            self._since = None
            return False, float("inf")
        present = [i for i, seq in enumerate(pair.key) if seq]
        if last is None or present != [i for i, seq in enumerate(last) if seq]:
            return True, 0.0
        if all(pair.key[i] != last[i] for i in present):
            return True, 0.0
        if self._since is None:
            self._since = now
        remaining = self.window_s - (now - self._since)
        return remaining <= 0, max(0.0, remaining)

    def sent(self, pair: Pair) -> None:
        self.last_key = pair.key
        self._since = None
