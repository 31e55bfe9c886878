"""Bad input, counted: frames at an emulator, broken config files, malformed payloads.

- :func:`fuzz_frames`: ``FUZZ_FRAMES`` random and crafted CAN frames at an emulator
  (in-process, python-can ``virtual`` bus: every frame reaches its checks, none is
  dropped, so each one is accounted for), once never armed (HOLDING) and once armed
  (RUNNING, a valid HeatCmd sender keeping it so); none may be applied;
- :func:`fuzz_configs`: hypothesis-generated broken rig and scenario files, each of
  which must be a ConfigError naming the file and the key, never a traceback;
- :func:`fuzz_zenoh`: malformed Zenoh payloads on the telemetry keys, each of which the
  recorder must count and skip.

Each returns its figures with a ``violations`` list.
"""

from __future__ import annotations

import json
import random
import re
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hil.errors import ConfigError, HilError
from hil.protocol.enums import CtrlState, PlantCommandCode, PlantMode
from hil.recording.rrd import rrd_verify
from hil.resources import CONFIG_DIR
from hil.studies.campaign.plan import CONFIG_EXAMPLES, FUZZ_FRAMES, SCENARIO, ZENOH_MALFORMED

#: Module -> distribution of what the bad-input phase imports beyond the base install
#: (the ``[campaign]`` extra).
EXTRA_MODULES = {"hypothesis": "hypothesis", "tomli_w": "tomli-w"}


def require_extras() -> None:
    """The bad-input phase's libraries are importable, else a one-line error.

    They are the ``[campaign]`` extra, not run-time dependencies of the rig; checked
    before the campaign's first run, not an hour later at its bad-input phase."""
    from importlib.util import find_spec

    missing = [dist for mod, dist in EXTRA_MODULES.items() if find_spec(mod) is None]
    if missing:
        raise HilError(
            f"hil campaign's bad-input phase needs {' and '.join(missing)}, not installed: "
            "pip install 'kiln-hil[campaign]' (or skip the phase with --no-bad-input)"
        )


def _signal(codec: Any, frame: str, name: str) -> Any:
    """A signal's DBC declaration (start bit, length, scale, limits)."""
    return next(s for s in codec.frame(frame).signals if s.name == name)


def _put(word: int, sig: Any, raw: int) -> int:
    """``word`` (the frame's 64 data bits, little-endian) with ``sig``'s bits set to
    ``raw`` (two's complement for a signed signal)."""
    mask = (1 << sig.length) - 1
    return (word & ~(mask << sig.start)) | ((raw & mask) << sig.start)


def _raw_range(sig: Any) -> tuple[int, int, int, int]:
    """(lowest raw value the bits hold, lowest and highest within the DBC's limits,
    highest the bits hold) of a linear signal."""
    bottom = -(1 << (sig.length - 1)) if sig.is_signed else 0
    top = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
    lo = round((sig.minimum - sig.offset) / sig.factor)
    hi = round((sig.maximum - sig.offset) / sig.factor)
    return bottom, lo, hi, top


