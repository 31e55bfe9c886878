"""A replay of every age from 1 to 32 cycles at each daemon's receive side, driven through
``step(tick)`` on a fake clock over python-can's virtual bus.

Each genuine frame carries a value of its own (the command or temperature grows by a
step per cycle), and from cycle ``ONSET`` to ``END`` it is followed at once by the
frame sent ``age`` cycles before it, byte for byte (what the ``replay`` fault sends).
The frames carry arrival times, as on SocketCAN (the kernel's receive timestamps).
Whatever a daemon used each cycle must be that cycle's genuine frame: never an old one,
and none missed.
"""

from __future__ import annotations

import copy
import itertools
from collections.abc import Iterator

import can
import pytest

from controller.daemon import Controller
from hil.analysis import build
from hil.config.schema import load_rig, load_scenario
from hil.protocol.codec import Codec
from hil.protocol.enums import CtrlState, PlantMode
from hil.runtime.loop import Tick
from plant_emulator.daemon import Emulator
from tests.support.stepping import FakeClock, virtual_pair

CODEC = Codec()
RIG = load_rig()
SC = load_scenario("paper-set2")
STEP = RIG.emulator.step_s
T = 1.0 / SC.design.rate_hz
ONSET, END, CYCLES = 40, 100, 130
WALL0 = 1.7e9  # the fake wall clock's offset from the fake monotonic one
AGES = range(1, 33)


@pytest.fixture
def buses() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    with virtual_pair("replay") as pair:
        yield pair


class Replayer:
    """Sends one frame's genuine stream with arrival times, and replays of age ``age``."""

    def __init__(self, bus: can.BusABC, frame: str, age: int, *, timed: bool = True) -> None:
        self.bus, self.age, self.timed = bus, age, timed
        self.enc = CODEC.encoder(frame)
        self.sent: list[can.Message] = []
        self.replayed = 0

    def send(self, i: int, wall: float, **signals: float) -> None:
        msg = self.enc.encode(**signals)
        msg.timestamp = wall if self.timed else 0.0
        self.bus.send(msg)
        self.sent.append(msg)
        if ONSET <= i < END and i >= self.age:
            old = copy.copy(self.sent[i - self.age])
            old.timestamp = wall + 1e-5 if self.timed else 0.0
            self.bus.send(old)
            self.replayed += 1


def emulator_run(
    buses: tuple[can.BusABC, can.BusABC], age: int, *, timed: bool = True
) -> tuple[list[float], Emulator, Replayer]:
    """The emulator's applied heat u1 at each tick, under HeatCmd replays of ``age``."""
    fc = FakeClock(epoch=WALL0)
    emu_bus, bus = buses
    emu = Emulator(
        scenario=SC,
        rig=RIG,
        plant=build.true_plant(SC),
        bus=emu_bus,
        codec=CODEC,
        telemetry=None,
        speed=1.0,
        trace=True,
        clock=fc.clock(),
    )
    ctl = Replayer(bus, "HeatCmd", age, timed=timed)
    start = emu.sim_clock.start
    for i in range(CYCLES):
        fc.now = start + i * STEP
        # the controller's command i, 2 ms before tick i
        ctl.send(i, WALL0 + fc.now - 0.002, CtrlState=int(CtrlState.RUNNING),
                 Tf1_cmd=1000.0 + 100.0 * i, Tf2_cmd=0.0)  # fmt: skip
        emu.step(Tick(index=i, deadline=fc.now, wake=fc.now))
    assert emu.trace is not None
    return [float(u) for u in dict(emu.trace.items())["u1"]], emu, ctl


