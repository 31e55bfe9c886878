"""Telemetry: key expressions, session configs, the never-blocking publisher, loopback pub/sub,
and the ``telemetry`` event a publisher emits at close."""

from __future__ import annotations

import json
import math
import re
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from hil.errors import ConfigError
from hil.resources import CONFIG_DIR
from hil.runtime.events import EventLog, read_events
from hil.telemetry.encoding import encode_sample
from hil.telemetry.keys import key_expr, rig_selector, split_key, token_key, token_selector
from hil.telemetry.publisher import Telemetry
from hil.telemetry.session import ROLES, load_config, open_session


def free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def peer_config(tmp_path: Path, ports: list[int] | None = None) -> Path:
    """The shipped peer config with the role table moved to free loopback ports (these,
    one a role, where given)."""
    text = (CONFIG_DIR / "zenoh-peer.json5").read_text()
    for role, port in zip(ROLES, ports or free_ports(len(ROLES)), strict=True):
        text, n = re.subn(
            rf'{role}: "tcp/127\.0\.0\.1:\d+"', f'{role}: "tcp/127.0.0.1:{port}"', text
        )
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
            self.samples.append(
                (str(sample.key_expr), str(sample.encoding), json.loads(sample.payload.to_bytes()))
            )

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
    assert token_key("kiln", "plant") == "kiln-hil/kiln/plant"
    assert token_selector("kiln") == "kiln-hil/kiln/*"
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
    text = (
        (CONFIG_DIR / "zenoh-router.json5")
        .read_text()
        .replace("127.0.0.1:7447", f"127.0.0.1:{port}")
    )
    path = tmp_path / "router.json5"
    path.write_text(text)
    router_cfg = zenoh.Config.from_json5(
        json.dumps(
            {
                "mode": "router",
                "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                "scouting": {"multicast": {"enabled": False}},
            }
        )
    )
    with (
        zenoh.open(router_cfg),
        open_session(path, role="plant") as a,
        open_session(path, role="record") as b,
    ):
        got = Collector()
        sub = b.declare_subscriber(rig_selector("kiln"), got)
        with Telemetry(a, rig="kiln", source="plant") as tel:
            assert tel.wait_for_subscribers("state", timeout=5)
            for i in range(50):
                tel.publish("state", i * 0.01, dT1=float(i))
        samples = got.wait(51)
        sub.undeclare()
    assert [p["seq"] for k, _, p in samples if k.endswith("/state")] == list(range(50))
    assert samples[-1][0] == "kiln-hil/kiln/plant/tally", samples[-1]


# --------------------------------------------------------------------------- publisher


def test_session_none_is_a_counting_no_op(tmp_path: Path) -> None:
    events = EventLog(tmp_path / "ev.jsonl", source="controller")
    with Telemetry(None, rig="kiln", source="controller", events=events) as tel:
        for i in range(10):
            tel.publish("state", i * 0.01, k1=1.0, D=[0.1, 0.2, 0.3, 0.4], bad=object())
    assert (tel.published, tel.lost, tel.dropped) == (10, 0, 0)
    tel.close()  # idempotent: one event
    tel.publish("state", 1.0, k1=1.0)  # after close: counted, never raised
    assert (tel.lost, tel.dropped) == (1, 0)  # lost, but not for a full queue
    (ev,) = read_events(tmp_path / "ev.jsonl")
    assert ev["source"] == "controller" and ev["event"] == "telemetry" and ev["t"] == 0.09
    assert {k: ev[k] for k in ("key", "published", "lost", "dropped", "delivered")} == {
        "key": "kiln/controller",
        "published": 10,
        "lost": 0,
        "dropped": 0,
        "delivered": None,
    }


def test_queue_never_blocks(tmp_path: Path) -> None:
    events = EventLog(tmp_path / "ev.jsonl", source="plant")
    with open_session(peer_config(tmp_path), role="plant") as session:
        tel = Telemetry(session, rig="kiln", source="plant", queue_size=8, events=events)
        n = 100_000
        t0 = time.perf_counter()
        for i in range(n):
            tel.publish("state", i * 1e-3, dT1=1.0, dT2=2.0, Tf1=3.0, mode=1, watchdog=False)
        elapsed = time.perf_counter() - t0
        tel.close(timeout=2.0)
    assert elapsed < 2.0, f"{n} publishes took {elapsed:.2f} s"
    assert tel.dropped > 0 and tel.lost >= tel.dropped
    assert tel.published + tel.lost == n
    (ev,) = read_events(tmp_path / "ev.jsonl", event="telemetry")
    assert (ev["key"], ev["published"], ev["lost"], ev["dropped"]) == (
        "kiln/plant",
        tel.published,
        tel.lost,
        tel.dropped,
    )