def crafted_frames(codec: Any, rng: random.Random, n: int) -> list[Any]:
    """Random and crafted frames at the emulator, none of them a valid command from a
    running controller (also used by the vcan fuzz test; it includes what cangen sends:
    random IDs, DLCs, extended and remote frames)."""
    import can

    from hil.protocol.codec import FRAME_LENGTH

    heat, pcmd = codec.frame_id("HeatCmd"), codec.frame_id("PlantCommand")
    dbc_ids = [f.frame_id for f in codec.frames]
    state_sig, tf1_sig = (
        _signal(codec, "HeatCmd", "CtrlState"),
        _signal(codec, "HeatCmd", "Tf1_cmd"),
    )
    tf1_bottom, tf1_lo, tf1_hi, tf1_top = _raw_range(tf1_sig)
    _, _, state_hi, state_top = _raw_range(state_sig)
    waiting = codec.encoder("HeatCmd").encode(
        CtrlState=int(CtrlState.WAITING), Tf1_cmd=123456.5, Tf2_cmd=6543.5
    )
    keep = codec.encoder("PlantCommand").encode(  # logged only
        Command=int(PlantCommandCode.RESET_WATCHDOG)
    )
    out: list[Any] = []
    while len(out) < n:
        kind = rng.random()
        ext = remote = False
        if kind < 0.2:  # random ID (in or out of the DBC), DLC and data: cangen -I r -L r -D r
            arb = rng.randrange(0x800)
            data = bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 8)))
        elif kind < 0.25:  # extended or remote
            ext = rng.random() < 0.5
            remote = not ext
            arb = rng.randrange(0x20000000 if ext else 0x800)
            data = b"" if remote else bytes(rng.getrandbits(8) for _ in range(8))
        elif kind < 0.45:  # random DLC and payload on a DBC ID
            arb = rng.choice([heat, heat, pcmd, *dbc_ids])
            data = bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 8)))
        elif kind < 0.55:  # a running command with a corrupted CRC
            arb = heat
            word = _put(rng.getrandbits(64), state_sig, int(CtrlState.RUNNING))
            b = bytearray(word.to_bytes(8, "little"))
            b[0] = codec.e2e_crc(arb, bytes(b)) ^ rng.randint(1, 255)
            data = bytes(b)
        elif kind < 0.65:  # a valid frame cut short
            m = waiting if rng.random() < 0.5 else keep
            arb, data = m.arbitration_id, bytes(m.data)[: rng.randint(0, 7)]
        elif kind < 0.85:  # valid CRC, random counter, out of range (Tf1 raw or state)
            arb = heat
            word = rng.getrandbits(64)
            if rng.random() < 0.5:
                word = _put(
                    word,
                    tf1_sig,
                    rng.choice(
                        [rng.randint(tf1_hi + 1, tf1_top), rng.randint(tf1_bottom, tf1_lo - 1)]
                    ),
                )
            else:
                word = _put(word, state_sig, rng.randint(state_hi + 1, state_top))
            b = bytearray(word.to_bytes(8, "little"))
            b[0] = codec.e2e_crc(arb, bytes(b))
            data = bytes(b)
        else:  # replays of one valid (not running) frame
            m = waiting if rng.random() < 0.5 else keep
            arb, data = m.arbitration_id, bytes(m.data)
        if arb == heat and len(data) == FRAME_LENGTH and not ext and not remote:
            d = codec.decode_unchecked(
                can.Message(arbitration_id=arb, data=data, is_extended_id=False)
            )
            if d.crc_ok and d.signals["CtrlState"] == CtrlState.RUNNING:
                data = bytes([data[0] ^ 1]) + data[1:]  # never a valid running command
        out.append(
            can.Message(
                arbitration_id=arb,
                data=data,
                dlc=len(data),
                is_extended_id=ext,
                is_remote_frame=remote,
            )
        )
    return out


#: The heat an armed plant's valid sender commands while the fuzz goes (W): no fuzzed
#: frame carries it, so an applied value other than it (or zero) is a fuzzed one.
ARMED_U = (150000.0, 50000.0)


def fuzz_frames(n: int = FUZZ_FRAMES, *, seed: int = 20240611) -> dict[str, Any]:
    """``n`` frames at an emulator on a virtual bus, once at a plant never armed
    (HOLDING) and once at an armed one (RUNNING: a valid HeatCmd sender keeps it so
    meanwhile); every frame must be counted, none applied."""
    out = _fuzz_plant(n, seed=seed, armed=False)
    armed = _fuzz_plant(n, seed=seed + 1, armed=True)
    out["armed"] = {k: v for k, v in armed.items() if k != "violations"}
    out["violations"] += [f"armed plant: {v}" for v in armed["violations"]]
    return out


