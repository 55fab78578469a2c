"""A page's media besides the FDF video, on its one peer connection: the robot's microphone
(to every page), and from the driver's page its voice (to the robot's speaker) and its camera
(to the robot's own screen, the ``/robot`` kiosk, through :class:`FaceRelay`).

The server decides who may send; the page hiding its buttons is not enough:

- At the offer, a page may send only when it names its control connection (``client``: the
  id of the socket's ``hello``), from the address that socket comes from, with the token in
  its ``X-Telestitch-Token`` header when the robot has one. Any other page's audio is
  answered ``sendonly`` (it gets the microphone, but its browser sends nothing) and its camera
  ``inactive``. A robot without a speaker takes no voice from anyone.
- While connected, what an admitted page sends counts only while its control connection
  holds control (it is the driver): anything else is dropped and counted as refused.
"""

from __future__ import annotations

import asyncio
import contextlib
import fractions
import logging
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import av
import numpy as np
from aiortc import MediaStreamTrack, RTCPeerConnection, RTCRtpSender
from aiortc.mediastreams import MediaStreamError

from .audio import Audio, MicTrack
from .control.access import Refused
from .control.hub import ControlHub

log = logging.getLogger(__name__)

#: The driver's camera is "on" while its newest frame is younger than this (s).
FACE_STALE_S = 1.0
#: Without a driver's camera the robot's screen gets a black frame this often (s): its
#: browser keeps reporting (RTCP), so its connection is not dropped as gone.
IDLE_FRAME_S = 0.2
IDLE_SIZE = (320, 240)  # pixels
VIDEO_TIME_BASE = fractions.Fraction(1, 90_000)
#: What the robot's screen calls a driver whose page gave no name.
UNNAMED = "Operator"


@dataclass(frozen=True)
class UplinkRequest:
    """What an offer says of its page: its control connection (``client``), the operator's
    ``name``, the token of its header, and what it shows (``fdf``: the stitched video;
    ``face``: the driver's camera, for the robot's screen)."""

    client: str | None = None
    name: str | None = None
    token: str | None = None
    show: Literal["fdf", "face"] = "fdf"


@dataclass
class Peer:
    """One page's uplink: the control connection it is bound to (None: it may send nothing)."""

    id: str
    client: str | None
    name: str
    why_not: str | None
    mic: MicTrack | None = None
    audio: Any = None  # its audio transceiver
    refused: bool = False  # it offered to send, and was answered no
    tasks: list[asyncio.Task] = field(default_factory=list)


class FaceRelay:
    """The newest frame of the driver's camera, on the event loop."""

    def __init__(self) -> None:
        self.latest: av.VideoFrame | None = None
        self.at = -FACE_STALE_S  # monotonic s of the newest frame
        self.frames_in = 0
        self.event = asyncio.Event()

    def show(self, frame: av.VideoFrame) -> None:
        self.latest, self.at = frame, time.monotonic()
        self.frames_in += 1
        event, self.event = self.event, asyncio.Event()
        event.set()

    @property
    def on(self) -> bool:
        return self.latest is not None and time.monotonic() - self.at < FACE_STALE_S


def _own_frame(frame: av.VideoFrame) -> av.VideoFrame:
    """A copy for one robot screen's encoder, which stamps and writes into the frame it is
    given (two screens sharing one frame would take each other's timestamps)."""
    return av.VideoFrame.from_ndarray(frame.to_ndarray(format="yuv420p"), format="yuv420p")


