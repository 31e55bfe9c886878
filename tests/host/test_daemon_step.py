"""Each daemon's ``step`` driven cycle by cycle on a fake clock, on python-can's virtual bus.

No thread, no sleep: the test sets the clock, sends the other side's frames, calls
``step(Tick(...))`` and reads what the daemon sent back and the events it wrote.
Both buses keep the sender's timestamp (0: none), so a frame's arrival is when the
daemon's listener drained it, on the fake clock.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from controller.daemon import Controller
from hil.analysis import build
from hil.config.schema import load_rig, load_scenario
from hil.protocol.codec import Codec
from hil.protocol.enums import CtrlState, FaultCode, PlantCommandCode, PlantMode, SensorStatus
from hil.runtime.events import EventLog, read_events
from hil.runtime.loop import Tick
from plant_emulator.daemon import Emulator
from plant_emulator.model.kiln import steady_state_input
from tests.support.stepping import FakeClock, virtual_pair

CODEC = Codec()
RIG = load_rig()
SC = load_scenario("paper-set2")
T = 1.0 / SC.design.rate_hz
STEP = RIG.emulator.step_s
SLEW_STEP = RIG.controller.takeover_slew_W_per_s * T
Q_W = 0.5  # the DBC's heat-flow resolution
CTL_FRAMES = ("HeatCmd", "CtrlStatus", "CtrlGains", "CtrlSliding")
PLANT_FRAMES = ("PlantTemps", "PlantStatus", "PlantClock", "PlantSession")


@pytest.fixture
def buses() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    with virtual_pair("step") as pair:
        yield pair


class Reader:
    """What the daemon sent, read off the test's side of the bus (E2E-checked)."""

    def __init__(self, bus: can.BusABC, frames: tuple[str, ...]) -> None:
        self.bus = bus
        self.decoder = CODEC.decoder(frames)

    def __call__(self) -> list[tuple[str, dict[str, Any]]]:
        out = []
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            d = self.decoder.decode(msg)
            out.append((d.name, d.signals))
        return out


# ----------------------------------------------------------------------------- controller