@pytest.mark.parametrize("age", AGES)
def test_the_plant_applies_every_genuine_command_and_no_replayed_one(
    buses: tuple[can.BusABC, can.BusABC], age: int
) -> None:
    u1, emu, ctl = emulator_run(buses, age)
    hold = emu.safety.hold[0]
    # ticks 0, 1: the first two commands confirm the sequence (E2E start-up): holding
    assert u1[:2] == [hold, hold]
    assert u1[2:] == [1000.0 + 100.0 * i for i in range(2, CYCLES)]
    e2e = emu.summary()["e2e"]["HeatCmd"]  # type: ignore[index]
    assert e2e["n_early"] == ctl.replayed > 0 and e2e["state"] == "VALID"
    assert emu.safety.mode is PlantMode.RUNNING


@pytest.mark.parametrize("age", [13, 14, 20])
def test_without_arrival_times_the_4_bit_counter_aliases_once(
    buses: tuple[can.BusABC, can.BusABC], age: int
) -> None:
    """The honest limit (no receive timestamps): at ages 13 and 14 the first replayed
    command is applied for one tick; at any other age none.  While the replay goes on
    no command is taken at all (the plant holds the last one, its watchdog runs)."""
    u1, emu, _ = emulator_run(buses, age, timed=False)
    applied = u1[2:]
    stale = [b for a, b in itertools.pairwise(applied) if b < a]
    assert stale == ([1000.0 + 100.0 * (ONSET - age)] if age % 15 in (13, 14) else [])
    last_genuine = 1000.0 + 100.0 * ONSET
    during = u1[ONSET + 2 : END]
    assert set(during) <= {last_genuine, *stale}
    assert u1[-1] == 1000.0 + 100.0 * (CYCLES - 1)  # the genuine stream is taken again
    assert emu.summary()["e2e"]["HeatCmd"]["invalid_episodes"] == 1  # type: ignore[index]


@pytest.mark.parametrize("age", AGES)
def test_the_controller_uses_every_genuine_temperature_and_no_replayed_one(
    buses: tuple[can.BusABC, can.BusABC], age: int
) -> None:
    fc = FakeClock(epoch=WALL0)
    ctl_bus, bus = buses
    ctl = Controller(
        scenario=SC, rig=RIG, bus=ctl_bus, codec=CODEC, telemetry=None, speed=1.0,
        clock=fc.clock(),
    )  # fmt: skip
    plant = Replayer(bus, "PlantTemps", age)
    slow = {n: CODEC.encoder(n) for n in ("PlantClock", "PlantSession", "PlantStatus")}
    used: list[float] = []
    states: list[CtrlState] = []
    for i in range(CYCLES):
        fc.now = 50.0 + i * T
        wall = WALL0 + fc.now - 0.0003  # the controller wakes 0.3 ms after the frame
        plant.send(i, wall, SensorStatus=0, dT1=500.0 + 0.01 * i, dT2=700.0)
        if i % 10 == 0:
            for msg in (
                slow["PlantClock"].encode(ClockFlags=0, SimTime=100.0 + i * T, RxRejected=0),
                slow["PlantSession"].encode(SessionFlags=0, ControlStart=0.0),
                slow["PlantStatus"].encode(PlantMode=1, Tf1_act=76000.0, Tf2_act=51500.0),
            ):
                msg.timestamp = wall
                bus.send(msg)
        ctl.step(Tick(index=i, deadline=fc.now, wake=fc.now))
        rec = ctl.node.get("PlantTemps")
        used.append(float("nan") if rec is None else float(rec.frame.signals["dT1"]))
        states.append(ctl.state)
        while bus.recv(timeout=0.0) is not None:  # what the controller sent
            pass
    assert used[2:] == pytest.approx([500.0 + 0.01 * i for i in range(2, CYCLES)], abs=1e-6)
    # RUNNING once the plant's clock is confirmed (its third frame, cycle 20), throughout
    assert set(states[20:]) == {CtrlState.RUNNING}
    e2e = ctl.summary()["e2e"]["PlantTemps"]  # type: ignore[index]
    assert e2e["n_early"] == plant.replayed > 0 and e2e["state"] == "VALID"
