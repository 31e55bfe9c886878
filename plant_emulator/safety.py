"""The heat sources' local logic, as a real one has it (pure: no I/O, no logging).

Modes (the DBC's PlantMode table):

- HOLDING: local control before any controller: hold the heat that keeps the
  initial operating point, so the daemons can start in either order;
- RUNNING: apply the newest valid command if its sender says RUNNING (a frame that
  says WAITING, SAFE or FAULT heats nothing, whatever heat it carries); the watchdog
  is armed by the first valid command sent by a *running* controller (that tick is
  the plant's ``control_start``);
- WATCHDOG_TRIPPED: no valid command for ``watchdog_timeout`` → both heat
  sources to 0; any valid command resumes RUNNING;
- INTERLOCK: a kiln above ``interlock_dT`` → heat off, latched until reset
  (a PlantCommand reset_interlock frame, or a restart), whatever the commands say.
  A reset is taken only with both kilns ``reset_margin`` K below the threshold and a
  running controller's command at most ``reset_live_s`` old; after it, only a command
  received later heats (never the one from before the trip).  A reset refused says
  why (:attr:`Applied.refused`) and the interlock stays latched;
- FAULT: the plant model failed (a plant FMU's step returned an error) → heat off,
  latched until a restart.

Whatever the mode gives is then kept within the heat sources' rating
(``heat_min``/``heat_max``).  :meth:`PlantSafety.update` returns the heat to apply
and every mode change (:class:`Transition`, with why) for the daemon to log and emit.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hil.protocol.enums import CtrlState, PlantCommandCode, PlantMode

__all__ = ["Applied", "Command", "PlantMode", "PlantSafety", "Transition"]


@dataclass(frozen=True, slots=True)
class Command:
    """A valid heat command and the simulated time it was received."""

    u1: float
    u2: float
    ctrl_state: int  # CtrlState of the sender
    t_rx: float
    seq: int  # increases with every valid command received


@dataclass(frozen=True, slots=True)
class Transition:
    """A change of mode at time ``t`` and why."""

    t: float
    old: PlantMode
    new: PlantMode
    reason: str
    silent_s: float | None = None  # a watchdog trip: s without a valid command
    dT: tuple[float, float] | None = None  # an interlock: the temperatures that tripped it


@dataclass(frozen=True, slots=True)
class Applied:
    """One tick's outcome."""

    u: tuple[float, float]  # the heat to apply from now on, within the rating
    requested: tuple[float, float]  # what the mode gave, before the rating's clamp
    mode: PlantMode
    transitions: tuple[Transition, ...] = field(default=())
    refused: str | None = None  # an interlock reset refused this tick, and why

    @property
    def clamped(self) -> bool:
        return self.u != self.requested


