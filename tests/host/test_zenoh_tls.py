"""The shipped Zenoh configs for several hosts with TLS and authentication, on loopback.

A router from ``config/zenohd-tls.json5`` and clients from
``config/zenoh-router-tls.json5`` (opened by the rig's own ``open_session``), with
only their file paths, password and endpoint replaced, and certificates this test
makes (a CA, and a router certificate for ``localhost``).  A client with the right
CA and password gets the samples; one with a wrong password, without credentials,
trusting another CA, or without TLS is not let in; a viewer's put is not relayed
(access control).  Multicast scouting is off in both files; everything is on
127.0.0.1 and bounded by the clients' connect timeout.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from hil.errors import HilError
from hil.resources import CONFIG_DIR
from hil.telemetry.session import open_session

ETC = "/etc/kiln-hil/zenoh/"
SHIPPED_EP = "tls/router.example:7447"
CONNECT_TIMEOUT_MS = 2000  # a client let in connects in milliseconds on loopback
REFUSED_TIMEOUT_MS = 1000  # how long a refused one tries


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def make_ca(d: Path, cn: str) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """A self-signed CA, written to ``d/ca.pem``."""
    now = datetime.datetime.now(datetime.UTC)
    key = ec.generate_private_key(ec.SECP256R1())
    ca = (
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(_name(cn))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(hours=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    d.mkdir(parents=True, exist_ok=True)
    (d / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    return ca, key


def make_router_cert(d: Path, ca: x509.Certificate, ca_key: ec.EllipticCurvePrivateKey) -> None:
    now = datetime.datetime.now(datetime.UTC)
    key = ec.generate_private_key(ec.SECP256R1())
    san = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name("localhost"))
        .issuer_name(ca.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(hours=1))
        .add_extension(x509.SubjectAlternativeName(san), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    (d / "router.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    pem = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    (d / "router.key").write_bytes(pem)
    (d / "router.key").chmod(0o600)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def shipped(name: str) -> str:
    return (CONFIG_DIR / name).read_text()


class Site:
    """The shipped configs made concrete for this test: its certificates, a port."""

    def __init__(self, d: Path) -> None:
        self.d = d
        self.port = free_port()
        ca, ca_key = make_ca(d, "kiln-hil test CA")
        make_router_cert(d, ca, ca_key)
        make_ca(d / "other", "another CA")
        (d / "users.txt").write_text("rig:s3cret-rig\nviewer:s3cret-view\n")
        (d / "users.txt").chmod(0o600)

    def router_config(self) -> zenoh.Config:
        text = shipped("zenohd-tls.json5")
        assert ETC in text and '"tls/0.0.0.0:7447"' in text, "zenohd-tls.json5 changed"
        text = text.replace(ETC, f"{self.d}/")
        text = text.replace('"tls/0.0.0.0:7447"', f'"tls/127.0.0.1:{self.port}"')
        return zenoh.Config.from_json5(text)

    def client_file(
        self,
        name: str,
        *,
        user: str | None = "rig",
        password: str = "s3cret-rig",
        ca: str = "",
        timeout_ms: int = CONNECT_TIMEOUT_MS,
    ) -> Path:
        text = shipped("zenoh-router-tls.json5")
        assert ETC in text and f'"{SHIPPED_EP}"' in text and '"CHANGE-ME"' in text
        text = text.replace(f"{ETC}ca.pem", f"{self.d}/{ca}ca.pem")
        text = text.replace(f'"{SHIPPED_EP}"', f'"tls/localhost:{self.port}"')
        text = text.replace("timeout_ms: 10000", f"timeout_ms: {timeout_ms}")
        if user is None:
            text = text.replace('auth: { usrpwd: { user: "rig", password: "CHANGE-ME" } },', "")
        else:
            text = text.replace('user: "rig"', json.dumps(user).join(("user: ", "")))
            text = text.replace('"CHANGE-ME"', json.dumps(password))
        p = self.d / name
        p.write_text(text)
        return p


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Site, zenoh.Session]]:
    s = Site(tmp_path_factory.mktemp("zenoh-tls"))
    router = zenoh.open(s.router_config())
    yield s, router
    router.close()


def test_both_files_keep_multicast_off() -> None:
    for name in ("zenohd-tls.json5", "zenoh-router-tls.json5"):
        cfg = zenoh.Config.from_file(str(CONFIG_DIR / name))
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False, name


def test_a_client_with_the_ca_and_its_password_gets_the_samples(
    site: tuple[Site, zenoh.Session],
) -> None:
    s, _ = site
    got: list[str] = []
    sub_s = open_session(s.client_file("rig.json5"), role="record")
    pub_s = open_session(s.client_file("rig.json5"), role="plant")
    try:
        sub = sub_s.declare_subscriber("kiln-hil/kiln/**", lambda x: got.append(str(x.key_expr)))
        deadline = time.monotonic() + 10.0
        while "kiln-hil/kiln/plant/state" not in got and time.monotonic() < deadline:
            pub_s.put("kiln-hil/kiln/plant/state", b"1")
            time.sleep(0.1)
        assert "kiln-hil/kiln/plant/state" in got
        # A viewer may take, not put: its sample is not relayed to the rig.
        viewer = open_session(
            s.client_file("viewer.json5", user="viewer", password="s3cret-view"), role="tool"
        )
        try:
            seen = len(got)
            viewer.put("kiln-hil/kiln/plant/forged", b"2")
            pub_s.put("kiln-hil/kiln/plant/after", b"3")
            deadline = time.monotonic() + 10.0
            while "kiln-hil/kiln/plant/after" not in got and time.monotonic() < deadline:
                time.sleep(0.05)
            assert "kiln-hil/kiln/plant/after" in got[seen:]
            assert "kiln-hil/kiln/plant/forged" not in got
        finally:
            viewer.close()
        sub.undeclare()
    finally:
        sub_s.close()
        pub_s.close()


@pytest.mark.parametrize(
    "who",
    ["a wrong password", "no credentials", "another CA", "no TLS"],
)
def test_a_client_without_the_right_credentials_is_refused(
    site: tuple[Site, zenoh.Session], who: str
) -> None:
    s, _ = site
    t = REFUSED_TIMEOUT_MS
    if who == "a wrong password":
        p = s.client_file("bad.json5", password="guess", timeout_ms=t)
    elif who == "no credentials":
        p = s.client_file("anon.json5", user=None, timeout_ms=t)
    elif who == "another CA":
        p = s.client_file("other.json5", ca="other/", timeout_ms=t)
    else:
        p = s.client_file("plain.json5", timeout_ms=t)
        p.write_text(p.read_text().replace(f"tls/localhost:{s.port}", f"tcp/127.0.0.1:{s.port}"))
    with pytest.raises(HilError, match="Unable to connect"):
        open_session(p, role="tool").close()
