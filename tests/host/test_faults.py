"""Fault injection: the pure schedule and transforms, and the daemons' hooks.

Pure tests first (parsing, schedule, each transform active and inactive), then the
emulator and the controller in threads on python-can's virtual bus (as in
tests/host/test_emulator_virtual.py): each fault kind changes what it should while
active and nothing outside its window, and its start and end are published on the
daemon's ``events`` stream.  Last, the over-temperature interlock driven through
the bus by a sensor fault, latched until a PlantCommand reset_interlock frame.
"""

from __future__ import annotations

import random
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
import tomli_w

from controller.daemon import Controller
from hil.analysis import build
from hil.cli import main
from hil.config.schema import load_rig, load_scenario, load_scenario_file
from hil.errors import EXIT_CONFIG, BadCrc, ConfigError
from hil.faults.schedule import FaultSchedule
from hil.faults.spec import KINDS, parse_fault, parse_faults
from hil.faults.transforms import BusFaults, Frame, SensorFaults, actuate, plant_parameters
from hil.protocol.codec import Codec
from hil.runtime.inject import babble_frames
from hil.runtime.process import StopFlag
from plant_emulator.daemon import Emulator
from plant_emulator.safety import PlantMode
from tests.support import rigproc

CODEC = Codec()
RIG = load_rig()
SC = load_scenario("paper-set2")
SPEED = 5.0

# ----------------------------------------------------------------------------- parsing


@pytest.mark.parametrize(
    "text",
    [
        "frame_loss:30:10:p=0.5,target=controller,frames=HeatCmd",
        "delay:30:10:delay_s=0.1,jitter_s=0.05",
        "corrupt:30:10:bytes=2",
        "silence:30:10:target=controller",
        "duplicate:1:2",
        "replay:1:2:age_s=0.3",
        "babble:30:10:frame=0x100,data=valid,rate_hz=5000",
        "sensor_stuck:30:10:channel=1",
        "sensor_offset:30:10:offset_K=-20",
        "sensor_noise:30:10:sigma_K=2",
        "sensor_drift:30:10:rate_K_per_s=0.5,channel=2",
        "sensor_out_of_range:30:10",
        "actuator_saturation:30:10:max_W=20000,channel=both",
        "actuator_failed:30:10:channel=2",
        "actuator_gain:30:10:gain=0.3",
        "plant_c_step:30:10:factor=1.5",
        "plant_door:30:10:S12_m2=10",
        "kill_controller:30:5",
        "kill_emulator:30:5",
        "kill_recorder:30:5",
        "kill_tap:30:5",
    ],
)
def test_every_kind_parses_and_its_label_parses_back(text: str) -> None:
    f = parse_fault(text)
    assert f.kind == text.split(":")[0] and f.start_s == float(text.split(":")[1])
    assert parse_fault(f.label()) == f


def test_all_kinds_are_covered_by_the_parse_test() -> None:
    assert len(KINDS) == 26  # the machine kinds: tests/pure/test_machine_faults.py


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ("sensor_offset", "expected KIND:START:DURATION"),
        ("nope:1:2", "unknown fault kind 'nope'"),
        ("sensor_offset:soon:2", "start_s 'soon' is not a number"),
        ("sensor_offset:1:long", "duration_s 'long' is not a number"),
        ("sensor_offset:1:0", "key 'duration_s'"),
        ("sensor_offset:-1:2", "key 'start_s'"),
        ("sensor_offset:1:2:offsetK=3", "key 'offsetK': unknown parameter"),
        ("sensor_offset:1:2:offset_K=hot", "key 'offset_K'"),
        ("sensor_offset:1:2:channel=3", "key 'channel'"),
        ("frame_loss:1:2:p=1.5", "key 'p'"),
        ("frame_loss:1:2:target=nobody", "key 'target'"),
        (
            "frame_loss:1:2:frames=HeatCmd",
            "key 'frames': Value error, HeatCmd not sent by the plant",
        ),
        ("babble:1:2:frame=4096", "key 'frame'"),
        ("corrupt:1:2:bytes=9", "key 'bytes'"),
        ("sensor_offset:1:2:oops", "parameter 'oops' is not k=v"),
    ],
)
def test_fault_parsing_errors_name_the_bad_item(text: str, named: str) -> None:
    with pytest.raises(ConfigError) as ei:
        parse_fault(text)
    msg = str(ei.value)
    assert msg.startswith(f"--fault {text!r}: ") and named in msg, msg