class FakePlant:
    """The test's plant: the frames a controller reads, with their own counters."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.enc = {
            n: CODEC.encoder(n) for n in ("PlantTemps", "PlantStatus", "PlantClock", "PlantSession")
        }

        self.sent = 0

    def send(self, name: str, **signals: Any) -> None:
        self.bus.send(self.enc[name].encode(**signals))
        self.sent += 1


def test_controller_step_by_step(tmp_path: Path, buses: tuple[can.BusABC, can.BusABC]) -> None:
    fc = FakeClock()
    ctl_bus, bus = buses
    events = EventLog(tmp_path / "controller.events.jsonl", source="controller")
    ctl = Controller(
        scenario=SC,
        rig=RIG,
        bus=ctl_bus,
        codec=CODEC,
        telemetry=None,
        speed=1.0,
        ready_file=tmp_path / "ready",
        events=events,
        clock=fc.clock(),
    )
    plant = FakePlant(bus)
    read = Reader(bus, CTL_FRAMES)
    hold = steady_state_input(build.true_plant(SC).coeffs, SC.initial.dT1, SC.initial.dT2)
    seen: list[tuple[int, str, dict[str, Any]]] = []
    k = 0

    def cycle(
        *, temps: bool = True, status: SensorStatus = SensorStatus.OK, clock: bool = True
    ) -> dict[str, Any]:
        """One controller cycle at 10 ms per cycle; the plant's frames just before it."""
        nonlocal k
        fc.now = 50.0 + k * T
        if temps:
            plant.send(
                "PlantTemps", SensorStatus=int(status), dT1=SC.initial.dT1, dT2=SC.initial.dT2
            )
        if clock and k % 10 == 0:
            plant.send("PlantClock", ClockFlags=0, SimTime=100.0 + k * T, RxRejected=0)
            plant.send("PlantSession", SessionFlags=0, ControlStart=0.0)
            # The plant runs once it has had the controller's commands for a while.
            mode = PlantMode.HOLDING if k < 20 else PlantMode.RUNNING
            plant.send("PlantStatus", PlantMode=int(mode), Tf1_act=hold[0], Tf2_act=hold[1])
        ctl.step(Tick(index=k, deadline=fc.now, wake=fc.now))
        out = read()
        seen.extend((k, n, s) for n, s in out)
        k += 1
        (cmd,) = [s for n, s in out if n == "HeatCmd"]
        return cmd

    # No temperatures: WAITING, zero heat; ready after the first cycle.
    cmd = cycle(temps=False, clock=False)
    assert (cmd["CtrlState"], cmd["Tf1_cmd"], cmd["Tf2_cmd"]) == (CtrlState.WAITING, 0, 0)
    assert (tmp_path / "ready").exists()
    # Temperatures but not the plant's clock: still WAITING.
    for _ in range(9):
        assert cycle(clock=False)["CtrlState"] == CtrlState.WAITING
    # The clock and session arrive from cycle 10 on, every 10th cycle; the E2E state
    # machine uses a frame once two more in sequence confirm the first (cycle 30): RUNNING
    # from then, starting from the delivered heat.
    for _ in range(20):
        assert cycle()["CtrlState"] == CtrlState.WAITING
    cmds = [cycle() for _ in range(40)]
    assert all(c["CtrlState"] == CtrlState.RUNNING for c in cmds)
    assert ctl.t0 == pytest.approx(100.0 + 30 * T)
    first = (cmds[0]["Tf1_cmd"], cmds[0]["Tf2_cmd"])
    assert all(abs(a - b) <= SLEW_STEP + Q_W for a, b in zip(first, hold, strict=True))
    for a, b in itertools.pairwise(cmds):
        assert abs(b["Tf1_cmd"] - a["Tf1_cmd"]) <= SLEW_STEP + Q_W
        assert abs(b["Tf2_cmd"] - a["Tf2_cmd"]) <= SLEW_STEP + Q_W
    # Status frames every status_period_s (10 cycles), from the modes' state.
    status = [(i, s) for i, n, s in seen if n == "CtrlStatus"]
    assert [i for i, _ in status] == list(range(0, 70, 10))
    assert status[0][1]["State"] == CtrlState.WAITING
    assert status[-1][1]["State"] == CtrlState.RUNNING
    assert status[-1][1]["Flags"] & 1  # FEASIBLE
    # Temperatures stop: SAFE once they are older than the stale timeout.
    stale_at = k
    while (c := cycle(temps=False))["CtrlState"] == CtrlState.RUNNING:
        assert k - stale_at < 100, "never went SAFE"
    assert (k - 1 - stale_at) * T == pytest.approx(RIG.controller.stale_timeout_s, abs=1.5 * T)
    assert c["Tf1_cmd"] == c["Tf2_cmd"] == 0
    for _ in range(10):
        assert cycle(temps=False)["CtrlState"] == CtrlState.SAFE
    assert [s["FaultCode"] for i, n, s in seen if n == "CtrlStatus"][-1] == FaultCode.SENSOR_STALE
    # Flagged invalid: SAFE (SENSOR_INVALID); then valid again: RUNNING.
    assert cycle(status=SensorStatus.OUT_OF_RANGE)["CtrlState"] == CtrlState.SAFE
    assert ctl.modes.fault is FaultCode.SENSOR_INVALID
    assert cycle()["CtrlState"] == CtrlState.RUNNING
    # An operator's set-points override the scenario's references, and are an event.
    sp = CODEC.encoder("SetPoints")
    bus.send(sp.encode(Override=1, dT1_ref=612.5, dT2_ref=701.25))
    assert cycle()["CtrlState"] == CtrlState.RUNNING
    bus.send(sp.encode(Override=0, dT1_ref=0.0, dT2_ref=0.0))
    cycle()
    # A clean stop says SAFE on the bus.
    ctl.final_safe()
    out = read()
    assert [n for n, _ in out] == ["HeatCmd", "CtrlStatus", "CtrlGains", "CtrlSliding"]
    assert out[0][1]["CtrlState"] == CtrlState.SAFE and out[1][1]["State"] == CtrlState.SAFE
    events.close()
    evs = read_events(tmp_path / "controller.events.jsonl", event="state")
    assert [(e["from"], e["to"], e["fault"]) for e in evs] == [
        ("WAITING", "RUNNING", "NONE"),
        ("RUNNING", "SAFE", "SENSOR_STALE"),
        ("SAFE", "SAFE", "SENSOR_INVALID"),
        ("SAFE", "RUNNING", "NONE"),
    ]
    assert all(e["source"] == "controller" for e in evs)
    ov = read_events(tmp_path / "controller.events.jsonl", event="override")
    assert (ov[0]["on"], ov[0]["dT1_ref"], ov[0]["dT2_ref"]) == (True, 612.5, 701.25)
    assert [e["on"] for e in ov] == [True, False]
    assert evs[0]["t"] == pytest.approx(100.0 + 30 * T)  # on the plant's clock
    s = ctl.summary()
    # One takeover: the stale episode was shorter than the plant's watchdog.
    assert s["state"] == "SAFE" and s["takeovers"] == 1 and s["t0"] == ctl.t0
    # + the two SetPoints; the first two frames of each plant frame are not used (the E2E
    # state machine's start-up), and not rejects either
    assert s["rx_ok"] == plant.sent - 8 + 2 and s["rx_rejected"] == 0
    assert {n: e["state"] for n, e in s["e2e"].items()} == dict.fromkeys(
        ("PlantTemps", "PlantStatus", "PlantClock", "PlantSession"), "VALID"
    )
    # HeatCmd every cycle, the three status frames every 10th, four at the stop.
    assert s["tx_frames"] == k + 3 * len(range(0, k, 10)) + 4 and s["tx_errors"] == 0