def _fuzz_plant(n: int, *, seed: int, armed: bool) -> dict[str, Any]:
    import can

    from hil.analysis import build
    from hil.config.schema import load_rig, load_scenario
    from hil.protocol.codec import Codec
    from hil.runtime.process import StopFlag
    from plant_emulator.daemon import Emulator
    from plant_emulator.model.kiln import steady_state_input

    codec, rig, sc = Codec(), load_rig(), load_scenario(SCENARIO)
    frames = crafted_frames(codec, random.Random(seed), n)
    channel = f"fuzz-{uuid.uuid4().hex[:8]}"
    emu_bus = can.Bus(interface="virtual", channel=channel)
    # no timestamps (0): each frame meets every check but the E2E arrival-time one (a
    # burst of frames microseconds apart would all be EARLY: hil.protocol.e2e_sm)
    tx = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    stop = StopFlag()
    speed = 5.0
    emu = Emulator(
        scenario=sc,
        rig=rig,
        plant=build.true_plant(sc),
        bus=emu_bus,
        codec=codec,
        telemetry=None,
        speed=speed,
        stop=stop,
        trace=True,
    )
    res: dict[str, Any] = {}
    th = threading.Thread(target=lambda: res.setdefault("summary", emu.run()), daemon=True)
    t0 = time.monotonic()
    th.start()
    keys = (
        "rx_ok",
        "rx_ignored",
        "rx_bad_crc",
        "rx_bad_counter",
        "rx_bad_length",
        "rx_out_of_range",
        "rx_unknown",
        "rx_other",
    )
    sender = _ArmedSender(codec, channel, 1.0 / sc.design.rate_hz / speed) if armed else None
    try:
        if sender is not None:
            sender.start()
            deadline = time.monotonic() + 30
            while emu.safety.mode != PlantMode.RUNNING and time.monotonic() < deadline:
                time.sleep(0.01)
            time.sleep(0.2)
        armed_before = emu.safety.mode == PlantMode.RUNNING
        for i in range(0, n, 5000):
            for m in frames[i : i + 5000]:
                tx.send(m)
            time.sleep(0.02)
        deadline = time.monotonic() + 120
        valid = (lambda: sender.sent) if sender is not None else (lambda: 0)
        while time.monotonic() < deadline and sum(emu.counters()[k] for k in keys) < n + valid():
            time.sleep(0.05)
        time.sleep(0.2)
        armed_after = emu.safety.mode == PlantMode.RUNNING
    finally:
        if sender is not None:
            sender.stop()
        sent_valid = sender.sent if sender is not None else 0
        stop.set()
        th.join(30)
        tx.shutdown()
        emu_bus.shutdown()
    s = res.get("summary", {})
    counted = {k: s.get(k, 0) for k in keys}
    tr = {k: np.asarray(v) for k, v in (emu.trace or {}).items()}
    total = sum(counted.values()) - sent_valid
    out: dict[str, Any] = {
        "sent": n,
        "counted": total,
        "by_kind": counted,
        "mode": s.get("mode"),
        "wall_s": round(time.monotonic() - t0, 1),
        "bus": "python-can virtual (in-process emulator)",
    }
    out["violations"] = []
    if armed:
        running = tr["mode"] == PlantMode.RUNNING
        lo, hi = rig.emulator.heat_min_W, rig.emulator.heat_max_W
        ok = {(min(max(ARMED_U[0], lo[0]), hi[0]), min(max(ARMED_U[1], lo[1]), hi[1])), (0.0, 0.0)}
        applied = set(zip(tr["u1"][running].tolist(), tr["u2"][running].tolist(), strict=True))
        out.update(
            valid_commands_sent=sent_valid,
            armed_during=bool(armed_before and armed_after),
            none_applied=applied <= ok,
            foreign_applied=len(applied - ok),
        )
        if not armed_before:
            out["violations"].append("the valid sender did not arm the plant: not fuzzed armed")
        if not out["none_applied"]:
            out["violations"].append(
                f"{len(applied - ok)} applied heat value(s) no valid command carried, e.g. "
                f"{sorted(applied - ok)[0]}"
            )
    else:
        hold = steady_state_input(emu.plant.coeffs, sc.initial.dT1, sc.initial.dT2)
        out["none_applied"] = bool(
            s.get("control_start") is None
            and np.all(tr["mode"] == PlantMode.HOLDING)
            and np.all(tr["u1"] == hold[0])
            and np.all(tr["u2"] == hold[1])
        )
        if not out["none_applied"]:
            out["violations"].append("a fuzzed frame released the hold or was applied")
    if total != n:
        out["violations"].append(f"{n - total} fuzzed frames not accounted for")
    if counted["rx_other"]:
        out["violations"].append(
            f"{counted['rx_other']} internal/bus errors: {s.get('last_reject')}"
        )
    return out


class _ArmedSender:
    """A running controller's valid HeatCmd (ARMED_U) every ``period_s`` wall s on its own
    virtual bus handle, from a thread: it arms the plant and keeps it RUNNING."""

    def __init__(self, codec: Any, channel: str, period_s: float) -> None:
        import can

        self.enc = codec.encoder("HeatCmd")
        self.bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        self.period = period_s
        self.sent = 0
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        nxt = time.monotonic()
        while not self._stop.is_set():
            m = self.enc.encode(
                CtrlState=int(CtrlState.RUNNING), Tf1_cmd=ARMED_U[0], Tf2_cmd=ARMED_U[1]
            )
            m.timestamp = 0.0
            self.bus.send(m)
            self.sent += 1
            nxt += self.period
            self._stop.wait(max(0.0, nxt - time.monotonic()))

    def start(self) -> None:
        self._th.start()

    def stop(self) -> None:
        self._stop.set()
        self._th.join(5)
        self.bus.shutdown()


