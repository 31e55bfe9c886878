"""The heat sources' local logic (hold, watchdog, interlock, rating) as a pure state machine."""

from __future__ import annotations

from hil.protocol.enums import CtrlState, PlantCommandCode, PlantMode
from plant_emulator.safety import Command, PlantSafety, Transition

HOLD = (76_000.0, 51_500.0)
X = (500.0, 700.0)


def safety(**kw: object) -> PlantSafety:
    return PlantSafety(hold=HOLD, watchdog_timeout=1.0, interlock_dT=1200.0, **kw)  # type: ignore[arg-type]


def cmd(
    seq: int, t: float, u: tuple[float, float] = (100.0, 200.0), state: int = CtrlState.RUNNING
) -> Command:
    return Command(u1=u[0], u2=u[1], ctrl_state=state, t_rx=t, seq=seq)


def modes(trs: tuple[Transition, ...]) -> list[tuple[PlantMode, PlantMode, str]]:
    return [(tr.old, tr.new, tr.reason) for tr in trs]


def test_holds_until_a_running_controller_commands() -> None:
    s = safety()
    a = s.update(0.0, None, X)
    assert a.u == HOLD and a.mode is PlantMode.HOLDING and a.transitions == ()
    # controllers that are not RUNNING do not release the local hold
    for k, state in enumerate((CtrlState.WAITING, CtrlState.SAFE, CtrlState.FAULT), start=1):
        a = s.update(0.1 * k, cmd(k, 0.1 * k, (0.0, 0.0), state=state), X)
        assert a.u == HOLD and a.transitions == ()
    assert not s.armed and s.mode is PlantMode.HOLDING and s.control_start is None
    a = s.update(0.5, cmd(4, 0.5), X)
    assert a.u == (100.0, 200.0)
    assert s.armed and s.mode is PlantMode.RUNNING and s.control_start == 0.5
    assert modes(a.transitions) == [
        (PlantMode.HOLDING, PlantMode.RUNNING, "first command from a running controller")
    ]
    s.update(0.6, cmd(5, 0.6), X)
    assert s.control_start == 0.5  # the first one only


def test_watchdog_trips_after_the_timeout_and_clears_on_valid_commands() -> None:
    s = safety()
    s.update(0.0, cmd(1, 0.0), X)
    assert s.update(0.99, cmd(1, 0.0), X).u == (100.0, 200.0)  # same frame: no news
    a = s.update(1.01, cmd(1, 0.0), X)
    assert a.u == (0.0, 0.0)
    assert s.mode is PlantMode.WATCHDOG_TRIPPED and s.trips == 1
    (tr,) = a.transitions
    assert (tr.old, tr.new, tr.reason, tr.t) == (
        PlantMode.RUNNING,
        PlantMode.WATCHDOG_TRIPPED,
        "watchdog",
        1.01,
    )
    assert tr.silent_s == 1.01  # s since the last valid command's arrival
    assert s.update(1.2, cmd(1, 0.0), X).transitions == ()  # tripped once, stays so
    a = s.update(1.5, cmd(2, 1.5, (5.0, 6.0)), X)
    assert a.u == (5.0, 6.0) and s.mode is PlantMode.RUNNING and s.trips == 1
    assert modes(a.transitions) == [
        (PlantMode.WATCHDOG_TRIPPED, PlantMode.RUNNING, "valid commands again")
    ]


def test_watchdog_not_armed_before_the_first_running_command() -> None:
    s = safety()
    for k in range(50):
        assert s.update(k * 0.5, None, X).u == HOLD
    assert s.trips == 0 and s.mode is PlantMode.HOLDING


def test_interlock_latches_whatever_the_commands_say_until_reset() -> None:
    s = safety()
    s.update(0.0, cmd(1, 0.0), X)
    a = s.update(0.1, cmd(2, 0.1), (1200.5, 700.0))
    assert a.u == (0.0, 0.0)
    assert s.mode is PlantMode.INTERLOCK and s.interlocks == 1
    (tr,) = a.transitions
    assert (tr.old, tr.new, tr.dT) == (PlantMode.RUNNING, PlantMode.INTERLOCK, (1200.5, 700.0))
    # cooled down and commanded: still latched; a reset_watchdog does not clear it
    assert s.update(0.2, cmd(3, 0.2), X).u == (0.0, 0.0)
    assert s.update(0.25, cmd(4, 0.25), X, PlantCommandCode.RESET_WATCHDOG).u == (0.0, 0.0)
    # no watchdog trip while latched, however long
    assert s.update(5.0, None, X).mode is PlantMode.INTERLOCK and s.trips == 0
    # no live controller (its last command is 4.85 s old): the reset is refused
    a = s.update(5.1, cmd(4, 0.25), X, PlantCommandCode.RESET_INTERLOCK)
    assert a.transitions == () and a.mode is PlantMode.INTERLOCK and a.u == (0.0, 0.0)
    assert a.refused is not None and "4.850 s old" in a.refused and s.resets_refused == 1
    # a live running controller: taken, but the command from before the reset heats nothing
    a = s.update(5.2, cmd(5, 5.19, (300.0, 400.0)), X, PlantCommandCode.RESET_INTERLOCK)
    assert modes(a.transitions) == [(PlantMode.INTERLOCK, PlantMode.RUNNING, "interlock reset")]
    assert a.refused is None and a.u == (0.0, 0.0) and s.mode is PlantMode.RUNNING
    assert s.update(5.21, cmd(5, 5.19, (300.0, 400.0)), X).u == (0.0, 0.0)  # the same frame
    assert s.update(5.22, cmd(6, 5.215, (310.0, 410.0)), X).u == (310.0, 410.0)  # a new one
    # the reset gave a fresh watchdog window
    assert s.update(6.2, None, X).mode is PlantMode.RUNNING
    assert s.update(6.3, None, X).mode is PlantMode.WATCHDOG_TRIPPED


