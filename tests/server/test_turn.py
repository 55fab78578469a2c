"""Operators behind NAT (issue 16): a real coturn on loopback with the TURN REST API's shared
secret, the service and a real Chromium page both on relay-only ICE. The video and the
control socket must work through it, the credentials must be the TURN server's to accept
(and refused once expired), and only pages allowed to watch get them."""

from __future__ import annotations

import asyncio
import base64
import hashlib
import hmac
import re
import time

import pytest

from server import turn
from server.settings import SettingsError, load_settings

from .harness import CHROMIUM, ServerProcess, chromium, require
from .netpeers import Coturn, plays_and_drives

SECRET = "coturn-shared-secret-for-the-test"
TOKEN = "turn-test-token"


@pytest.fixture
def coturn(tmp_path):
    server = Coturn(tmp_path / "coturn", SECRET)
    try:
        yield server
    finally:
        server.stop()


def test_credentials_follow_the_turn_rest_scheme():
    username, password = turn.credentials("s3cret", 600, "someone", now=1_700_000_000)
    assert username == "1700000600:someone"
    digest = hmac.new(b"s3cret", b"1700000600:someone", hashlib.sha1).digest()
    assert base64.b64decode(password) == digest


@pytest.mark.parametrize(
    ("settings", "says"),
    [
        ({"turn_urls": '["turn:127.0.0.1:3478"]'}, "turn_secret is not"),
        ({"turn_secret": "x"}, "turn_urls are not"),
        ({"turn_urls": '["stun:127.0.0.1:3478"]', "turn_secret": "x"}, "must start with turn:"),
        ({"ice_transport_policy": "relay"}, "no TURN server"),
    ],
)
def test_a_turn_setting_without_its_partner_is_refused(monkeypatch, settings, says):
    for key, value in settings.items():
        monkeypatch.setenv(f"TELESTITCH_{key.upper()}", value)
    with pytest.raises(SettingsError, match=says):
        load_settings()


async def _allocate(port: int, username: str, password: str) -> tuple[str, int]:
    from aioice.turn import create_turn_endpoint

    transport, _ = await create_turn_endpoint(
        asyncio.DatagramProtocol, ("127.0.0.1", port), username, password
    )
    try:
        return transport.get_extra_info("sockname")
    finally:
        transport.close()


def test_coturn_relays_for_minted_credentials_only(coturn):
    """A real allocation with the service's credentials; none with expired ones or ones
    signed with another secret (so the test fails if the scheme is wrong)."""
    good = turn.credentials(SECRET, 600, turn.ROBOT)
    relayed = asyncio.run(_allocate(coturn.port, *good))
    assert relayed[0] == "127.0.0.1"
    expired = turn.credentials(SECRET, 600, turn.ROBOT, now=time.time() - 1200)
    forged = turn.credentials("another-secret", 600, turn.ROBOT)
    for username, password in (expired, forged):
        with pytest.raises(Exception, match="401|Unauthorized|[Aa]uth"):
            asyncio.run(_allocate(coturn.port, username, password))


def _candidate_types(sdp: str) -> set[str]:
    return set(re.findall(r"(?m)^a=candidate:.* typ (\w+)", sdp))


SELECTED_PAIR = """async () => {
  const stats = await window.telestitch.stream.pc.getStats();
  const byId = new Map();
  stats.forEach((r) => byId.set(r.id, r));
  for (const r of byId.values()) {
    if (r.type === 'transport' && r.selectedCandidatePairId) {
      const pair = byId.get(r.selectedCandidatePairId);
      return [byId.get(pair.localCandidateId).candidateType,
              byId.get(pair.remoteCandidateId).candidateType];
    }
  }
  return null;
}"""


@pytest.mark.browser
@pytest.mark.slow
def test_video_and_control_work_relay_only_through_coturn(tmp_path, coturn):
    require(CHROMIUM, "chromium")

    server = ServerProcess(
        tmp_path / "state",
        tmp_path / "server.log",
        ice_transport_policy="relay",
        turn_urls=f'["{coturn.url}"]',
        turn_secret=SECRET,
        turn_ttl_s=300,
        token=TOKEN,
        view_requires_token="true",
    ).start()
    try:
        server.wait_healthy()
        # Only a page allowed to watch gets credentials (the viewer check: here, the token).
        assert server.client.get("/api/webrtc/config").status_code == 401
        server.client.headers["X-Telestitch-Token"] = TOKEN  # for every read from here on
        config = server.client.get("/api/webrtc/config").json()
        assert config["iceTransportPolicy"] == "relay"
        (given,) = config["iceServers"]
        expiry, name = given["username"].split(":")
        assert name == turn.PAGE and 0 < int(expiry) - time.time() <= 300
        with chromium() as browser:
            page = browser.new_page()
            page.goto(f"{server.url}/#token={TOKEN}")
            seen = plays_and_drives(page, server)
            pair = page.evaluate(SELECTED_PAIR)
            offer = page.evaluate("window.telestitch.stream.pc.localDescription.sdp")
            answer = page.evaluate("window.telestitch.stream.pc.remoteDescription.sdp")
    finally:
        server.stop()
        print(server.log_tail(20))
        print(coturn.tail(10))
    print(f"relay-only through coturn: {seen['fps']:.1f} fps, selected pair {pair}")
    # Both sides offered relay candidates only, and the media went through the relay.
    assert _candidate_types(offer) == {"relay"}, offer
    assert _candidate_types(answer) == {"relay"}, answer
    assert pair == ["relay", "relay"]
    assert coturn.allocations() >= 2  # the page's and the service's
    assert seen["url"].startswith("ws://")
