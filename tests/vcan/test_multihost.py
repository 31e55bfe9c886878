"""Several hosts: the rig on one "host", the recorder on another, one Zenoh router.

Two network namespaces the test makes itself stand for two machines:

    netns RIG  (10.77.0.1)                         netns REC  (10.77.0.2)
      vcan0 (its own)                                hil record --zenoh CLIENT
      hil emulator ---\\                                  |
      hil controller --+-- Zenoh router  <== veth ==>  ---+
                           tcp/10.77.0.1:17460

Every telemetry session is a *client* of the router, configured by
``config/zenoh-router.json5`` with only its router endpoint changed (multicast
scouting off, listens on nothing); the daemons get it through a copy of
``config/rig.toml`` (``telemetry.zenoh_config``) passed with ``--config``.  The
router is a Python Zenoh session in mode ``router`` (environment.md §6).

Checked: the recording passes ``rerun rrd verify``; the recorder lost nothing and
missed nothing (its ``recorder`` event at exit and exit status 0), nor did the daemons'
publishers (their ``telemetry`` events); the plant's state samples in the file are
exactly those the emulator published (counted from its ``--trace``), the controller's
cover its whole run;
no client process listens on any socket and the router only on its configured
address.  Namespaces and veth exist only for the test and are removed whatever
happens; both ends of the veth live in the test's namespaces, so the root
namespace (the guest's, or a native host's) gets no address and no route.

Runs inside ``hil sandbox`` (the guest loads veth.ko; ``CONFIG_NET_NS=y``) or natively
as root with vcan.  One host test (no vcan, no root) checks the listening side of
the shipped router config on loopback.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import zenoh

from hil.recording.review import read_scalars
from hil.resources import CONFIG_DIR
from hil.runtime.events import read_events
from hil.telemetry.session import open_session
from tests.support import rigproc

RERUN = Path(sys.executable).with_name("rerun")
SCENARIO = "paper-set1"
SPEED = 2.0  # the single guest CPU (as tests/vcan/test_rig.py)
DURATION = 20.0  # s of simulated time under control: what is counted needs no more
WARM_UP_S = 1.0  # recorder subscribed and settled before any daemon publishes
RIG_ADDR, REC_ADDR, PREFIX = "10.77.0.1", "10.77.0.2", 24
ROUTER_PORT = 17460
ROUTER_EP = f"tcp/{RIG_ADDR}:{ROUTER_PORT}"
SHIPPED_ROUTER_EP = "tcp/127.0.0.1:7447"  # what config/zenoh-router.json5 connects to
STEP = 0.01  # rig.toml emulator.step_s
TEL_EVERY = 2  # 1 / (state_rate_hz 50 * step 0.01): plant/state on every 2nd tick
ROUTER_SCRIPT = """
import sys, signal, threading, zenoh
session = zenoh.open(zenoh.Config.from_json5(sys.argv[1]))
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
with open(sys.argv[2], "w") as f:
    f.write("ready\\n")
print("router ready", flush=True)
while not stop.wait(0.2):
    pass