def _mutations():
    """A hypothesis strategy of (path, operation, value) edits to a valid document."""
    from hypothesis import strategies as st

    bad_values = st.one_of(
        st.text(max_size=5),
        st.booleans(),
        st.lists(st.integers(), max_size=3),
        st.dictionaries(st.sampled_from(["a", "x"]), st.integers(), max_size=2),
        st.floats(allow_nan=True, allow_infinity=True),
        st.integers(-(10**12), 10**12),
        st.sampled_from([-1, 0, -1e9, 1e12, -273.2, 1e6, 101, 1001]),
    )
    return st.tuples(
        st.integers(0, 10**6), st.sampled_from(["delete", "set", "unknown"]), bad_values
    )


def _paths(doc: Any, prefix: tuple = ()) -> list[tuple]:
    out = []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.append((*prefix, k))
            out += _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out.append((*prefix, i))
            out += _paths(v, (*prefix, i))
    return out


def _edit(doc: Any, path: tuple, op: str, value: Any) -> None:
    node = doc
    for k in path[:-1]:
        node = node[k]
    last = path[-1]
    if op == "delete":
        if isinstance(node, list):
            node.pop(last)
        else:
            del node[last]
    elif op == "unknown" and isinstance(node, dict):
        node[f"{last}_typo"] = value
    else:
        node[last] = value


def fuzz_configs(examples: int = CONFIG_EXAMPLES, *, tmp: Path) -> dict[str, Any]:
    """Broken rig and scenario files: each a ConfigError naming file and key, or valid."""
    import tomllib

    from hypothesis import HealthCheck, given, settings

    from hil.config.schema import load_rig, load_scenario_file

    rig_doc = tomllib.loads((CONFIG_DIR / "rig.toml").read_text())
    sc_doc = tomllib.loads((CONFIG_DIR / "scenarios" / f"{SCENARIO}.toml").read_text())
    sc_doc["faults"] = [
        {
            "kind": "sensor_offset",
            "start_s": 30.0,
            "duration_s": 10.0,
            "offset_K": -20.0,
            "channel": 2,
        },
        {
            "kind": "frame_loss",
            "start_s": 30.0,
            "duration_s": 10.0,
            "p": 0.3,
            "target": "controller",
            "frames": ["HeatCmd"],
        },
    ]
    stats: dict[str, Any] = {}
    for label, base, loader in (
        ("rig", rig_doc, load_rig),
        ("scenario", sc_doc, load_scenario_file),
    ):
        st_ = {
            "generated": 0,
            "valid": 0,
            "config_error_with_file_and_key": 0,
            "config_error_without_key": 0,
            "tracebacks": 0,
            "examples": [],
        }
        check = _config_check(base, tmp / f"fuzz-{label}.toml", loader, st_)
        settings(
            max_examples=examples,
            database=None,
            deadline=None,
            derandomize=True,
            suppress_health_check=list(HealthCheck),
        )(given(edits=_mutations_list())(check))()
        stats[label] = st_
    violations = [
        f"{s['tracebacks']} {k} file(s) gave a traceback, not a ConfigError"
        for k, s in stats.items()
        if s["tracebacks"]
    ]
    violations += [
        f"{s['config_error_without_key']} {k} ConfigError(s) not naming file and key"
        for k, s in stats.items()
        if s["config_error_without_key"]
    ]
    return {"files": stats, "violations": violations}


def _config_check(
    base: dict, path: Path, loader: Callable[[Path], Any], st_: dict[str, Any]
) -> Callable[[list], None]:
    import copy

    import tomli_w

    def check(edits: list) -> None:
        doc = copy.deepcopy(base)
        for i, op, value in edits:
            cur = _paths(doc)
            if not cur:
                break
            _edit(doc, cur[i % len(cur)], op, value)
        try:
            path.write_text(tomli_w.dumps(doc))
        except (TypeError, ValueError):
            return  # not expressible in TOML: not a file anyone can write
        st_["generated"] += 1
        try:
            loader(path)
        except ConfigError as exc:
            msg = str(exc)
            if msg.startswith(f"{path}:") and ("key '" in msg or "not valid TOML" in msg):
                st_["config_error_with_file_and_key"] += 1
            else:
                st_["config_error_without_key"] += 1
                if len(st_["examples"]) < 3:
                    st_["examples"].append(msg[:300])
            return
        except Exception as exc:  # a traceback for the user: what this looks for
            st_["tracebacks"] += 1
            if len(st_["examples"]) < 3:
                st_["examples"].append(f"{type(exc).__name__}: {exc}"[:300])
            return
        st_["valid"] += 1

    return check