def test_scenario_faults_are_validated_and_errors_name_file_and_key(tmp_path: Path) -> None:
    doc = load_scenario("paper-set2").model_dump(exclude={"faults"}, exclude_defaults=True)
    good = {"kind": "sensor_offset", "start_s": 30, "duration_s": 10, "offset_K": -25, "channel": 2}
    doc["faults"] = [good]
    p = tmp_path / "ok.toml"
    p.write_text(tomli_w.dumps(_no_none(doc)))
    sc = load_scenario_file(p)
    assert sc.faults[0].kind == "sensor_offset" and sc.faults[0].offset_K == -25
    for bad, key in (
        ({"offset_K": "x"}, "faults.0.offset_K"),
        ({"kind": "nope"}, "faults.0.kind"),
        ({"volume": 3}, "faults.0.volume"),
        ({"duration_s": -1}, "faults.0.duration_s"),
    ):
        doc["faults"] = (
            [{**good, **bad}]
            if "kind" not in bad
            else [{"kind": "nope", "start_s": 1, "duration_s": 1}]
        )
        p.write_text(tomli_w.dumps(_no_none(doc)))
        with pytest.raises(ConfigError) as ei:
            load_scenario_file(p)
        assert str(p) in str(ei.value) and f"key '{key}'" in str(ei.value), str(ei.value)


