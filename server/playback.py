"""The one timeline the file sources of a service play on (see :class:`PlaybackClock`)."""

from __future__ import annotations

import math
import threading
import time


class PlaybackClock:
    """The one timeline that all file sources of a service play on, so that an FF and a DF
    clip recorded together are shown together: their frames are pushed within a millisecond
    of each other, not up to a frame period apart (which would pair frames taken at different
    moments and add up to a period to the latency). A source too slow to keep up holds the
    timeline back for every source instead of drifting apart from the others."""

    #: A source this far behind the timeline (s) holds it back.
    MAX_LAG_S = 0.5

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._origin: float | None = None
        # One offset from the monotonic clock to the wall clock for the whole timeline, so
        # that frames due at the same timeline second carry the same capture time.
        self._wall_minus_monotonic = time.time() - time.monotonic()

    def origin(self) -> float:
        """The monotonic time of timeline second 0 (the first playback's start)."""
        with self._lock:
            if self._origin is None:
                self._origin = time.monotonic()
            return self._origin

    def wall_time(self, monotonic: float) -> float:
        """The wall-clock time (s, as ``time.time()``) of the monotonic time ``monotonic``."""
        return monotonic + self._wall_minus_monotonic

    def join(self, period: float) -> float:
        """Timeline second at which a playback starting now shows its first frame: 0 for
        the sources that open at start (they catch up), else the next tick of ``period``
        (a file reopened later joins in step)."""
        behind = time.monotonic() - self.origin()
        return 0.0 if behind < self.MAX_LAG_S else math.ceil(behind / period) * period

    def hold(self, seconds: float) -> None:
        with self._lock:
            if self._origin is not None:
                self._origin += seconds