def test_interlock_reset_needs_the_margin_below_the_threshold() -> None:
    s = safety(reset_margin=50.0)
    s.update(0.0, cmd(1, 0.0), X)
    s.update(0.1, cmd(2, 0.1), (1200.5, 700.0))
    assert s.mode is PlantMode.INTERLOCK
    # below the threshold, but not by the margin: refused, latched, no second trip
    a = s.update(0.2, cmd(3, 0.2), (1160.0, 700.0), PlantCommandCode.RESET_INTERLOCK)
    assert a.mode is PlantMode.INTERLOCK and a.u == (0.0, 0.0) and s.interlocks == 1
    assert a.refused is not None and "not below 1150 K" in a.refused
    a = s.update(0.3, cmd(4, 0.3), (1149.0, 700.0), PlantCommandCode.RESET_INTERLOCK)
    assert a.mode is PlantMode.RUNNING and a.refused is None and s.resets_refused == 1


def test_interlock_reset_needs_a_running_controller() -> None:
    s = safety()
    s.update(0.0, cmd(1, 0.0), X)
    s.update(0.1, cmd(2, 0.1), (1300.0, 700.0))
    for k, state in enumerate((CtrlState.WAITING, CtrlState.SAFE, CtrlState.FAULT), start=3):
        t = 0.1 * k
        a = s.update(t, cmd(k, t, state=state), X, PlantCommandCode.RESET_INTERLOCK)
        assert a.mode is PlantMode.INTERLOCK
        assert a.refused == "no command from a running controller"
    assert s.resets_refused == 3


def test_only_a_running_controllers_frames_heat() -> None:
    """A frame that says SAFE, FAULT or WAITING heats nothing, whatever heat it carries."""
    s = safety()
    assert s.update(0.0, cmd(1, 0.0), X).u == (100.0, 200.0)
    for k, state in enumerate((CtrlState.SAFE, CtrlState.FAULT, CtrlState.WAITING), start=2):
        t = 0.01 * k
        a = s.update(t, cmd(k, t, (400_000.0, 400_000.0), state=state), X)
        assert a.u == (0.0, 0.0) and a.mode is PlantMode.RUNNING
    assert s.update(0.05, cmd(5, 0.05, (1.0, 2.0)), X).u == (1.0, 2.0)


def test_interlock_reset_before_any_controller_is_refused() -> None:
    s = safety()
    s.update(0.0, None, (1300.0, 700.0))
    assert s.mode is PlantMode.INTERLOCK and s.update(0.1, None, X).u == (0.0, 0.0)
    a = s.update(0.2, None, X, PlantCommandCode.RESET_INTERLOCK)
    assert a.mode is PlantMode.INTERLOCK and a.u == (0.0, 0.0)
    assert a.refused == "no command from a running controller"
    # still too hot: refused for that, latched once
    a = s.update(0.3, None, (1300.0, 700.0), PlantCommandCode.RESET_INTERLOCK)
    assert a.mode is PlantMode.INTERLOCK and s.interlocks == 1
    assert a.refused is not None and "not below" in a.refused


def test_reset_interlock_outside_an_interlock_does_nothing() -> None:
    s = safety()
    s.update(0.0, cmd(1, 0.0), X)
    a = s.update(0.5, cmd(1, 0.0), X, PlantCommandCode.RESET_INTERLOCK)
    assert a.transitions == () and a.mode is PlantMode.RUNNING
    # and does not feed the watchdog either
    assert s.update(1.05, cmd(1, 0.0), X).mode is PlantMode.WATCHDOG_TRIPPED


def test_the_heat_sources_rating_clamps_what_is_applied_and_counts() -> None:
    s = safety(heat_min=(0.0, 0.0), heat_max=(150_000.0, 60_000.0))
    a = s.update(0.0, cmd(1, 0.0, (200_000.0, -5.0)), X)
    assert a.u == (150_000.0, 0.0) and a.requested == (200_000.0, -5.0) and a.clamped
    assert s.cmd_clamped == 1
    a = s.update(0.01, cmd(2, 0.01, (100.0, 200.0)), X)
    assert a.u == a.requested == (100.0, 200.0) and not a.clamped and s.cmd_clamped == 1