def _no_none(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _no_none(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, list | tuple):
        return [_no_none(v) for v in obj if v is not None]
    return obj


def test_cli_fault_errors_are_config_errors_naming_the_item(
    capsys: pytest.CaptureFixture[str],
) -> None:
    for argv in (
        ["emulator", "--no-telemetry", "--fault", "sensor_offset:1:2:offsetK=1"],
        ["controller", "--no-telemetry", "--fault", "sensor_offset:1:2:offsetK=1"],
        ["up", "--fault", "sensor_offset:1:2:offsetK=1"],
    ):
        assert main(argv) == EXIT_CONFIG
        err = capsys.readouterr().err
        assert "--fault 'sensor_offset:1:2:offsetK=1': key 'offsetK'" in err, err


def test_killing_a_process_hil_up_does_not_start_is_refused(
    capsys: pytest.CaptureFixture[str],
) -> None:
    for fault, missing in (("kill_recorder:5:5", "--record"), ("kill_tap:5:5", "--tap")):
        assert main(["up", "--fault", fault]) == EXIT_CONFIG
        err = capsys.readouterr().err
        assert f"fault '{fault}': there is no" in err and missing in err, err


# ----------------------------------------------------------------------------- schedule


def test_schedule_active_and_transitions() -> None:
    a, b = parse_faults(["sensor_offset:1:2", "frame_loss:2:0.5"])
    s = FaultSchedule([a, b])
    assert s.active(None) == [] and s.active(0.99) == []
    assert s.active(1.0) == [a] and s.active(2.2) == [a, b] and s.active(2.5) == [a]
    assert s.active(3.0) == []  # [start, end)
    assert s.transitions(None) == ([], [])
    assert s.transitions(0.5) == ([], [])
    assert s.transitions(1.0) == ([a], [])
    assert s.transitions(1.5) == ([], [])
    assert s.transitions(10.0) == ([b], [a, b])  # b's window skipped over: both
    assert s.transitions(11.0) == ([], [])
    assert s.of_kinds(["frame_loss"]).faults == [b]


# ----------------------------------------------------------------------------- transforms


def test_sensor_faults_act_in_their_window_on_their_channel_only() -> None:
    faults = parse_faults(
        [
            "sensor_offset:1:1:offset_K=5,channel=1",
            "sensor_drift:3:1:rate_K_per_s=2,channel=2",
            "sensor_stuck:5:1",
            "sensor_out_of_range:7:1:value_K=2500",
            "sensor_noise:9:1:sigma_K=1,channel=2",
        ]
    )
    s = SensorFaults(faults, seed=1)
    for t in (None, 0.0, 0.99, 2.0, 4.0, 6.0, 8.0, 10.0, 20.0):
        assert s.apply(t, 0, 500.0) == 500.0 or 5 <= (t or 0) < 6 or 7 <= (t or 0) < 8
    assert s.apply(1.5, 0, 500.0) == 505.0 and s.apply(1.5, 1, 700.0) == 700.0
    assert s.apply(3.5, 1, 700.0) == pytest.approx(701.0) and s.apply(3.5, 0, 500.0) == 500.0
    assert s.apply(5.0, 0, 500.0) == 500.0 and s.apply(5.5, 0, 520.0) == 500.0  # stuck
    assert s.apply(5.9, 1, 700.0) == 700.0 and s.apply(5.95, 1, 710.0) == 700.0
    assert s.apply(6.0, 0, 520.0) == 520.0  # released
    assert s.apply(7.5, 0, 500.0) == 2500.0 and s.apply(7.5, 1, 700.0) == 2500.0
    noisy = [s.apply(9.5, 1, 700.0) for _ in range(200)]
    assert 0.5 < float(np.std(noisy)) < 1.5 and s.apply(9.5, 0, 500.0) == 500.0


def test_actuator_faults() -> None:
    u = (100_000.0, 40_000.0)
    sat, failed, gain = parse_faults(
        [
            "actuator_saturation:1:1:max_W=50000,channel=both",
            "actuator_failed:3:1:channel=2",
            "actuator_gain:5:1:gain=0.25",
        ]
    )
    for t in (None, 0.5, 2.0, 4.0, 6.0):
        assert actuate([sat, failed, gain], t, u) == (u, (False, False))
    assert actuate([sat], 1.5, u) == ((50_000.0, 40_000.0), (False, False))
    assert actuate([failed], 3.5, u) == ((100_000.0, 0.0), (False, True))
    assert actuate([gain], 5.5, u) == ((25_000.0, 40_000.0), (False, False))


def test_plant_faults() -> None:
    c_step, door = parse_faults(["plant_c_step:1:1:factor=1.5", "plant_door:1.5:1:S12_m2=9"])
    assert plant_parameters([c_step, door], 0.5, c=1000.0, S12=4.0) == (1000.0, 4.0)
    assert plant_parameters([c_step, door], 1.2, c=1000.0, S12=4.0) == (1500.0, 4.0)
    assert plant_parameters([c_step, door], 1.7, c=1000.0, S12=4.0) == (1500.0, 9.0)
    assert plant_parameters([c_step, door], 2.2, c=1000.0, S12=4.0) == (1000.0, 9.0)
    assert plant_parameters([c_step, door], 3.0, c=1000.0, S12=4.0) == (1000.0, 4.0)


def _frame(name: str = "PlantTemps", **sig: Any) -> Frame:
    enc = CODEC.encoder(name)
    sig = sig or {"SensorStatus": 0, "dT1": 500.0, "dT2": 700.0}
    m = enc.encode(**sig)
    return Frame(name, m.arbitration_id, bytes(m.data))


def test_bus_faults_inactive_or_other_target_pass_frames_unchanged() -> None:
    bf = BusFaults(
        parse_faults(["frame_loss:1:1", "corrupt:1:1:target=controller"]), target="plant"
    )
    fr = _frame()
    assert bf.send(None, fr) == [fr] and bf.send(0.5, fr) == [fr] and bf.send(2.0, fr) == [fr]
    assert bf.send(1.5, fr) == []  # the loss is the plant's; the corruption is not
    assert not BusFaults(parse_faults(["frame_loss:1:1"]), target="controller")
    only = BusFaults(parse_faults(["frame_loss:1:1:frames=PlantStatus"]), target="plant")
    assert only.send(1.5, fr) == [fr]
    st = _frame("PlantStatus", PlantMode=1, Tf1_act=1.0, Tf2_act=2.0)
    assert only.send(1.5, st) == []


def test_frame_loss_probability_and_silence() -> None:
    bf = BusFaults(parse_faults(["frame_loss:0:100:p=0.3"]), target="plant", seed=3)
    kept = sum(len(bf.send(1.0, _frame())) for _ in range(2000))
    assert 1300 < kept < 1500 and bf.dropped == 2000 - kept
    silent = BusFaults(parse_faults(["silence:0:1"]), target="plant")
    assert silent.send(0.5, _frame()) == [] and silent.send(1.0, _frame()) != []


def test_corruption_flips_bytes_and_the_receiver_rejects_it() -> None:
    bf = BusFaults(parse_faults(["corrupt:0:1:bytes=2"]), target="plant", seed=5)
    dec = CODEC.decoder(["PlantTemps"])
    for _ in range(200):
        fr = _frame()
        (out,) = bf.send(0.5, fr)
        assert sum(a != b for a, b in zip(out.data, fr.data, strict=True)) == 2
        with pytest.raises(BadCrc):
            dec.decode(
                can.Message(arbitration_id=out.frame_id, data=out.data, is_extended_id=False)
            )


def test_duplicate_and_replay() -> None:
    dup = BusFaults(parse_faults(["duplicate:0:1"]), target="plant")
    fr = _frame()
    assert dup.send(0.5, fr) == [fr, fr]
    rep = BusFaults(parse_faults(["replay:0:10:age_s=0.5"]), target="plant")
    enc = CODEC.encoder("PlantTemps")
    frames = [
        Frame("PlantTemps", 0x100, bytes(enc.encode(SensorStatus=0, dT1=500.0 + i, dT2=700.0).data))
        for i in range(100)
    ]
    outs = [rep.send(0.01 * i, f) for i, f in enumerate(frames)]
    assert outs[0] == [frames[0]]  # nothing old enough yet
    assert outs[60][0] == frames[60] and len(outs[60]) == 2
    old = outs[60][1]
    i_old = frames.index(old)
    assert 0.5 - 0.011 <= 0.6 - 0.01 * i_old <= 0.5 + 0.011
    # The decoder rejects a replay (its counter is stale).
    dec = CODEC.decoder(["PlantTemps"])
    verdicts = []
    for out in outs[55:65]:
        for f in out:
            try:
                dec.decode(
                    can.Message(arbitration_id=f.frame_id, data=f.data, is_extended_id=False)
                )
                verdicts.append(True)
            except Exception:
                verdicts.append(False)
    assert verdicts.count(False) >= 9


def test_delay_holds_frames_and_releases_them_in_time() -> None:
    bf = BusFaults(parse_faults(["delay:1:1:delay_s=0.05"]), target="plant")
    a, b = _frame(), _frame()
    assert bf.send(1.0, a) == [] and bf.send(1.02, b) == []
    assert bf.due(1.04) == [] and bf.due(1.05) == [a]
    assert bf.due(1.07) == [b] and bf.due(2.0) == []
    assert bf.send(2.0, a) == [a]  # over: straight through
    jit = BusFaults(parse_faults(["delay:0:10:delay_s=0.0,jitter_s=0.1"]), target="plant", seed=2)
    for i in range(50):
        jit.send(i * 0.01, _frame())
    released = [len(jit.due(0.01 * i)) for i in range(70)]
    assert sum(released) == 50 and jit.due(None) == []


def _clock_pair(speed: float, plant_origin=lambda: None):
    """A BusClock on one end of a virtual channel; a sender stamping frames as it likes."""
    from hil.runtime.inject import BusClock

    ch = f"clock-{time.monotonic_ns()}"
    rx = can.Bus(interface="virtual", channel=ch)
    tx = can.Bus(interface="virtual", channel=ch, preserve_timestamps=True)
    clock = BusClock(rx, CODEC, speed, plant_origin=plant_origin)
    ses, clk = CODEC.encoder("PlantSession"), CODEC.encoder("PlantClock")

    def send(sim: float, cs: float | None, arrived: float) -> None:
        """PlantSession and PlantClock, arriving ``arrived`` s (wall) ago."""
        for m in (
            ses.encode(SessionFlags=0 if cs is None else 1, ControlStart=cs or 0.0),
            clk.encode(ClockFlags=0, SimTime=sim, RxRejected=0),
        ):
            m.timestamp = time.time() - arrived
            tx.send(m)
        clock.poll()

    return clock, send, (rx, tx)


def test_bus_clock_uses_arrival_times_and_keeps_the_tightest_frame() -> None:
    clock, send, buses = _clock_pair(speed=2.0)
    try:
        send(4.0, None, 0.0)
        assert clock.fault_time() is None  # not under control yet
        # Arrived 0.3 s before the poll got to it: the plant's clock has run on 0.6 s.
        # (After the poll before it: a frame is never older than that poll's start.)
        time.sleep(0.35)
        send(12.0, 10.0, 0.3)
        assert clock.fault_time() == pytest.approx(2.6, abs=0.02)
        assert clock.sim_time() == pytest.approx(12.6, abs=0.02)
        # A frame held up on its way (it says less than the clock must be at): ignored.
        send(12.0, 10.0, 0.0)
        assert clock.fault_time() == pytest.approx(2.6, abs=0.02)
        # One that came through quicker than the first: the estimate moves up to it.
        send(13.0, 10.0, 0.0)
        assert clock.fault_time() == pytest.approx(3.0, abs=0.02)
        # The emulator restarted (its clock from 0): the fault time runs on, unmoved.
        send(0.5, 0.2, 0.0)
        send(9.0, 0.2, 0.0)
        assert clock.fault_time() == pytest.approx(3.0, abs=0.02)
    finally:
        for b in buses:
            b.shutdown()


def test_bus_clock_on_the_emulators_own_origin_is_exact() -> None:
    # The plant's sim time 0 was 6 s ago (wall) at 2x: its clock reads 12 s now, whatever
    # its frames say; the fault time counts from ControlStart (10 s).
    origin: list[float] = []
    clock, send, buses = _clock_pair(2.0, plant_origin=lambda: origin[0] if origin else None)
    try:
        send(11.0, 10.0, 0.0)  # a frame held up on its way (1 s of sim); no origin yet
        assert not clock.exact and clock.fault_time() == pytest.approx(1.0, abs=0.02)
        origin.append(time.time() - 6.0)
        send(11.0, 10.0, 0.0)
        assert clock.exact and clock.fault_time() == pytest.approx(2.0, abs=0.02)
        send(13.0, 10.0, 0.0)  # a frame "ahead" of it does not move it
        assert clock.sim_time() == pytest.approx(12.0, abs=0.02)
    finally:
        for b in buses:
            b.shutdown()


def test_babble_frames_garbage_and_valid_looking() -> None:
    garbage = babble_frames(CODEC, "PlantTemps", "garbage", seed=1)
    g = [next(garbage) for _ in range(100)]
    assert all(m.arbitration_id == 0x100 and len(m.data) == 8 for m in g)
    assert len({bytes(m.data) for m in g}) == 100
    valid = babble_frames(CODEC, 0x100, "valid", seed=1)
    for _ in range(50):
        d = CODEC.decode_unchecked(next(valid))
        assert d.crc_ok and -100 <= d.signals["dT1"] <= 2000
    with pytest.raises(ValueError):
        next(babble_frames(CODEC, 0x7AB, "valid"))


# ----------------------------------------------------------------------------- virtual bus


class Tel:
    """A telemetry stand-in that keeps what is published."""

    def __init__(self) -> None:
        self.samples: list[tuple[str, float, dict[str, Any]]] = []
        self._lock = threading.Lock()

    def publish(self, stream: str, t: float, **fields: Any) -> None:
        with self._lock:
            self.samples.append((stream, t, fields))

    def events(self) -> list[tuple[float, dict[str, Any]]]:
        return [(t, f) for s, t, f in self.samples if s == "events" and "fault" in f]


@dataclass
class Rig:
    emu: Emulator
    ctl: Controller | None
    emu_summary: dict[str, Any]
    ctl_summary: dict[str, Any] | None
    emu_tel: Tel
    ctl_tel: Tel

    def trace(self) -> dict[str, np.ndarray]:
        assert self.emu.trace is not None
        tr = {k: np.asarray(v, dtype=float) for k, v in self.emu.trace.items()}
        tr["tf"] = tr["t"] - (self.emu.control_start or 0.0)
        return tr


def run_rig(faults: list[str], *, duration: float, rig=RIG, sc=SC, during: Any = None) -> Rig:
    """Emulator + controller threads on one virtual bus; the controller runs for
    ``duration`` s of control, then both stop.  ``during(bus, emu)`` runs in the test
    thread meanwhile (a test's own node on the bus)."""
    sc = sc.model_copy(update={"faults": parse_faults(faults)})
    channel = f"kiln-{uuid.uuid4().hex[:8]}"
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(3)]
    et, ct = Tel(), Tel()
    stop = StopFlag()
    emu = Emulator(
        scenario=sc,
        rig=rig,
        plant=build.true_plant(sc),
        bus=buses[0],
        codec=CODEC,
        telemetry=et,
        speed=SPEED,
        stop=stop,
        trace=True,
    )
    ctl = Controller(
        scenario=sc,
        rig=rig,
        bus=buses[1],
        codec=CODEC,
        telemetry=ct,
        speed=SPEED,
        duration=duration,
    )
    res: dict[str, Any] = {}

    def go(name: str, fn: Any) -> threading.Thread:
        def target() -> None:
            try:
                res[name] = fn()
            except BaseException as exc:
                res[name + "_error"] = exc

        th = threading.Thread(target=target, daemon=True)
        th.start()
        return th

    te, tc = go("emu", emu.run), go("ctl", ctl.run)
    try:
        if during is not None:
            during(buses[2], emu)
        tc.join(duration / SPEED + 60)
        assert not tc.is_alive(), "controller did not stop"
    finally:
        stop.set()
        ctl.stop.set()
        te.join(10)
        tc.join(10)
        for b in buses:
            b.shutdown()
    for k in ("emu_error", "ctl_error"):
        if k in res:
            raise res[k]
    return Rig(emu, ctl, res["emu"], res["ctl"], et, ct)