class PlantSafety:
    def __init__(
        self,
        *,
        hold: tuple[float, float],
        watchdog_timeout: float,
        interlock_dT: float,
        heat_min: tuple[float, float] = (float("-inf"), float("-inf")),
        heat_max: tuple[float, float] = (float("inf"), float("inf")),
        reset_margin: float = 50.0,
        reset_live_s: float = 0.1,
    ) -> None:
        self.hold = hold
        self.watchdog_timeout = watchdog_timeout
        self.interlock_dT = interlock_dT
        self.reset_margin = reset_margin  # K below interlock_dT for a reset to be taken
        self.reset_live_s = reset_live_s  # a running controller's command at most this old
        self.resets_refused = 0
        self.heat_min, self.heat_max = heat_min, heat_max
        self.mode = PlantMode.HOLDING
        self.armed = False
        self.control_start: float | None = None  # t of the first running command
        self.trips = 0
        self.interlocks = 0
        self.cmd_clamped = 0  # ticks whose heat was clamped to the rating
        self._last_seq = -1
        self._last_valid = float("-inf")
        self._cmd: Command | None = None
        self._tr: list[Transition] = []

    def update(
        self,
        t: float,
        cmd: Command | None,
        x: tuple[float, float],
        operator: PlantCommandCode = PlantCommandCode.NONE,
        failed: str | None = None,
    ) -> Applied:
        """The heat to apply from time t on, given the newest valid command, ΔT, a
        new operator command (PlantCommand) if one arrived since the last tick, and
        why the plant model failed if it did."""
        self._tr = []
        if failed is not None and self.mode is not PlantMode.FAULT:
            self._go(t, PlantMode.FAULT, f"plant model failed: {failed}")
        if cmd is not None and cmd.seq != self._last_seq:
            self._last_seq = cmd.seq
            self._last_valid = cmd.t_rx
            self._cmd = cmd
            if (
                not self.armed
                and cmd.ctrl_state == CtrlState.RUNNING
                and self.mode is not PlantMode.FAULT
            ):
                self.armed = True
                if self.mode is PlantMode.HOLDING:
                    self._go(t, PlantMode.RUNNING, "first command from a running controller")
            if self.mode is PlantMode.WATCHDOG_TRIPPED:
                self._go(t, PlantMode.RUNNING, "valid commands again")
        refused = None
        if operator is PlantCommandCode.RESET_INTERLOCK and self.mode is PlantMode.INTERLOCK:
            refused = self._reset(t, cmd, x)
        if self.mode not in (PlantMode.INTERLOCK, PlantMode.FAULT) and max(x) > self.interlock_dT:
            self.interlocks += 1
            self._go(t, PlantMode.INTERLOCK, "over-temperature", dT=x)
        if (
            self.mode is PlantMode.RUNNING
            and self.armed
            and t - self._last_valid > self.watchdog_timeout
        ):
            self.trips += 1
            self._go(t, PlantMode.WATCHDOG_TRIPPED, "watchdog", silent_s=t - self._last_valid)
        if self.control_start is None and self.armed:
            self.control_start = t
        req = self._requested()
        u = (
            min(max(req[0], self.heat_min[0]), self.heat_max[0]),
            min(max(req[1], self.heat_min[1]), self.heat_max[1]),
        )
        if u != req:
            self.cmd_clamped += 1
        return Applied(
            u=u, requested=req, mode=self.mode, transitions=tuple(self._tr), refused=refused
        )

    def _reset(self, t: float, cmd: Command | None, x: tuple[float, float]) -> str | None:
        """An operator's interlock reset: taken only below the threshold by the margin and
        with a live running controller, and then no command from before it is applied;
        otherwise refused (the interlock stays latched) and why."""
        limit = self.interlock_dT - self.reset_margin
        if max(x) > limit:
            why = (
                f"dT = ({x[0]:.1f}, {x[1]:.1f}) K not below {limit:g} K "
                f"(interlock {self.interlock_dT:g} K less the reset margin {self.reset_margin:g} K)"
            )
        elif cmd is None or cmd.ctrl_state != CtrlState.RUNNING:
            why = "no command from a running controller"
        elif t - cmd.t_rx > self.reset_live_s:
            why = f"the running controller's last command is {t - cmd.t_rx:.3f} s old"
        else:
            self._go(t, PlantMode.RUNNING if self.armed else PlantMode.HOLDING, "interlock reset")
            self._cmd = None  # the heat comes from the next command, never an older one
            self._last_valid = t  # give the controller a fresh watchdog window
            return None
        self.resets_refused += 1
        return why

    def _requested(self) -> tuple[float, float]:
        if self.mode is PlantMode.HOLDING:
            return self.hold
        cmd = self._cmd
        running = cmd is not None and cmd.ctrl_state == CtrlState.RUNNING
        if self.mode is PlantMode.RUNNING and running and cmd is not None:
            return cmd.u1, cmd.u2  # only a running controller's command heats
        return 0.0, 0.0

    def _go(
        self,
        t: float,
        mode: PlantMode,
        reason: str,
        *,
        silent_s: float | None = None,
        dT: tuple[float, float] | None = None,
    ) -> None:
        self._tr.append(Transition(t, self.mode, mode, reason, silent_s, dT))
        self.mode = mode
