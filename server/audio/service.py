"""The service's audio: microphone, speaker and ducker together on the event loop, their
status and their Prometheus families."""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Iterator
from typing import Any

from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

from ..playback import PlaybackClock
from .microphone import MicPacket, Microphone, MicTrack
from .sound import Ducker
from .speaker import Speaker
from .uri import AudioSpec


def audio_metrics(audio: dict[str, Any]) -> Iterator[Any]:
    """The Prometheus families of ``/api/status``'s ``audio`` section."""
    up = GaugeMetricFamily("telestitch_audio_up", "1 while the device is live", labels=["device"])
    level = GaugeMetricFamily(
        "telestitch_audio_level_dbfs", "RMS level of the newest 20 ms frame", labels=["device"]
    )
    for name in ("mic", "speaker"):
        up.add_metric([name], 1.0 if audio[name]["state"] == "live" else 0.0)
        level.add_metric([name], audio[name]["level_dbfs"])
    packets = CounterMetricFamily(
        "telestitch_audio_packets",
        "Audio packets: out = the robot's microphone sent to pages, in = the driver's voice "
        "played, refused = sent by a page that may not talk",
        labels=["direction"],
    )
    packets.add_metric(["out"], audio["packets_out"])
    packets.add_metric(["in"], audio["speaker"]["packets_in"])
    packets.add_metric(["refused"], audio["packets_refused"])
    yield from (up, level, packets)
    yield GaugeMetricFamily(
        "telestitch_audio_ducked", "1 while the microphone is ducked", 1.0 if audio["ducked"] else 0
    )
    yield GaugeMetricFamily(
        "telestitch_audio_listeners", "Pages sent the robot's microphone", audio["listeners"]
    )


class Audio:
    """The service's audio: the microphone with its pages' tracks, the speaker, the ducker.
    Lives on the event loop; its threads hand over through ``call_soon_threadsafe``. A
    microphone or speaker set to ``none`` is never started and shows as "off"."""

    def __init__(
        self,
        mic: AudioSpec,
        speaker: AudioSpec,
        clock: PlaybackClock,
        duck_db: float,
        duck_threshold_dbfs: float,
    ) -> None:
        self.ducker = Ducker(duck_db, duck_threshold_dbfs)
        self.tracks: set[MicTrack] = set()
        self.packets_out = 0
        self.packets_refused = 0
        self.loop: Any = None
        self.mic = Microphone(mic, clock, self.ducker, self._from_mic)
        self.mic.listened = False  # until a page gets it
        self.speaker = Speaker(speaker, self.ducker)

    def _threads(self) -> list[Microphone | Speaker]:
        return [t for t in (self.mic, self.speaker) if t.spec.enabled]

    def start(self, loop: Any) -> None:
        self.loop = loop
        for thread in self._threads():
            thread.start()

    async def stop(self) -> None:
        for thread in self._threads():
            thread.stop()
        await asyncio.to_thread(self._join)

    def _join(self) -> None:
        for thread in self._threads():
            if thread.is_alive():
                thread.join(timeout=5)

    def _from_mic(self, packet: MicPacket) -> None:
        with contextlib.suppress(RuntimeError):  # the loop is closed
            self.loop.call_soon_threadsafe(self._fan_out, packet)

    def _fan_out(self, packet: MicPacket) -> None:
        for track in self.tracks:
            track.put(packet)

    def _sent(self) -> None:
        self.packets_out += 1

    def track(self) -> MicTrack | None:
        """A new page's track of the microphone (None without one)."""
        if not self.mic.spec.enabled:
            return None
        track = MicTrack(self._sent)
        self.tracks.add(track)
        self.mic.listened = True
        return track

    def forget(self, track: MicTrack | None) -> None:
        if track is not None:
            self.tracks.discard(track)
            self.mic.listened = bool(self.tracks)
            track.stop()

    @property
    def can_play(self) -> bool:
        return self.speaker.spec.enabled

    def status(self) -> dict[str, Any]:
        return {
            "mic": self.mic.device.status(),
            "speaker": self.speaker.status(),
            "ducked": self.mic.ducked,
            "duck_db": round(-20.0 * math.log10(self.ducker.ducked_gain), 1),
            "listeners": len(self.tracks),
            "packets_out": self.packets_out,
            "packets_refused": self.packets_refused,
        }