@pytest.fixture(scope="module")
def baseline() -> Rig:
    return run_rig([], duration=6.0)


def test_without_faults_the_hooks_are_off(baseline: Rig) -> None:
    assert baseline.emu._tx is baseline.emu.bus and not baseline.emu.faults
    assert baseline.ctl is not None and baseline.ctl._tx is baseline.ctl.bus
    assert "faults" not in baseline.emu_summary and "faults" not in (baseline.ctl_summary or {})
    assert baseline.emu_tel.events() == [] and baseline.ctl_tel.events() == []


def _window(tr: dict[str, np.ndarray], a: float, b: float) -> np.ndarray:
    return (tr["tf"] >= a + 0.02) & (tr["tf"] < b - 0.02)


def _events_ok(tel: Tel, kind: str, start: float, end: float) -> None:
    ev = [(t, f) for t, f in tel.events() if f["fault"] == kind]
    assert [f["phase"] for _, f in ev] == ["start", "end"], ev
    assert ev[0][1]["start_s"] == start and ev[0][1]["duration_s"] == end - start


def test_sensor_offset_changes_the_measurement_only_in_its_window() -> None:
    r = run_rig(["sensor_offset:1:1.5:offset_K=7,channel=2"], duration=4.0)
    tr = r.trace()
    on = _window(tr, 1.0, 2.5)
    off = ((tr["tf"] < 0.98) | (tr["tf"] > 2.52)) & (tr["tf"] >= 0)
    assert np.allclose(tr["m2"][on] - tr["x2"][on], 7.0, atol=1e-9)
    assert np.allclose(tr["m2"][off], tr["x2"][off]) and np.allclose(tr["m1"], tr["x1"])
    _events_ok(r.emu_tel, "sensor_offset", 1.0, 2.5)
    assert r.emu_summary["faults"]["injected"][0]["kind"] == "sensor_offset"