def _mutations_list():
    from hypothesis import strategies as st

    return st.lists(_mutations(), min_size=1, max_size=3)


MALFORMED = (
    b"",
    b"\xff\xfe\x00garbage",
    b"not json",
    b"[1, 2, 3]",
    b"42",
    b'"t"',
    b"{",
    b'{"seq": 1, "dT1": 1.0}',
    b'{"t": "soon", "dT1": 1.0}',
    b'{"t": null}',
    b'{"t": NaN, "dT1": 1.0}',
    b'{"t": Infinity}',
    b'{"t": 1.0, "seq": -1}',
    b'{"t": 1.0, "seq": 1.5}',
    b'{"t": 1.0, "dT1": {"a": 1}}',
    b'{"t": 1.0, "dT1": [1, "x"]}',
    b'{"t": 1.0, "": 3}',
    b'{"t": true, "x": 1}',
    b'{"t": 1.0, "seq": true}',
)


def fuzz_zenoh(n: int = ZENOH_MALFORMED, *, tmp: Path) -> dict[str, Any]:
    """Malformed payloads on the telemetry keys of a recorder (private loopback ports)."""
    import socket

    from hil.recording.run import open_recording, run_recorder
    from hil.telemetry.session import ROLES, open_session

    text = (CONFIG_DIR / "zenoh-peer.json5").read_text()
    socks = [socket.socket() for _ in ROLES]
    for s, role in zip(socks, ROLES, strict=True):
        s.bind(("127.0.0.1", 0))
        text = re.sub(
            rf'{role}: "tcp/127\.0\.0\.1:\d+"',
            f'{role}: "tcp/127.0.0.1:{s.getsockname()[1]}"',
            text,
        )
    for s in socks:
        s.close()
    cfg = tmp / "zenoh-fuzz.json5"
    cfg.write_text(text)
    rig = "fuzz"
    rrd = tmp / "zenoh-fuzz.rrd"
    rec_session = open_session(cfg, role="record")
    pub_session = open_session(cfg, role="campaign")
    stop = threading.Event()
    ready = threading.Event()
    out: dict[str, Any] = {}
    rng = random.Random(3)

    def record() -> None:
        out["stats"] = run_recorder(
            rec_session, rec=open_recording(rrd), rig=rig, stop=stop, on_ready=ready.set
        )

    th = threading.Thread(target=record, daemon=True)
    th.start()
    t0 = time.monotonic()
    valid = 0
    try:
        ready.wait(30)
        keys = [
            f"kiln-hil/{rig}/{s}"
            for s in (
                "plant/state",
                "controller/state",
                "plant/events",
                "controller/timing",
                "bus/HeatCmd",
            )
        ]
        pubs = {k: pub_session.declare_publisher(k) for k in keys}
        time.sleep(1.0)  # the recorder's subscription reaches the publishers
        for i in range(n):
            k = keys[i % len(keys)]
            payload = MALFORMED[i % len(MALFORMED)]
            if i % 7 == 0:
                payload = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 40)))
            pubs[k].put(payload)
            if i % 10 == 0:  # a valid sample now and then: recorded
                pubs[keys[0]].put(json.dumps({"t": i * 0.01, "dT1": 1.0}).encode())
                valid += 1
            if i % 50 == 0:
                time.sleep(0.01)
        time.sleep(2.0)
    finally:
        stop.set()
        th.join(60)
        pub_session.close()
        rec_session.close()
    st = out.get("stats")
    res: dict[str, Any] = {
        "sent_malformed": n,
        "sent_valid": valid,
        "wall_s": round(time.monotonic() - t0, 1),
    }
    violations: list[str] = []
    if st is None:
        violations.append("the recorder did not finish")
    else:
        res.update(received=st.received, malformed=st.malformed, recorded=st.recorded, lost=st.lost)
        if st.recorded > valid:
            violations.append(f"{st.recorded - valid} malformed payloads recorded")
        if st.malformed + st.recorded != st.received:
            violations.append("received payloads neither recorded nor counted malformed")
    ok, why = rrd_verify(rrd)
    res["rrd_verify_ok"] = ok
    if not ok:
        violations.append(f"the recording does not verify: {why}")
    res["violations"] = violations
    return res