def test_publish_never_raises_on_bad_values(tmp_path: Path) -> None:
    with open_session(peer_config(tmp_path), role="plant") as session:
        got = Collector()
        sub = session.declare_subscriber(rig_selector("kiln"), got)
        with Telemetry(session, rig="kiln", source="plant") as tel:
            tel.publish("state", 0.0, dT1=math.nan, D=[math.inf, 1.0])
            tel.publish("state", 0.1, bad=object())  # not serialisable: dropped, counted
            tel.publish("bad*stream", 0.2, x=1.0)  # invalid key: dropped, counted
            tel.publish("tally", 0.25, x=1.0)  # reserved for the closing tally: dropped
            tel.publish("state", 0.3, dT1=1.0)
        samples = got.wait(3)
        sub.undeclare()
    assert tel.nan_encoded == 1 and tel.published == 2 and (tel.lost, tel.dropped) == (3, 0)
    assert tel.tallied
    assert [s[2] for s in samples] == [
        {"t": 0.0, "seq": 0, "dT1": None, "D": [None, 1.0]},
        {"t": 0.3, "seq": 2, "dT1": 1.0},
        {"t": 0.3, "seq": 0, "sent": {"state": 3, "bad*stream": 1}},
    ]  # the tally, last
    assert samples[-1][0] == "kiln-hil/kiln/plant/tally"


def test_publish_after_session_closed_does_not_raise(tmp_path: Path) -> None:
    session = open_session(peer_config(tmp_path), role="plant")
    tel = Telemetry(session, rig="kiln", source="plant")
    session.close()
    tel.publish("state", 0.0, dT1=1.0)
    tel.close(timeout=1.0)
    assert tel.published + tel.lost == 1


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
        samples = got.wait(201)
        sub.undeclare()
    assert len(samples) == 201
    assert samples.pop() == (
        "kiln-hil/kiln/controller/tally",
        "application/json",
        {"t": 1.99, "seq": 0, "sent": {"state": 200}},
    )
    assert {k for k, _, _ in samples} == {"kiln-hil/kiln/controller/state"}
    assert {e for _, e, _ in samples} == {"application/json"}
    assert [p["seq"] for _, _, p in samples] == list(range(200))
    assert samples[5][2] == {
        "t": 0.05,
        "seq": 5,
        "ref1": 1.0,
        "D": [0.1, 0.2, 0.3, 0.4],
        "feasible": True,
    }