def test_sensor_out_of_range_is_flagged_and_the_controller_goes_safe() -> None:
    r = run_rig(["sensor_out_of_range:1:1"], duration=4.0)
    tr = r.trace()
    on = _window(tr, 1.0, 2.0)
    assert np.all(tr["m1"][on] == 2000.0)  # clamped to the DBC's range, flagged
    states = [
        (t, f)
        for s, t, f in r.ctl_tel.samples
        if s == "events" and "event" in f and f["event"].startswith("controller ")
    ]
    evs = [f["event"] for _, f in states]
    assert "controller SAFE (SENSOR_INVALID)" in evs, evs
    i = evs.index("controller SAFE (SENSOR_INVALID)")
    assert "controller RUNNING (NONE)" in evs[i:], evs  # back after the fault


def test_actuator_failed_delivers_zero_in_its_window() -> None:
    r = run_rig(["actuator_failed:1:1:channel=1"], duration=3.0)
    tr = r.trace()
    on = _window(tr, 1.0, 2.0)
    assert np.all(tr["w1"][on] == 0.0) and np.all(tr["w2"][on] > 10_000)
    after = tr["tf"] > 2.1
    assert np.all(tr["w1"][after] > 0)  # back, rising from 0 with its lag
    _events_ok(r.emu_tel, "actuator_failed", 1.0, 2.0)


