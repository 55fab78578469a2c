"""TLS (issue 16): ``telestitch serve`` with ``tls_cert`` and ``tls_key`` serves HTTPS and WSS.
A real Chromium page plays the video over it with a self-signed certificate the test makes,
and its control socket (wss://, chosen by the page from location.protocol) drives the
robot. Half a pair, or a file that cannot be read or is not a certificate, stops the start
with a message naming the setting."""

from __future__ import annotations

import datetime
import ipaddress
import ssl
import subprocess
import sys
from pathlib import Path

import pytest

from server.settings import SettingsError, load_settings

from .harness import CHROMIUM, ServerProcess, chromium, require
from .netpeers import https_client, plays_and_drives


def self_signed(directory: Path) -> tuple[Path, Path]:
    """A certificate for 127.0.0.1 and localhost and its key, as PEM files."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "telestitch test")])
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName(
                [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
            ),
            critical=False,
        )
        .sign(key, hashes.SHA256())
    )
    cert_path, key_path = directory / "cert.pem", directory / "key.pem"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
    )
    return cert_path, key_path


@pytest.fixture
def pair(tmp_path) -> tuple[Path, Path]:
    return self_signed(tmp_path)


def test_a_certificate_needs_its_key_and_readable_files(tmp_path, pair, monkeypatch):
    cert, key = pair
    assert load_settings(tls_cert=cert, tls_key=key).tls_cert == cert
    with pytest.raises(SettingsError, match="tls_cert is set but tls_key is not"):
        load_settings(tls_cert=cert)
    with pytest.raises(SettingsError, match="tls_key is set but tls_cert is not"):
        load_settings(tls_key=key)
    with pytest.raises(SettingsError, match=r"tls_key .*missing\.pem: cannot read it"):
        load_settings(tls_cert=cert, tls_key=tmp_path / "missing.pem")
    (tmp_path / "junk.pem").write_text("not a certificate\n")
    with pytest.raises(SettingsError, match="not a PEM certificate and its key"):
        load_settings(tls_cert=tmp_path / "junk.pem", tls_key=key)
    (tmp_path / "other").mkdir()
    other_cert, _ = self_signed(tmp_path / "other")
    monkeypatch.setenv("TELESTITCH_TLS_CERT", str(other_cert))
    monkeypatch.setenv("TELESTITCH_TLS_KEY", str(key))
    with pytest.raises(SettingsError, match="not a PEM certificate and its key"):
        load_settings()  # the key of another certificate


@pytest.mark.browser
@pytest.mark.slow
def test_the_page_plays_and_drives_over_https_and_wss(tmp_path, pair):
    require(CHROMIUM, "chromium")

    cert, key = pair
    server = ServerProcess(tmp_path / "state", tmp_path / "server.log", tls_cert=cert, tls_key=key)
    https_client(server)
    server.start()
    try:
        server.wait_healthy()
        # Plain HTTP on the same port gets no page: the port speaks TLS only.
        with pytest.raises(Exception):  # noqa: B017 - whatever the client makes of it
            import httpx

            httpx.get(f"http://127.0.0.1:{server.port}/api/health", timeout=5)
        served = ssl.get_server_certificate(("127.0.0.1", server.port))
        assert served.strip() == cert.read_text().strip()
        # The container's health check (telestitch health, settings from the environment)
        # reaches the service over its TLS, trusting the certificate it serves.
        health = subprocess.run(
            [sys.executable, "-m", "server.cli", "health", "--port", str(server.port)],
            env=server.env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert health.returncode == 0, health.stdout + health.stderr
        assert health.stdout.startswith("ok: https://")
        with chromium() as browser:
            context = browser.new_context(ignore_https_errors=True)
            page = context.new_page()
            page.goto(server.url + "/")
            assert page.evaluate("window.isSecureContext")
            seen = plays_and_drives(page, server)
    finally:
        server.stop()
        print(server.log_tail(20))
    print(f"over HTTPS: {seen['fps']:.1f} fps while checked, control socket {seen['url']}")
    assert seen["url"] == f"wss://127.0.0.1:{server.port}/ws/control"