PUBLISHER = textwrap.dedent("""
    import sys, time
    from hil.telemetry.publisher import Telemetry
    from hil.telemetry.session import open_session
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


FROZEN_SUBSCRIBER = textwrap.dedent("""
    import json, signal, sys, threading
    from hil.telemetry.delivery import declare_delivery_queryable
    from hil.telemetry.session import open_session
    seqs, tally, stop = [], [], threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    def on(sample):
        payload = json.loads(sample.payload.to_bytes())
        (tally if str(sample.key_expr).endswith("/tally") else seqs).append(payload["seq"])
    with open_session(sys.argv[1], role="record") as s:
        sub = s.declare_subscriber("kiln-hil/kiln/**", on)
        if sys.argv[2:] == ["answer"]:  # as hil record does
            delivery = declare_delivery_queryable(s, "kiln")
        print("ready", flush=True)
        while not tally and not stop.wait(0.05):
            pass
        print(json.dumps({"n": len(seqs), "gapless": seqs == list(range(len(seqs))),
                          "tally": bool(tally)}), flush=True)
""")


def start_subscriber(cfg: Path, *, answer: bool = False) -> subprocess.Popen:
    """FROZEN_SUBSCRIBER in a process of its own, once it has subscribed; ``answer``: it
    answers closing publishers as a recorder does."""
    sub = subprocess.Popen(
        [sys.executable, "-c", FROZEN_SUBSCRIBER, str(cfg), *(["answer"] if answer else [])],
        stdout=subprocess.PIPE,
        text=True,
    )
    if sub.stdout is None or sub.stdout.readline().strip() != "ready":
        end_subscriber(sub)
        raise AssertionError("the subscriber did not start")
    return sub


def subscriber_result(sub: subprocess.Popen, *, timeout: float) -> dict:
    """What FROZEN_SUBSCRIBER got: it ends once the tally is in, and is told to stop
    when that does not come within ``timeout`` s."""
    try:
        out, _ = sub.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        sub.terminate()
        out, _ = sub.communicate(timeout=30)
    return json.loads(out)


def end_subscriber(sub: subprocess.Popen) -> None:
    if sub.poll() is None:
        sub.send_signal(signal.SIGCONT)
        sub.kill()
        sub.wait()


def _without_transport_settings(path: Path) -> None:
    """Zenoh's own lease (10 s) and wait_before_close (5 s) instead of the shipped ones."""
    text = path.read_text()
    start = text.index("  transport: {")
    end = text.index("\n  },\n", start) + len("\n  },\n")
    path.write_text(text[:start] + text[end:])
    assert json.loads(load_config(path, role="plant").get_json("transport/link/tx/lease")) == 10000


def side_by_side(runs: dict[Any, Callable[[], Any]]) -> dict[Any, Any]:
    """Each run in a thread of its own, all at once: its result, or the exception it
    raised (for the test of that case to raise)."""
    out: dict[Any, Any] = {}

    def run(key: Any) -> None:
        try:
            out[key] = runs[key]()
        except BaseException as exc:  # handed to the test of that case
            out[key] = exc

    threads = [threading.Thread(target=run, args=(key,)) for key in runs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out


def _frozen_subscriber_run(cfg: Path, *, shipped: bool) -> tuple[Telemetry, int, dict]:
    """Publish ~1,000 samples/s for 2 s, SIGSTOP the subscriber for 12 s while publishing
    on, SIGCONT, 2 s more, close: (the publisher, samples published, what the subscriber
    got; given 30 s to get the rest with the ``shipped`` config, 5 s without)."""
    sub = start_subscriber(cfg)
    try:
        with open_session(cfg, role="plant") as session:
            tel = Telemetry(session, rig="kiln", source="plant", queue_size=200_000)
            assert tel.wait_for_subscribers("state", timeout=10)
            pad, n = "x" * 300, 0

            def publish_for(seconds: float) -> None:
                nonlocal n
                end = time.monotonic() + seconds
                while time.monotonic() < end:  # ~1,000 samples/s of ~350 bytes
                    tel.publish("state", n * 1e-3, dT1=float(n), pad=pad)
                    n += 1
                    time.sleep(0.001)

            publish_for(2.0)
            sub.send_signal(signal.SIGSTOP)
            publish_for(12.0)
            sub.send_signal(signal.SIGCONT)
            publish_for(2.0)
            tel.close(timeout=30.0)
        got = subscriber_result(sub, timeout=30 if shipped else 5)
    finally:
        end_subscriber(sub)
    return tel, n, got


@pytest.fixture(scope="module")
def frozen_subscriber_runs(
    tmp_path_factory: pytest.TempPathFactory,
) -> dict[bool, tuple[Telemetry, int, dict] | BaseException]:
    """:func:`_frozen_subscriber_run` with the shipped config and with Zenoh's transport
    defaults, side by side (a thread each, ports of their own): one 16 s, not two."""
    ports = free_ports(2 * len(ROLES))
    cfgs = {}
    for i, shipped in enumerate((True, False)):
        tmp = tmp_path_factory.mktemp("shipped" if shipped else "defaults")
        cfgs[shipped] = peer_config(tmp, ports[i * len(ROLES) : (i + 1) * len(ROLES)])
        if not shipped:
            _without_transport_settings(cfgs[shipped])
    return side_by_side(
        {sh: (lambda sh=sh: _frozen_subscriber_run(cfgs[sh], shipped=sh)) for sh in cfgs}
    )


@pytest.mark.parametrize("shipped", [True, False], ids=["shipped-config", "zenoh-defaults"])
def test_a_subscriber_frozen_12_s_loses_nothing(
    frozen_subscriber_runs: dict[bool, tuple[Telemetry, int, dict] | BaseException],
    shipped: bool,
) -> None:
    """A subscriber that takes no CPU for 12 s (SIGSTOP: a recorder last in line under the
    real-time loops) gets every sample once it runs again: the shipped config's lease and
    wait_before_close keep its link open.  Zenoh's defaults close it (its lease expires)
    and drop what it had buffered, with no trace at either end but the missing samples; in
    some runs the link was not made again, and everything after was lost too."""
    res = frozen_subscriber_runs[shipped]
    if isinstance(res, BaseException):
        raise res
    tel, n, got = res
    assert tel.lost == 0 and tel.published == n
    if shipped:
        assert got == {"n": n, "gapless": True, "tally": True}, (got, n)
    else:  # the link was closed while the subscriber was stopped (its lease expired)
        assert got["n"] < n - 1000, (got, n)


LAGGING_CASES = ("recorder-answers", "recorder-too-late", "no-answer")


def _lagging_recorder_run(tmp: Path, cfg: Path, case: str) -> dict:
    """The subscriber (answering as a recorder does, but for ``no-answer``) stopped, 5,000
    samples published, the subscriber resumed 3 s later by a timer while ``close`` waits
    (1 s for its confirmation ``recorder-too-late``, else 30 s)."""
    sub = start_subscriber(cfg, answer=case != "no-answer")
    events = EventLog(tmp / "ev.jsonl", source="emulator")
    try:
        with open_session(cfg, role="plant") as session:
            tel = Telemetry(session, rig="kiln", source="plant", queue_size=100_000, events=events)
            assert tel.wait_for_subscribers("state", timeout=10)
            sub.send_signal(signal.SIGSTOP)
            n, pad = 5000, "x" * 300  # ~1.7 MB: less than the sockets hold, no put blocks
            for i in range(n):
                tel.publish("state", i * 1e-3, pad=pad)
            resume = threading.Timer(3.0, sub.send_signal, (signal.SIGCONT,))
            resume.start()
            t0 = time.monotonic()
            tel.close(timeout=10.0, deliver_timeout=1.0 if case == "recorder-too-late" else 30.0)
            took = time.monotonic() - t0
            waited = not resume.is_alive()  # the subscriber had been resumed
            resume.join()
        got = subscriber_result(sub, timeout=10)
    finally:
        end_subscriber(sub)
    (ev,) = read_events(tmp / "ev.jsonl", event="telemetry")
    return {"tel": tel, "n": n, "got": got, "took": took, "waited": waited, "event": ev}


@pytest.fixture(scope="module")
def lagging_recorder_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """:func:`_lagging_recorder_run` of each case, side by side (a thread and ports each):
    the three 3 s waits at once."""
    ports = free_ports(len(LAGGING_CASES) * len(ROLES))
    runs: dict[str, tuple[Path, Path]] = {}
    for i, case in enumerate(LAGGING_CASES):
        tmp = tmp_path_factory.mktemp(case)
        runs[case] = (tmp, peer_config(tmp, ports[i * len(ROLES) : (i + 1) * len(ROLES)]))
    return side_by_side({c: (lambda c=c: _lagging_recorder_run(*runs[c], c)) for c in runs})


@pytest.mark.parametrize("case", LAGGING_CASES)
def test_close_waits_until_a_lagging_recorder_has_every_sample(
    lagging_recorder_runs: dict[str, Any], case: str
) -> None:
    """A recorder stopped when the publisher closes, resumed 3 s later: ``close`` waits
    for its answer (to the query behind the tally) and it gets every sample and the tally.
    Waiting 1 s only, ``close`` says that none confirmed.  A plain subscriber does not
    answer: ``close`` returns at once, ``delivered`` None (what is in the sockets then rests
    on the session's close, which waits up to Zenoh's 10 s).  The ``telemetry`` event says
    which."""
    res = lagging_recorder_runs[case]
    if isinstance(res, BaseException):
        raise res
    tel, n, got, took, waited, ev = (res[k] for k in ("tel", "n", "got", "took", "waited", "event"))
    assert tel.lost == 0 and tel.published == n
    assert (ev["key"], ev["published"], ev["lost"], ev["dropped"]) == ("kiln/plant", n, 0, 0)
    assert ev["delivered"] is tel.delivered
    if case == "recorder-answers":
        assert waited and tel.delivered is True, took
        assert got == {"n": n, "gapless": True, "tally": True}, (got, n)
    elif case == "recorder-too-late":
        assert not waited and tel.delivered is False, took
        assert took >= 0.9, took  # it waited its deliver_timeout of 1 s
    else:
        assert not waited and tel.delivered is None, took


def test_close_with_a_put_blocked_by_a_frozen_subscriber_returns_and_counts(tmp_path: Path) -> None:
    """A subscriber frozen while the publisher closes: the sender thread is stuck in a put
    (BLOCK, up to wait_before_close); ``close`` returns after its timeout, raises nothing
    (undeclaring the publisher in use raised "Already borrowed"), counts the rest lost and
    sends no tally."""
    cfg = peer_config(tmp_path)
    sub = start_subscriber(cfg)
    events = EventLog(tmp_path / "ev.jsonl", source="emulator")
    try:
        with open_session(cfg, role="plant") as session:
            tel = Telemetry(session, rig="kiln", source="plant", queue_size=100_000, events=events)
            assert tel.wait_for_subscribers("state", timeout=10)
            sub.send_signal(signal.SIGSTOP)
            n, pad = 20_000, "x" * 2000  # 40 MB: more than the sockets hold
            for i in range(n):
                tel.publish("state", i * 1e-3, pad=pad)
                time.sleep(0.0002)
            tel.close(timeout=2.0)
            returned_while_blocked = tel._thread is not None and tel._thread.is_alive()
            sub.kill()  # the blocked put returns before the session closes
            sub.wait()
    finally:
        end_subscriber(sub)
    assert returned_while_blocked  # it did not wait out the put (30 s)
    assert tel.lost > 0 and tel.published + tel.lost == n
    assert not tel.tallied and tel.delivered is None
    (ev,) = read_events(tmp_path / "ev.jsonl", event="telemetry")
    assert (ev["lost"], ev["delivered"]) == (tel.lost, None)
    # the put still blocked at close came through after it: in neither of the event's counts
    assert ev["published"] <= tel.published <= ev["published"] + 1