def test_plant_faults_change_the_true_plant_and_restore_it() -> None:
    seen: list[tuple[float, float, float]] = []

    def watch(_bus: can.BusABC, emu: Emulator) -> None:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and len(seen) < 400:
            seen.append((time.monotonic(), emu.plant.c, emu.plant.kiln.S12))
            time.sleep(0.01)

    r = run_rig(
        ["plant_c_step:0.5:1:factor=1.5", "plant_door:1:1:S12_m2=9"], duration=3.0, during=watch
    )
    cs = {round(c, 3) for _, c, _ in seen}
    s12 = {s for _, _, s in seen}
    assert cs >= {SC.plant.c_real, round(1.5 * SC.plant.c_real, 3)}
    assert s12 >= {4.0, 9.0}
    assert r.emu.plant.c == SC.plant.c_real and r.emu.plant.kiln.S12 == 4.0
    assert abs(r.emu.plant.coeffs.C - 4.0 / (2 * 0.2)) < 1e-12
    kinds = [f["fault"] for _, f in r.emu_tel.events()]
    assert sorted(kinds) == ["plant_c_step", "plant_c_step", "plant_door", "plant_door"]


def test_controller_to_plant_corruption_is_rejected_and_never_applied() -> None:
    r = run_rig(["corrupt:1:0.5:target=controller,frames=HeatCmd"], duration=3.0)
    s = r.emu_summary
    assert s["rx_bad_crc"] >= 20, s
    assert r.ctl_summary is not None
    assert r.ctl_summary["faults"]["bus"]["corrupted"] == s["rx_bad_crc"]
    tr = r.trace()
    # 0.5 s without a valid command: inside the 1 s watchdog, so the plant holds the last
    # valid command; every applied value is one the controller sent in a valid frame.
    on = _window(tr, 1.0, 1.5)
    assert np.unique(tr["u1"][on]).size == 1
    assert s["watchdog_trips"] == 0
    _events_ok(r.ctl_tel, "corrupt", 1.0, 1.5)