def test_an_exception_in_a_cycle_still_ends_with_the_safe_frame(
    buses: tuple[can.BusABC, can.BusABC],
) -> None:
    """A bug in the controller's cycle ends the daemon, but its last word on the bus is
    SAFE with zero heat (the plant does not have to wait for its watchdog)."""
    from hil.config.schema import RealtimeSection

    # No real-time settings for the test process itself.
    rig = RIG.model_copy(
        update={"realtime": RealtimeSection(sched_fifo_priority=0, timer_slack_ns=None,
                                            gc_freeze=False)}
    )  # fmt: skip
    ctl_bus, bus = buses
    ctl = Controller(scenario=SC, rig=rig, bus=ctl_bus, codec=CODEC, telemetry=None, speed=1.0)

    def broken(tick: Tick) -> None:
        raise RuntimeError("a bug in the cycle")

    ctl.step = broken  # type: ignore[method-assign]
    with pytest.raises(RuntimeError, match="a bug in the cycle"):
        ctl.run()
    out = Reader(bus, CTL_FRAMES)()
    assert [n for n, _ in out] == ["HeatCmd", "CtrlStatus", "CtrlGains", "CtrlSliding"]
    heat = out[0][1]
    assert (heat["CtrlState"], heat["Tf1_cmd"], heat["Tf2_cmd"]) == (CtrlState.SAFE, 0, 0)
    assert out[1][1]["State"] == CtrlState.SAFE


# ----------------------------------------------------------------------------- emulator


class Commander:
    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.heat = CODEC.encoder("HeatCmd")
        self.op = CODEC.encoder("PlantCommand")

    def send(self, u: tuple[float, float], state: CtrlState = CtrlState.RUNNING) -> None:
        self.bus.send(self.heat.encode(CtrlState=int(state), Tf1_cmd=u[0], Tf2_cmd=u[1]))

    def command(self, code: PlantCommandCode) -> None:
        self.bus.send(self.op.encode(Command=int(code)))


def emulator(tmp_path: Path, bus: can.BusABC, fc: FakeClock, rig: Any = RIG) -> Emulator:
    events = EventLog(tmp_path / "emulator.events.jsonl", source="emulator")
    return Emulator(
        scenario=SC,
        rig=rig,
        plant=build.true_plant(SC),
        bus=bus,
        codec=CODEC,
        telemetry=None,
        speed=1.0,
        ready_file=tmp_path / "ready",
        trace=True,
        events=events,
        clock=fc.clock(),
    )


