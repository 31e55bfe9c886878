"""Telemetry: key expressions, session configs, the never-blocking publisher, loopback pub/sub."""

from __future__ import annotations

import json
import math
import re
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from hil import CONFIG_DIR
from hil.errors import ConfigError
from hil.telemetry import (
    ROLES,
    Telemetry,
    encode_sample,
    key_expr,
    load_config,
    open_session,
    rig_selector,
    split_key,
)


def free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def peer_config(tmp_path: Path) -> Path:
    """The shipped peer config with the role table moved to free loopback ports."""
    text = (CONFIG_DIR / "zenoh-peer.json5").read_text()
    for role, port in zip(ROLES, free_ports(len(ROLES)), strict=True):
        text, n = re.subn(rf'{role}: "tcp/127\.0\.0\.1:\d+"', f'{role}: "tcp/127.0.0.1:{port}"',
                          text)
        assert n == 1, role
    path = tmp_path / "zenoh.json5"
    path.write_text(text)
    return path


class Collector:
    """A subscriber callback keeping (key, encoding, decoded payload)."""

    def __init__(self) -> None:
        self.samples: list[tuple[str, str, dict]] = []
        self.lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.samples.append((str(sample.key_expr), str(sample.encoding),
                                 json.loads(sample.payload.to_bytes())))

    def wait(self, n: int, timeout: float = 5.0) -> list[tuple[str, str, dict]]:
        deadline = time.monotonic() + timeout
        while len(self.samples) < n and time.monotonic() < deadline:
            time.sleep(0.01)
        return list(self.samples)


# --------------------------------------------------------------------------- pure parts


def test_key_expressions() -> None:
    assert key_expr(rig="kiln", source="plant", stream="state") == "kiln-hil/kiln/plant/state"
    assert rig_selector("kiln") == "kiln-hil/kiln/**"
    assert split_key("kiln-hil/kiln/bus/KilnCmd") == ("kiln", "bus", "KilnCmd")
    with pytest.raises(ValueError):
        split_key("other/kiln/plant/state")
    with pytest.raises(ConfigError):
        rig_selector("a/b")
    with pytest.raises(ConfigError, match="source"):
        Telemetry(None, rig="kiln", source="emulator")


def test_encode_sample_nan_and_numpy() -> None:
    payload, sanitized = encode_sample({"t": 1.0, "x": np.float64(2.5), "D": np.array([1.0, 2.0])})
    assert json.loads(payload) == {"t": 1.0, "x": 2.5, "D": [1.0, 2.0]} and not sanitized
    payload, sanitized = encode_sample({"t": 1.0, "x": math.nan, "D": [math.inf, 1.0]})
    assert json.loads(payload) == {"t": 1.0, "x": None, "D": [None, 1.0]} and sanitized


def test_load_config_applies_role_table(tmp_path: Path) -> None:
    path = peer_config(tmp_path)
    table = json.loads(load_config(path, role="tool").get_json("metadata"))["kiln_hil"]["roles"]
    cfg = load_config(path, role="emulator")  # alias of "plant"
    assert json.loads(cfg.get_json("listen/endpoints")) == [table["plant"]]
    connect = json.loads(cfg.get_json("connect/endpoints"))
    assert sorted(connect) == sorted(ep for r, ep in table.items() if r != "plant")
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    tool = load_config(path, role="tool")
    assert json.loads(tool.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert len(json.loads(tool.get_json("connect/endpoints"))) == len(ROLES)
    with pytest.raises(ConfigError, match="unknown telemetry role"):
        load_config(path, role="plotter")
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.json5", role="plant")


def test_shipped_configs_never_multicast() -> None:
    for name in ("zenoh-peer.json5", "zenoh-router.json5"):
        cfg = load_config(CONFIG_DIR / name, role="plant")
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False, name
        for ep in json.loads(cfg.get_json("listen/endpoints") or "[]") or []:
            assert ep.startswith("tcp/127.0.0.1:"), (name, ep)
    router = load_config(CONFIG_DIR / "zenoh-router.json5", role="plant")
    assert json.loads(router.get_json("mode")) == "client"


def test_router_config_relays_between_clients(tmp_path: Path) -> None:
    (port,) = free_ports(1)
    text = (CONFIG_DIR / "zenoh-router.json5").read_text().replace("127.0.0.1:7447",
                                                                    f"127.0.0.1:{port}")
    path = tmp_path / "router.json5"
    path.write_text(text)
    router_cfg = zenoh.Config.from_json5(json.dumps({
        "mode": "router", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}}}))
    with zenoh.open(router_cfg), open_session(path, role="plant") as a, \
            open_session(path, role="record") as b:
        got = Collector()
        sub = b.declare_subscriber(rig_selector("kiln"), got)
        with Telemetry(a, rig="kiln", source="plant") as tel:
            assert tel.wait_for_subscribers("state", timeout=5)
            for i in range(50):
                tel.publish("state", i * 0.01, dT1=float(i))
        assert len(got.wait(50)) == 50
        sub.undeclare()