def test_plant_to_controller_loss_sends_the_controller_safe_then_back() -> None:
    r = run_rig(["frame_loss:1:0.6:frames=PlantTemps"], duration=3.0)
    ev = [f["event"] for s, _, f in r.ctl_tel.samples if s == "events" and "event" in f]
    assert "controller SAFE (SENSOR_STALE)" in ev, ev
    assert "controller RUNNING (NONE)" in ev[ev.index("controller SAFE (SENSOR_STALE)") :], ev
    # Every PlantTemps of the window dropped: one per emulator tick that ran in it (a
    # loaded host skips ticks, so not always the 60 of 0.6 s at 100 Hz).
    tf = r.trace()["tf"]
    sent = int(np.count_nonzero((tf >= 1.0) & (tf < 1.6)))
    dropped = r.emu_summary["faults"]["bus"]["dropped"]
    assert sent >= 20 and sent - 1 <= dropped <= sent + 1, (sent, dropped)


def test_delay_and_duplicates_on_heatcmd() -> None:
    r = run_rig(
        [
            "duplicate:1:0.5:target=controller,frames=HeatCmd",
            "delay:2:0.5:target=controller,frames=HeatCmd,delay_s=0.05",
        ],
        duration=3.5,
    )
    s = r.emu_summary
    assert r.ctl_summary is not None
    bus = r.ctl_summary["faults"]["bus"]
    # Each window is 50 cycles of 100 Hz, less the share a loaded host skipped (CI: 38 of
    # them duplicated on a slow day); at least 80 % of those had their HeatCmd handled.
    ran = 50 * (1 - rigproc.skipped_share(r.ctl_summary))
    assert bus["duplicated"] >= 0.8 * ran and bus["delayed"] >= 0.8 * ran, (bus, ran)
    assert s["rx_bad_counter"] >= bus["duplicated"] - 2  # every copy rejected as repeated
    assert s["watchdog_trips"] == 0


# ----------------------------------------------------------------------------- interlock