class FaceTrack(MediaStreamTrack):
    """A robot screen's video: the driver's camera, or a black frame every
    :data:`IDLE_FRAME_S` while there is none. aiortc's sender encodes it."""

    kind = "video"

    def __init__(self, relay: FaceRelay) -> None:
        super().__init__()
        self.relay = relay
        self._t0 = time.monotonic()
        w, h = IDLE_SIZE
        i420 = np.full((h * 3 // 2, w), 128, np.uint8)  # neutral chroma under...
        i420[:h] = 0  # ...a black luma plane
        self._black = av.VideoFrame.from_ndarray(i420, format="yuv420p")

    async def recv(self) -> av.VideoFrame:  # type: ignore[override]
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self.relay.event.wait(), IDLE_FRAME_S)
        relay = self.relay
        frame = await asyncio.to_thread(_own_frame, relay.latest) if relay.on else self._black
        frame.pts = int((time.monotonic() - self._t0) * 90_000)
        frame.time_base = VIDEO_TIME_BASE
        return frame


def opus_only() -> list:
    return [c for c in RTCRtpSender.getCapabilities("audio").codecs if c.name.lower() == "opus"]


#: The audio transceiver's direction: (the robot has a microphone, the page may talk).
DIRECTIONS = {
    (True, True): "sendrecv",
    (True, False): "sendonly",
    (False, True): "recvonly",
    (False, False): "inactive",
}


class Uplink:
    """Every page's uplink and the robot screen's feed (see the module docstring)."""

    def __init__(self, audio: Audio, hub: ControlHub) -> None:
        self.audio = audio
        self.hub = hub
        self.face = FaceRelay()
        self.peers: dict[str, Peer] = {}
        self.refused_offers = 0  # pages that asked to send and were answered no

    # -- at the offer
    def _binding(self, request: UplinkRequest, address: str) -> tuple[str | None, str | None]:
        """(the control connection this page may send as, None) or (None, why not)."""
        if request.client is None:
            return None, "the page named no control connection"
        client = self.hub.clients.get(request.client)
        if client is None or client.address != address:
            return None, f"no control connection {request.client} from {address}"
        if self.hub.token_required:
            try:
                self.hub.guard.verify(request.token, address)
            except Refused as refused:
                return None, f"sending needs the robot's token: {refused}"
        return client.id, None

    def prepare(
        self, pc: RTCPeerConnection, peer_id: str, request: UplinkRequest, address: str
    ) -> Peer:
        """Before the offer is applied: the page's audio transceiver (the microphone, and
        the driver's voice if it may talk), and the handler of what it sends."""
        client, why = self._binding(request, address)
        name = (request.name or "").strip() or UNNAMED
        peer = self.peers[peer_id] = Peer(peer_id, client, name, why)
        if request.show == "face":  # the robot's own screen: no microphone, sends nothing
            peer.client, peer.why_not = None, "the robot's screen sends nothing"
            return peer
        peer.mic = self.audio.track()
        talk = peer.client is not None and self.audio.can_play
        peer.audio = pc.addTransceiver(
            peer.mic or "audio", direction=DIRECTIONS[(peer.mic is not None, talk)]
        )
        peer.audio.setCodecPreferences(opus_only())
        if peer.mic is not None:
            peer.mic.sender = peer.audio.sender

        @pc.on("track")
        def _track(track: MediaStreamTrack) -> None:
            # Fired while the offer is applied, for each section the page offers to send.
            if peer.client is None:
                if not peer.refused:
                    peer.refused = True
                    self.refused_offers += 1
                    log.info("uplink: page %s may not send: %s", peer.id, peer.why_not)
            elif track.kind == "video" or talk:
                task = asyncio.get_running_loop().create_task(self._listen(peer, track))
                peer.tasks.append(task)

        return peer

    async def settle(self, pc: RTCPeerConnection, peer: Peer) -> dict[str, Any]:
        """After the offer is applied, before the answer: the page's camera section (its
        first video section past the FDF video's) is received from a page that may send;
        every other section the offer added, and the camera of a page that may not send, is
        answered inactive. What the answer tells the page: whether it may talk and send its
        camera, and why not."""
        if peer.audio is not None and peer.audio.mid is None:  # the offer has no audio
            self.audio.forget(peer.mic)
            peer.mic = None
            # Stopped, it is left out of the answer (aiortc cannot answer a transceiver that
            # no section of the offer matched: a video-only client would be refused).
            await peer.audio.stop()
            peer.audio = None
        may = peer.client is not None
        camera = False
        for transceiver in pc.getTransceivers():
            if transceiver.stopped or transceiver.sender.track is not None:
                continue  # ours: the FDF video, the microphone (or none: no audio offered)
            if transceiver is peer.audio:
                continue
            taken = may and transceiver.kind == "video" and not camera
            transceiver.direction = "recvonly" if taken else "inactive"
            camera |= taken
        talk = may and self.audio.can_play and peer.audio is not None
        why = peer.why_not or (
            None
            if talk
            else "the offer has no audio section"
            if may and self.audio.can_play
            else "this robot has no speaker (TELESTITCH_SPEAKER)"
        )
        return {"talk": talk, "camera": camera, "why": why}

    # -- while connected
    def may_send(self, peer: Peer) -> bool:
        """Only the driver's page: its control connection holds control now."""
        return peer.client is not None and self.hub.holder == peer.client

    async def _listen(self, peer: Peer, track: MediaStreamTrack) -> None:
        while True:
            try:
                frame = await track.recv()
            except MediaStreamError:
                return
            if not self.may_send(peer):
                self.audio.packets_refused += track.kind == "audio"
                continue
            if track.kind == "audio":
                self.audio.speaker.play(frame)
            else:
                self.face.show(frame)

    def leave(self, peer_id: str) -> None:
        peer = self.peers.pop(peer_id, None)
        if peer is None:
            return
        for task in peer.tasks:
            task.cancel()
        self.audio.forget(peer.mic)

    # -- state
    def driver(self) -> dict[str, Any] | None:
        """The driver (its control connection and name), or None when nobody drives."""
        holder = self.hub.holder
        if holder is None:
            return None
        names = [p.name for p in self.peers.values() if p.client == holder]
        return {"client": holder, "name": names[0] if names else UNNAMED}

    def face_status(self) -> dict[str, Any]:
        """What the robot's screen shows: the driver's name (None: nobody drives), whether
        their camera is on, and the frames of it received."""
        driver = self.driver()
        return {
            "driver": None if driver is None else driver["name"],
            "camera": self.face.on,
            "frames_in": self.face.frames_in,
        }

    def status(self) -> dict[str, Any]:
        return {
            **self.audio.status(),
            "talking": self.audio.ducker.ducked(),
            "refused_offers": self.refused_offers,
            "face": self.face_status(),
        }