session.close()
"""


@pytest.fixture(autouse=True)
def _no_rerun_analytics(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CI", "1")  # rerun: "Analytics disabled on CI"


# ----------------------------------------------------------------------------- helpers


def sh(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        list(args),
        capture_output=True,
        text=True,
        check=False,
        stdin=subprocess.DEVNULL,
        timeout=30,
    )


def must(*args: str) -> None:
    res = sh(*args)
    if res.returncode != 0:
        pytest.fail(
            f"`{' '.join(args)}` failed ({res.returncode}): {(res.stderr or res.stdout).strip()}",
            pytrace=False,
        )


def router_client_config(tmp_path: Path, endpoint: str) -> Path:
    """config/zenoh-router.json5 with only its router endpoint replaced."""
    text = (CONFIG_DIR / "zenoh-router.json5").read_text()
    assert f'"{SHIPPED_ROUTER_EP}"' in text, "config/zenoh-router.json5 changed its endpoint"
    path = tmp_path / "zenoh-client.json5"
    path.write_text(text.replace(f'"{SHIPPED_ROUTER_EP}"', f'"{endpoint}"'))
    return path


def router_config(endpoint: str) -> str:
    return json.dumps(
        {
            "mode": "router",
            "listen": {"endpoints": [endpoint]},
            "scouting": {"multicast": {"enabled": False}},
        }
    )


def _addr(hexaddr: str) -> str:
    raw = bytes.fromhex(hexaddr)
    if len(raw) == 4:
        return socket.inet_ntop(socket.AF_INET, raw[::-1])
    words = b"".join(raw[i : i + 4][::-1] for i in range(0, 16, 4))
    return socket.inet_ntop(socket.AF_INET6, words)


def bound_sockets(pid: int) -> list[tuple[str, str, int]]:
    """(proto, address, port) of the TCP sockets ``pid`` listens on and its UDP sockets.

    Read from /proc/PID/net/* (the process's own network namespace) matched to the
    socket inodes among its file descriptors.
    """
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        with contextlib.suppress(OSError):
            target = os.readlink(fd)
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        table = Path(f"/proc/{pid}/net/{proto}")
        if not table.exists():  # no IPv6 in the UML guest
            continue
        for line in table.read_text().splitlines()[1:]:
            f = line.split()
            local, state, inode = f[1], f[3], f[9]
            if inode in inodes and (proto.startswith("udp") or state == "0A"):  # 0A: LISTEN
                host, port = local.split(":")
                out.append((proto, _addr(host), int(port, 16)))
    return sorted(out)


@dataclass
class Hosts:
    rig: str  # netns names
    rec: str


@pytest.fixture
def two_hosts(vcan_channel: str) -> Iterator[Hosts]:
    """netns RIG (vcan0 of its own, 10.77.0.1) and REC (10.77.0.2) joined by a veth pair."""
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root: run inside `hil sandbox`")
    tag = f"{os.getpid() % 100000}"
    hosts = Hosts(rig=f"kiln-rig-{tag}", rec=f"kiln-rec-{tag}")
    v_rig, v_rec = f"kr{tag}a", f"kr{tag}b"
    try:
        must("ip", "netns", "add", hosts.rig)
        must("ip", "netns", "add", hosts.rec)
        res = sh(
            "ip",
            "link",
            "add",
            v_rig,
            "netns",
            hosts.rig,
            "type",
            "veth",
            "peer",
            "name",
            v_rec,
            "netns",
            hosts.rec,
        )
        if res.returncode != 0:
            pytest.fail(
                f"cannot create a veth pair: {res.stderr.strip()} (the sandbox "
                "loads drivers/net/veth.ko; natively: modprobe veth)",
                pytrace=False,
            )
        for ns, dev, addr in ((hosts.rig, v_rig, RIG_ADDR), (hosts.rec, v_rec, REC_ADDR)):
            must("ip", "-n", ns, "link", "set", "lo", "up")
            must("ip", "-n", ns, "addr", "add", f"{addr}/{PREFIX}", "dev", dev)
            must("ip", "-n", ns, "link", "set", dev, "up")
        must("ip", "-n", hosts.rig, "link", "add", "dev", "vcan0", "type", "vcan")
        must("ip", "-n", hosts.rig, "link", "set", "up", "vcan0")
        yield hosts
    finally:
        for ns in (hosts.rig, hosts.rec):  # processes still inside would keep it alive
            pids = sh("ip", "netns", "pids", ns).stdout.split()
            for pid in pids:
                with contextlib.suppress(ProcessLookupError, ValueError):
                    os.kill(int(pid), signal.SIGKILL)
            sh("ip", "netns", "del", ns)  # takes the veth end (and so the pair) with it
        sh("ip", "link", "del", v_rig)  # only if a failure left it in the root namespace
        left = sh("ip", "netns", "list").stdout
        assert hosts.rig not in left and hosts.rec not in left, left


class Proc:
    """A helper process in a namespace, ready once its ready file exists."""

    def __init__(self, name: str, tmp_path: Path, netns: str, argv: list[str]) -> None:
        self.name = name
        self.ready = tmp_path / f"{name}.ready"
        self.log = tmp_path / f"{name}.log"
        self._fh = self.log.open("wb")
        self.proc = subprocess.Popen(
            ["ip", "netns", "exec", netns, *argv],
            cwd=rigproc.ROOT,
            stdin=subprocess.DEVNULL,
            stdout=self._fh,
            stderr=subprocess.STDOUT,
        )

    def text(self) -> str:
        self._fh.flush()
        return self.log.read_text(errors="replace")

    def wait_ready(self, timeout: float = rigproc.READY_TIMEOUT_S) -> Proc:
        deadline = time.monotonic() + timeout
        while not self.ready.exists():
            if self.proc.poll() is not None:
                pytest.fail(
                    f"{self.name} exited ({self.proc.returncode}) before it was "
                    f"ready:\n{self.text()[-3000:]}",
                    pytrace=False,
                )
            if time.monotonic() > deadline:
                pytest.fail(
                    f"{self.name} not ready after {timeout:.0f} s:\n{self.text()[-3000:]}",
                    pytrace=False,
                )
            time.sleep(0.05)
        return self

    def stop(self, timeout: float = rigproc.STOP_TIMEOUT_S) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            pytest.fail(
                f"{self.name} still running {timeout:.0f} s after SIGTERM:\n{self.text()[-3000:]}",
                pytrace=False,
            )
            raise

    def cleanup(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(rigproc.STOP_TIMEOUT_S)
        self._fh.close()


# ----------------------------------------------------------------------------- the test


@pytest.mark.vcan
@pytest.mark.slow
def test_rig_and_recorder_on_two_hosts_through_a_router(tmp_path: Path, two_hosts: Hosts) -> None:
    client = router_client_config(tmp_path, ROUTER_EP)
    rig_toml = tmp_path / "rig.toml"
    text = (CONFIG_DIR / "rig.toml").read_text()
    rig_text = re.sub(
        r'^zenoh_config = "[^"]*"', f'zenoh_config = "{client}"', text, count=1, flags=re.M
    )
    assert rig_text != text, "config/rig.toml has no telemetry.zenoh_config line"
    rig_toml.write_text(rig_text)
    rrd = tmp_path / "multihost.rrd"
    rec_events = tmp_path / "recorder.events.jsonl"
    common = ("--config", str(rig_toml), "--scenario", SCENARIO, "--speed", str(SPEED))

    procs: list[Proc] = []
    daemons: list[rigproc.Daemon] = []
    try:
        router = Proc(
            "router",
            tmp_path,
            two_hosts.rig,
            [
                sys.executable,
                "-c",
                ROUTER_SCRIPT,
                router_config(ROUTER_EP),
                str(tmp_path / "router.ready"),
            ],
        )
        procs.append(router)
        router.wait_ready()
        recorder = Proc(
            "recorder",
            tmp_path,
            two_hosts.rec,
            [
                sys.executable,
                "-m",
                "hil.cli",
                "--log-level",
                "INFO",
                "record",
                "--out",
                str(rrd),
                "--zenoh",
                str(client),
                "--events",
                str(rec_events),
                "--ready-file",
                str(tmp_path / "recorder.ready"),
            ],
        )
        procs.append(recorder)
        recorder.wait_ready()
        time.sleep(WARM_UP_S)

        emu = rigproc.start(
            "emulator", tmp_path, *common, trace=True, telemetry=True, netns=two_hosts.rig
        )
        daemons.append(emu)
        ctl = rigproc.start(
            "controller",
            tmp_path,
            *common,
            "--duration",
            str(DURATION),
            telemetry=True,
            netns=two_hosts.rig,
        )
        daemons.append(ctl)
        emu.wait_ready()
        ctl.wait_ready()

        # Listening: clients (config/zenoh-router.json5) on nothing, the router on its
        # configured address only.
        sockets = {d.role: bound_sockets(d.pid) for d in daemons}
        sockets["recorder"] = bound_sockets(recorder.proc.pid)
        sockets["router"] = bound_sockets(router.proc.pid)
        assert sockets == {
            "emulator": [],
            "controller": [],
            "recorder": [],
            "router": [("tcp", RIG_ADDR, ROUTER_PORT)],
        }

        rc = ctl.wait(DURATION / SPEED + 120)
        assert rc == 0, f"controller exit {rc}:\n{ctl.log_tail()}"
        cs = ctl.summary()
        es = emu.stop()
        trace = emu.trace()
        # The emulator's token vanishing makes the recorder flush; give the last
        # samples (sent by Telemetry.close) time to cross the router.
        time.sleep(1.0)
        rec_rc = recorder.stop()
        rec_log = recorder.text()
        router_rc = router.stop()
    finally:
        for d in daemons:
            d.cleanup()
        for p in procs:
            p.cleanup()

    for d in daemons:  # each publisher handed every sample to Zenoh
        tallies = d.events("telemetry")
        assert [(e["published"] > 0, e["lost"]) for e in tallies] == [(True, 0)], tallies
    recorded_events = read_events(rec_events, event="recorder")
    assert len(recorded_events) == 1, rec_log[-3000:]
    ev = recorded_events[0]
    received, recorded, lost, at_end, malformed, missed, restarts, untallied = (
        ev[k]
        for k in (
            "received",
            "recorded",
            "lost",
            "lost_at_end",
            "malformed",
            "missed_at_start",
            "restarts",
            "untallied",
        )
    )
    figures = (
        f"recorder: {received} received, {recorded} recorded, {lost} lost ({at_end} "
        f"at the end), {malformed} malformed, {missed} missed before start, "
        f"{restarts} restarts, {untallied} without a tally; "
        f"emulator {es['cycles']} ticks ({es['overruns']} skipped), controller "
        f"{cs['cycles']} cycles ({cs['overruns']} skipped)"
    )
    print(figures)
    assert (rec_rc, router_rc) == (0, 0), rec_log[-3000:]
    assert received == recorded > 0, figures
    assert (lost, malformed, missed, restarts, untallied) == (0, 0, 0, 0, 0), figures

    res = subprocess.run(
        [str(RERUN), "rrd", "verify", str(rrd)],
        capture_output=True,
        text=True,
        timeout=120,
        stdin=subprocess.DEVNULL,
    )
    assert res.returncode == 0, res.stdout + res.stderr

    series = read_scalars(
        rrd,
        [
            "/plant/state/dT1",
            "/controller/state/ref1",
            "/controller/state/k1",
            "/plant/bus/tx_frames",
            "/controller/timing/cycles",
        ],
    )
    counts = {e: s[0].size for e, s in series.items()}
    print("per-entity samples in the .rrd:", counts)
    # The plant: exactly the ticks the emulator ran with index % 2 == 0 (it publishes
    # plant/state on those; skipped ticks publish nothing), and at the same times.
    idx = np.rint(trace["t"] / STEP).astype(int)
    published_t = trace["t"][idx % TEL_EVERY == 0]
    t_dT1, v_dT1 = series["/plant/state/dT1"]
    assert counts["/plant/state/dT1"] == published_t.size, (counts, published_t.size)
    assert np.allclose(t_dT1, published_t, atol=1e-6)
    assert np.allclose(v_dT1, trace["x1"][idx % TEL_EVERY == 0], rtol=0, atol=1e-9)
    # The controller publishes on every 2nd cycle it runs while RUNNING (every cycle
    # otherwise; skipped cycles publish nothing), so its count is not known exactly;
    # but with no seq gap and no late start, samples 0..last all arrived, and the last
    # one is from the end of its run: complete.
    n_ctl = counts["/controller/state/ref1"]
    # Skipped cycles shift the grid of even cycle indices: 0.965 x cycles / 2 was seen with
    # 11.5 % of the cycles skipped, so the bound gives up the share skipped.
    bound = cs["cycles"] / TEL_EVERY * min(0.98, 1 - rigproc.skipped_share(cs))
    assert bound <= n_ctl <= cs["cycles"], (n_ctl, cs["cycles"], cs["overruns"])
    assert 0 < counts["/controller/state/k1"] <= n_ctl  # not on WAITING samples
    t_ref = series["/controller/state/ref1"][0]
    assert t_ref[-1] >= cs["t0"] + DURATION - 0.1, (t_ref[-1], cs["t0"])
    # 1 Hz streams, each sample at least 1 s after the last: an overrun stretches an
    # interval by the ticks it skipped (the bound of tests/vcan/test_up.py's 1 Hz check).
    for name, span in (
        ("/plant/bus/tx_frames", es["sim_time_s"]),
        ("/controller/timing/cycles", cs["sim_time_s"] - t_ref[0]),
    ):
        assert span / 1.1 <= counts[name] <= span + 2, (name, span, counts)


# ----------------------------------------------------------------------------- host test


def test_router_clients_listen_on_nothing(tmp_path: Path) -> None:
    """A client opened with the shipped router config adds no listening socket.

    (The router itself listens only where its own config says: here loopback.)
    """
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    client = router_client_config(tmp_path, f"tcp/127.0.0.1:{port}")
    with zenoh.open(zenoh.Config.from_json5(router_config(f"tcp/127.0.0.1:{port}"))):
        before = bound_sockets(os.getpid())
        assert ("tcp", "127.0.0.1", port) in before
        with open_session(client, role="record"), open_session(client, role="plant"):
            assert bound_sockets(os.getpid()) == before