def test_interlock_trips_on_a_hot_kiln_latches_and_is_reset_over_the_bus() -> None:
    """A sensor reading 40 K low on kiln 2 makes the controller heat it past a test rig's
    720 K interlock: heat off, latched after the fault is over, until a PlantCommand
    reset_interlock frame; then the plant runs the controller's commands again."""
    # A reset is taken 10 K below the threshold (the kiln cools while latched).
    em = RIG.emulator.model_copy(update={"interlock_dT_K": 720.0, "interlock_reset_margin_K": 10.0})
    rig = RIG.model_copy(update={"emulator": em})
    reset_at: list[float] = []

    def operator(bus: can.BusABC, emu: Emulator) -> None:
        enc = CODEC.encoder("PlantCommand")
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            cs = emu.control_start
            if cs is not None and emu._last_index * emu.step_s - cs >= 12.0:
                break
            time.sleep(0.01)
        reset_at.append(emu._last_index * emu.step_s - (emu.control_start or 0.0))
        bus.send(enc.encode(Command=1))

    r = run_rig(
        ["sensor_offset:0.5:6:offset_K=-40,channel=2"], rig=rig, duration=16.0, during=operator
    )
    tr = r.trace()
    s = r.emu_summary
    assert s["interlocks"] == 1, s
    lock = tr["mode"] == PlantMode.INTERLOCK
    first = int(np.flatnonzero(lock)[0])
    # Tripped as soon as a kiln passed the limit, not before.
    assert tr["x2"][first] > 720.0 and np.all(np.maximum(tr["x1"], tr["x2"])[:first] <= 720.0)
    # Heat off while latched, and latched past the end of the fault (6.5 s) until reset.
    assert np.all(tr["u1"][lock] == 0) and np.all(tr["u2"][lock] == 0)
    assert tr["tf"][lock].max() >= reset_at[0] - 0.1 > 6.5
    after = tr["tf"] > reset_at[0] + 0.2
    assert np.all(tr["mode"][after] == PlantMode.RUNNING)
    assert np.any(tr["u2"][after] > 0)
    # It cooled while latched: the peak is bounded by the heat already in the lag.
    print(
        f"\ninterlock at tf={tr['tf'][first]:.2f} s, peak dT2 {tr['x2'].max():.1f} K, "
        f"reset at tf={reset_at[0]:.2f} s"
    )


def test_random_bus_faults_never_crash_the_daemons() -> None:
    rng = random.Random(7)
    kinds = [
        "frame_loss:0.5:1:p=0.5",
        "corrupt:1:1:bytes=3,target=controller",
        "duplicate:1.5:1",
        "replay:2:1:age_s=0.2,target=controller",
        "delay:0.5:2:delay_s=0.02,jitter_s=0.05,target=controller",
    ]
    rng.shuffle(kinds)
    r = run_rig(kinds, duration=4.0)
    assert r.emu_summary["rx_other"] == 0 and r.ctl_summary is not None
    assert r.ctl_summary["rejects"].get("internal", 0) == 0


# ----------------------------------------------------------------------------- campaign parts


def test_campaign_fault_file_and_its_errors(tmp_path: Path) -> None:
    from hil.studies.campaign import DEFAULT_FAULTS, load_fault_file

    assert len(DEFAULT_FAULTS) == len(set(DEFAULT_FAULTS)) and all(
        parse_fault(f) for f in DEFAULT_FAULTS
    )
    assert {f.split(":")[0] for f in DEFAULT_FAULTS} == set(KINDS)  # every kind once or more
    p = tmp_path / "f.toml"
    p.write_text('[[faults]]\nkind = "sensor_stuck"\nstart_s = 5\nduration_s = 2\n')
    assert load_fault_file(p) == ["sensor_stuck:5:2:channel=both"]
    for text, key in (
        ('[[faults]]\nkind = "sensor_stuck"\nstart_s = "x"\nduration_s = 2\n', "faults.0.start_s"),
        ("[x]\n", "x"),
        ("", "faults"),
    ):
        p.write_text(text)
        with pytest.raises(ConfigError) as ei:
            load_fault_file(p)
        assert str(p) in str(ei.value) and f"key '{key}" in str(ei.value), str(ei.value)


def test_campaign_frame_fuzz_accounts_for_every_frame_and_applies_none() -> None:
    from hil.studies.campaign import fuzz_frames

    r = fuzz_frames(3000, seed=1)
    assert r["violations"] == [] and r["counted"] == 3000 and r["none_applied"]
    # Again at an armed plant: RUNNING throughout on a valid sender's commands, only
    # which it applied.
    a = r["armed"]
    assert a["counted"] == 3000 and a["armed_during"] and a["none_applied"], a
    assert a["valid_commands_sent"] > 0 and a["mode"] == "RUNNING"
    # Out-of-range frames are not in the list: in a random stream the E2E state machine
    # (hil.protocol.e2e_sm) rejects nearly every frame before its range check (their
    # exact counts: tests/host/test_emulator_virtual.py).
    assert all(
        r["by_kind"][k] > 0
        for k in (
            "rx_bad_crc",
            "rx_bad_counter",
            "rx_bad_length",
            "rx_unknown",
            "rx_ignored",
        )
    )


def test_campaign_config_fuzz_finds_no_traceback(tmp_path: Path) -> None:
    from hil.studies.campaign import fuzz_configs

    r = fuzz_configs(15, tmp=tmp_path)
    assert r["violations"] == [], r
    for s in r["files"].values():
        assert s["generated"] >= 10 and s["config_error_with_file_and_key"] >= 5
