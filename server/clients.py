"""The clients the benchmarks and the end-to-end tests play against a real service: headless
Chromium (Debian's, driven by Playwright: never a downloaded browser) and a bare aiortc offer."""

from __future__ import annotations

import asyncio

CHROMIUM = "/usr/bin/chromium"
#: docs/design.md's flags for WebRTC in headless Chromium, plus loopback ICE candidates (the
#: service offers only 127.0.0.1 in tests and the bench: no traffic leaves the machine).
CHROMIUM_FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-features=WebRtcHideLocalIpsWithMdns",
    "--autoplay-policy=no-user-gesture-required",
    "--allow-loopback-in-peer-connection",
]


def offer_without_candidates() -> str:
    """A browser-like SDP offer (aiortc's) without its ICE candidates: the service sends no
    connectivity check anywhere, and the peer never connects, as a stranger's would not."""
    from aiortc import RTCPeerConnection

    async def make() -> str:
        pc = RTCPeerConnection()
        pc.addTransceiver("video", direction="recvonly")
        await pc.setLocalDescription(await pc.createOffer())
        sdp = pc.localDescription.sdp
        await pc.close()
        return sdp

    lines = asyncio.run(make()).splitlines()
    return "".join(f"{ln}\r\n" for ln in lines if not ln.startswith(("a=cand", "a=end-of-c")))
