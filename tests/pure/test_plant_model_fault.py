"""The heat sources' FAULT mode: a plant model that failed (a plant FMU's step) turns the
heat off, latched, whatever commands, resets or temperatures follow."""

from __future__ import annotations

from hil.protocol.enums import CtrlState, PlantCommandCode, PlantMode
from plant_emulator.safety import Command, PlantSafety

HOLD = (76_000.0, 51_500.0)
X = (500.0, 700.0)


def cmd(seq: int, t: float) -> Command:
    return Command(u1=90e3, u2=40e3, ctrl_state=CtrlState.RUNNING, t_rx=t, seq=seq)


def test_a_failed_model_latches_fault_with_the_heat_off() -> None:
    s = PlantSafety(hold=HOLD, watchdog_timeout=1.0, interlock_dT=1200.0, heat_min=(0.0, 0.0))
    assert s.update(0.0, cmd(1, 0.0), X).u == (90e3, 40e3)
    a = s.update(0.01, cmd(2, 0.01), X, failed="plant.fmu: step at t = 0.000 s failed")
    assert a.mode is PlantMode.FAULT and a.u == (0.0, 0.0)
    ((tr),) = a.transitions
    assert (tr.old, tr.new) == (PlantMode.RUNNING, PlantMode.FAULT)
    assert tr.reason == "plant model failed: plant.fmu: step at t = 0.000 s failed"
    # Latched: new commands, an interlock reset, a hot kiln and no command at all change
    # nothing, and the transition is reported once.
    for k, (c, op, x) in enumerate(
        [
            (cmd(3, 0.02), PlantCommandCode.NONE, X),
            (cmd(4, 0.03), PlantCommandCode.RESET_INTERLOCK, X),
            (None, PlantCommandCode.RESET_WATCHDOG, (1300.0, 700.0)),
            (None, PlantCommandCode.NONE, X),
        ]
    ):
        a = s.update(0.02 + 0.01 * k + 2.0 * (c is None), c, x, op, failed="still failed")
        assert a.mode is PlantMode.FAULT and a.u == (0.0, 0.0) and a.transitions == ()
    assert s.interlocks == 0 and s.trips == 0


def test_a_model_failing_before_any_command_leaves_the_hold() -> None:
    s = PlantSafety(hold=HOLD, watchdog_timeout=1.0, interlock_dT=1200.0)
    a = s.update(0.0, None, X, failed="x")
    assert (a.mode, a.u) == (PlantMode.FAULT, (0.0, 0.0))
    assert s.update(0.5, cmd(1, 0.5), X).mode is PlantMode.FAULT and s.control_start is None