def test_emulator_step_by_step(tmp_path: Path, buses: tuple[can.BusABC, can.BusABC]) -> None:
    fc = FakeClock()
    emu_bus, bus = buses
    emu = emulator(tmp_path, emu_bus, fc)
    cmd = Commander(bus)
    start = emu.sim_clock.start
    read = Reader(bus, PLANT_FRAMES)
    frames: list[tuple[int, str, dict[str, Any]]] = []

    def tick(k: int) -> None:
        fc.now = start + k * STEP  # speed 1: tick k at sim time k * step
        emu.step(Tick(index=k, deadline=fc.now, wake=fc.now))
        frames.extend((k, n, s) for n, s in read())

    u = (120_000.0, 40_000.0)
    for k in range(170):
        if 10 <= k <= 50:
            cmd.send(u)  # arrives before tick k: t_rx = k * step
        tick(k)
    assert (tmp_path / "ready").exists()
    assert float((tmp_path / "ready").read_text()) == pytest.approx(1.7e9 + start)
    tr = {k: list(v) for k, v in emu.trace.items()}  # type: ignore[union-attr]
    mode = tr["mode"]
    # The first two commands (ticks 10, 11) confirm the sequence (the E2E state machine's
    # start-up); the third is the first applied.
    assert set(mode[:12]) == {PlantMode.HOLDING}
    assert emu.control_start == pytest.approx(12 * STEP)
    assert (tr["u1"][12], tr["u2"][12]) == u
    # Last command at t = 0.5 s: the watchdog trips at the first tick more than 1 s later.
    trip = mode.index(PlantMode.WATCHDOG_TRIPPED)
    assert trip == 151 and set(mode[12:trip]) == {PlantMode.RUNNING}
    assert tr["u1"][trip:] == [0.0] * (170 - trip)
    # Frames at their DBC cycle times: temperatures every tick, the rest every 10th.
    by_name: dict[str, list[int]] = {}
    for k, n, _ in frames:
        by_name.setdefault(n, []).append(k)
    assert by_name["PlantTemps"] == list(range(170))
    for n in ("PlantStatus", "PlantClock", "PlantSession"):
        assert by_name[n] == list(range(0, 170, 10)), n
    sess = [s for _, n, s in frames if n == "PlantSession"]
    assert sess[0]["SessionFlags"] == 0 and sess[-1]["SessionFlags"] == 1
    assert sess[-1]["ControlStart"] == pytest.approx(0.12)
    status = [(k, s) for k, n, s in frames if n == "PlantStatus"]
    assert status[-1][1]["PlantMode"] == PlantMode.WATCHDOG_TRIPPED
    temps = [s for _, n, s in frames if n == "PlantTemps"]
    assert all(s["SensorStatus"] == SensorStatus.OK for s in temps)
    # Events: the mode changes and the trip, with how long the plant went without a command.
    emu.node.events.close()  # type: ignore[union-attr]
    f = tmp_path / "emulator.events.jsonl"
    assert [(e["from"], e["to"]) for e in read_events(f, event="mode")] == [
        ("HOLDING", "RUNNING"),
        ("RUNNING", "WATCHDOG_TRIPPED"),
    ]
    (trip_ev,) = read_events(f, event="watchdog_trip")
    assert trip_ev["t"] == pytest.approx(1.51) and trip_ev["silent_s"] == pytest.approx(1.01)
    from hil.studies.rundir import watchdog_trips

    assert watchdog_trips(tmp_path) == [(pytest.approx(1.51), pytest.approx(1.01))]
    s = emu.summary()
    assert s["watchdog_trips"] == 1 and s["mode"] == "WATCHDOG_TRIPPED"
    assert s["rx_ok"] == 41 - 2 and s["rx_ignored"] == 2 and s["tx_frames"] == len(frames)


def test_emulator_interlock_and_its_reset_over_the_bus(
    tmp_path: Path, buses: tuple[can.BusABC, can.BusABC]
) -> None:
    rig = RIG.model_copy(
        update={"emulator": RIG.emulator.model_copy(update={"interlock_dT_K": 600.0})}
    )  # below the initial dT2 = 700 K
    fc = FakeClock()
    emu_bus, bus = buses
    emu = emulator(tmp_path, emu_bus, fc, rig=rig)
    cmd = Commander(bus)
    for k in range(5):
        if k == 3:
            cmd.command(PlantCommandCode.RESET_INTERLOCK)  # still too hot: refused
        fc.now = emu.sim_clock.start + k * STEP
        emu.step(Tick(index=k, deadline=fc.now, wake=fc.now))
    assert emu.safety.mode is PlantMode.INTERLOCK and emu.safety.interlocks == 1
    s = emu.summary()
    assert s["applied"] == [0.0, 0.0] and s["interlock_resets_refused"] == 1
    emu.node.events.close()  # type: ignore[union-attr]
    f = tmp_path / "emulator.events.jsonl"
    assert [(e["t"], e["from"], e["to"], e["reason"]) for e in read_events(f, event="mode")] == [
        (0.0, "HOLDING", "INTERLOCK", "over-temperature"),
    ]
    (refused,) = read_events(f, event="interlock_reset_refused")
    assert refused["t"] == pytest.approx(0.03) and "not below 550 K" in refused["reason"]
    ev = read_events(f, event="interlock")
    assert len(ev) == 1 and ev[0]["dT2"] == pytest.approx(SC.initial.dT2)