# --------------------------------------------------------------------------- publisher


def test_session_none_is_a_counting_no_op() -> None:
    with Telemetry(None, rig="kiln", source="controller") as tel:
        for i in range(10):
            tel.publish("state", i * 0.01, k1=1.0, D=[0.1, 0.2, 0.3, 0.4], bad=object())
    assert (tel.published, tel.dropped) == (10, 0)
    tel.close()  # idempotent
    tel.publish("state", 1.0, k1=1.0)  # after close: counted, never raised
    assert tel.dropped == 1


def test_queue_never_blocks(tmp_path: Path) -> None:
    with open_session(peer_config(tmp_path), role="plant") as session:
        tel = Telemetry(session, rig="kiln", source="plant", queue_size=8)
        n = 100_000
        t0 = time.perf_counter()
        for i in range(n):
            tel.publish("state", i * 1e-3, dT1=1.0, dT2=2.0, Tf1=3.0, mode=1, watchdog=False)
        elapsed = time.perf_counter() - t0
        tel.close(timeout=2.0)
    assert elapsed < 2.0, f"{n} publishes took {elapsed:.2f} s"
    assert tel.dropped > 0
    assert tel.published + tel.dropped == n


def test_publish_never_raises_on_bad_values(tmp_path: Path) -> None:
    with open_session(peer_config(tmp_path), role="plant") as session:
        got = Collector()
        sub = session.declare_subscriber(rig_selector("kiln"), got)
        with Telemetry(session, rig="kiln", source="plant") as tel:
            tel.publish("state", 0.0, dT1=math.nan, D=[math.inf, 1.0])
            tel.publish("state", 0.1, bad=object())  # not serialisable: dropped, counted
            tel.publish("bad*stream", 0.2, x=1.0)  # invalid key: dropped, counted
            tel.publish("state", 0.3, dT1=1.0)
        samples = got.wait(2)
        sub.undeclare()
    assert tel.nan_encoded == 1 and tel.published == 2 and tel.dropped == 2
    assert [s[2] for s in samples] == [
        {"t": 0.0, "seq": 0, "dT1": None, "D": [None, 1.0]}, {"t": 0.3, "seq": 2, "dT1": 1.0}]


def test_publish_after_session_closed_does_not_raise(tmp_path: Path) -> None:
    session = open_session(peer_config(tmp_path), role="plant")
    tel = Telemetry(session, rig="kiln", source="plant")
    session.close()
    tel.publish("state", 0.0, dT1=1.0)
    tel.close(timeout=1.0)
    assert tel.published + tel.dropped == 1


# --------------------------------------------------------------------------- loopback


def test_pub_sub_in_process(tmp_path: Path) -> None:
    cfg = peer_config(tmp_path)
    with open_session(cfg, role="record") as sub_s, open_session(cfg, role="controller") as pub_s:
        got = Collector()
        sub = sub_s.declare_subscriber(rig_selector("kiln"), got)
        with Telemetry(pub_s, rig="kiln", source="controller") as tel:
            assert tel.wait_for_subscribers("state", timeout=5)
            for i in range(200):
                tel.publish("state", i * 0.01, ref1=1.0, D=[0.1, 0.2, 0.3, 0.4], feasible=True)
        samples = got.wait(200)
        sub.undeclare()
    assert len(samples) == 200
    assert {k for k, _, _ in samples} == {"kiln-hil/kiln/controller/state"}
    assert {e for _, e, _ in samples} == {"application/json"}
    assert [p["seq"] for _, _, p in samples] == list(range(200))
    assert samples[5][2] == {"t": 0.05, "seq": 5, "ref1": 1.0, "D": [0.1, 0.2, 0.3, 0.4],
                             "feasible": True}


PUBLISHER = textwrap.dedent("""
    import sys, time
    from hil.telemetry import Telemetry, open_session
    with open_session(sys.argv[1], role="plant") as s, Telemetry(s, source="plant") as tel:
        i = 0
        while True:
            tel.publish("state", i * 0.01, dT1=float(i))
            i += 1
            time.sleep(0.01)
""")


def test_two_processes_any_order_and_restart(tmp_path: Path) -> None:
    """A subscriber started after the publisher finds it; restarted, it is found again."""
    cfg = peer_config(tmp_path)
    pub = subprocess.Popen([sys.executable, "-c", PUBLISHER, str(cfg)])
    try:
        time.sleep(0.5)  # the publisher runs alone first, retrying its connects
        for _ in range(2):  # start, stop, restart the subscribing process's session
            with open_session(cfg, role="record") as s:
                got = Collector()
                sub = s.declare_subscriber(rig_selector("kiln"), got)
                samples = got.wait(20, timeout=10)
                sub.undeclare()
            assert len(samples) >= 20
            seqs = [p["seq"] for _, _, p in samples]
            assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    finally:
        pub.kill()
        pub.wait()
