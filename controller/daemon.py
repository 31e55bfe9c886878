"""The controller daemon: the SMC design at a fixed rate over CAN, a thin shell.

Each cycle (:meth:`Controller.step`) is read → decide → write:

- read: drain the bus (no receive thread) and take the newest valid frames
  (E2E-checked by the listener; the temperatures' age from their arrival);
- decide: :class:`controller.modes.ControllerModes` gives the state, the fault
  code and the command, evaluating the same design as ``hil simulate``
  (:class:`controller.law.kiln.KilnSMC`) when it controls;
- write: HeatCmd every cycle, the status frames at their cycle time, telemetry,
  and a log line and a ``state`` event for every change of state.

A non-finite value never reaches the bus.  The deadline grid is phase-locked to the
plant's temperature frames (woken ``phase_margin_s`` after they arrive), so
sensor-to-command latency is the margin plus the compute time instead of up to a
whole period.  Time comes from an injected :class:`hil.runtime.node.Clock`.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import can

from controller.law.kiln import ControlOutput
from controller.modes import (
    ControllerModes,
    Decision,
    Delivered,
    Inputs,
    ModesConfig,
    OriginFound,
    OverrideChange,
    Refs,
    Session,
    SetPoints,
    StateChange,
    TakeoverChange,
    Temps,
)
from controller.outputs import state_fields, status_flags, status_frames
from hil.analysis import build
from hil.config.schema import Rig, Scenario
from hil.faults.schedule import FaultSchedule
from hil.faults.spec import BUS_KINDS
from hil.protocol.codec import Codec
from hil.protocol.enums import CtrlState, Override
from hil.runtime.events import EventLog
from hil.runtime.inject import FaultyBus
from hil.runtime.loop import FixedRateLoop, RollingStats, Tick, apply_realtime
from hil.runtime.node import SESSION_UNDER_CONTROL, Clock, Node, Publisher, sender_period
from hil.runtime.process import StopFlag, write_json
from hil.runtime.secure import PrivilegedRx

log = logging.getLogger("controller")

RECEIVES = (
    "PlantTemps",
    "PlantStatus",
    "PlantClock",
    "PlantSession",
    "SetPoints",
    "SetPointsAuth",
)
STATUS_FRAMES = ("CtrlStatus", "CtrlGains", "CtrlSliding")
#: What the plant sends every tick or status period (SetPoints is the operator's).
PLANT_CYCLIC = ("PlantTemps", "PlantStatus", "PlantClock", "PlantSession")
SENDS = ("HeatCmd", *STATUS_FRAMES)


class Controller:
    def __init__(
        self,
        *,
        scenario: Scenario,
        rig: Rig,
        bus: can.BusABC,
        codec: Codec,
        telemetry: Publisher | None,
        speed: float,
        forced: bool = False,
        duration: float | None = None,
        stop: StopFlag | None = None,
        ready_file: Path | None = None,
        events: EventLog | None = None,
        clock: Clock | None = None,
    ) -> None:
        c = rig.controller
        self.sc, self.rig, self.bus = scenario, rig, bus
        self.speed = speed
        self.forced = forced
        self.duration = duration
        self.stop = stop or StopFlag()
        self.ready_file = ready_file
        self.clock = clock or Clock()
        self.smc = build.design(scenario)
        self.refs = build.References.of(scenario)
        self.T = 1.0 / scenario.design.rate_hz  # sim
        self.period = self.T / speed  # wall
        self.margin = min(c.phase_margin_s, 0.5 * self.period)
        self.tel_every = max(1, round(1.0 / (rig.telemetry.state_rate_hz * self.T)))
        self.node = Node(
            "controller",
            bus=bus,
            codec=codec,
            sends=SENDS,
            receives=RECEIVES,
            step_s=self.T,
            telemetry=telemetry,
            events=events,
            clock=self.clock,
            periods=dict.fromkeys(STATUS_FRAMES, c.status_period_s),
            # The plant's cyclic frames through the E2E state machine, at its periods.
            checked={n: sender_period(codec, n, rig.emulator.step_s) for n in PLANT_CYCLIC},
            e2e=rig.e2e,
            speed=speed,
        )
        # SetPoints only as the rig's [security] says (authenticated, a lab bench, or off).
        self.privileged = PrivilegedRx(
            "controller",
            ("SetPoints",),
            codec=codec,
            security=rig.security,
            latest=self.node.get,
            arrived=self.node.arrived,
            wall=self.clock.wall,
        )
        log.info("controller: %s", self.privileged.describe())
        self.modes = ControllerModes(
            ModesConfig(
                period_s=self.T,
                stale_s=c.stale_timeout_s,
                command_limit_W=scenario.design.command_limit_W,
                slew_W_per_s=c.takeover_slew_W_per_s,
                plant_watchdog_s=rig.emulator.watchdog_timeout_s,
            ),
            law=self._law,
            scenario=self._scenario_refs,
        )
        self.loop = FixedRateLoop(
            self.period, clock=self.clock.monotonic, sleep=self.clock.sleep, name="controller"
        )
        self.latency = RollingStats()
        self.realigns = 0
        self.first_control_wall: float | None = None
        self.last: Decision | None = None
        self._last_temps_rx: float | None = None
        self._last_heat_tx: float | None = None  # monotonic, the last HeatCmd sent
        self._phase_err = 0.0
        self._last_realign = -math.inf
        self._mono0 = self.clock.monotonic()
        self._last_timing_pub = -math.inf
        self._ready = False
        self.faults = FaultSchedule(
            f
            for f in scenario.faults
            if f.kind in BUS_KINDS and getattr(f, "target", None) == "controller"
        )
        if self.faults:
            self.node.inject(self.faults, target="controller", seed=rig.emulator.seed)

    @property
    def state(self) -> CtrlState:
        return self.modes.state

    @property
    def t0(self) -> float | None:
        return self.modes.t0

    @property
    def _tx(self) -> can.BusABC | FaultyBus:
        """What frames go out through: the bus itself, or the fault injector."""
        return self.node.tx

    # ------------------------------------------------------------------ the law
    def _law(self, x1: float, x2: float, r: Refs) -> ControlOutput:
        return self.smc.step(x1, x2, *r)

    def _scenario_refs(self, tau: float) -> Refs:
        r1, r1d = self.refs.at(0, tau)
        r2, r2d = self.refs.at(1, tau)
        return r1, r2, r1d, r2d

    # ------------------------------------------------------------------ read
    def plant_time(self, now: float) -> float:
        """Simulated time on the plant's clock, extrapolated from its last PlantClock frame."""
        clk = self.node.get("PlantClock")
        if clk is None:
            return (now - self._mono0) * self.speed
        return (
            float(clk.frame.signals["SimTime"]) + (now - self.node.arrived(clk, now)) * self.speed
        )

    def _read(self, now: float) -> tuple[Inputs, float | None]:
        """This cycle's inputs, and when its temperature frame arrived (monotonic)."""
        node = self.node
        node.drain()
        temps = plant = session = sp = None
        rx = None
        if (rec := node.get("PlantTemps")) is not None:
            fresh = rec.rx_time != self._last_temps_rx
            self._last_temps_rx = rec.rx_time
            rx = node.arrived(rec, now)
            s = rec.frame.signals
            temps = Temps(
                float(s["dT1"]),
                float(s["dT2"]),
                int(s["SensorStatus"]),
                age_s=(now - rx) * self.speed,
                fresh=fresh,
            )
        if (rec := node.get("PlantStatus")) is not None:
            s = rec.frame.signals
            plant = Delivered(int(s["PlantMode"]), float(s["Tf1_act"]), float(s["Tf2_act"]))
        if (rec := node.get("PlantSession")) is not None:
            s = rec.frame.signals
            session = Session(
                bool(int(s["SessionFlags"]) & SESSION_UNDER_CONTROL), float(s["ControlStart"])
            )
        # An override lapses setpoint_lifetime_s (sim) after its last accepted frame.
        if (rec := self.privileged.get("SetPoints", now)) is not None and (
            now - node.arrived(rec, now)
        ) * self.speed <= self.rig.security.setpoint_lifetime_s:
            s = rec.frame.signals
            sp = SetPoints(
                int(s["Override"]) == Override.OVERRIDE, float(s["dT1_ref"]), float(s["dT2_ref"])
            )
        inp = Inputs(
            now=now * self.speed,
            t_plant=self.plant_time(now),
            temps=temps,
            plant=plant,
            session=session,
            set_points=sp,
            clock_known=node.get("PlantClock") is not None,
        )
        return inp, rx

    # ------------------------------------------------------------------ the cycle
    def step(self, tick: Tick) -> None:
        """One control cycle: read → decide → write (the decision is kept in ``last``)."""
        now = tick.wake
        inp, rx = self._read(now)
        d = self.last = self.modes.decide(inp)
        self._report(d, inp)
        if d.controlled and rx is not None and inp.temps is not None and inp.temps.fresh:
            self._align(tick, rx)
        self._write(tick, inp, d, rx)
        if not self._ready:
            self._ready = True
            self.node.ready(self.ready_file, f"{self.clock.wall()}\n")
            log.info(
                "controller ready: %g Hz (sim), speed %g, on %s",
                1 / self.T,
                self.speed,
                self.bus.channel_info,
            )
        t0 = self.modes.t0
        if self.duration is not None and t0 is not None and inp.t_plant - t0 >= self.duration:
            self.stop.set()

    def _report(self, d: Decision, inp: Inputs) -> None:
        """Log and emit what changed (events only on the plant's clock once it is known)."""
        t = inp.t_plant
        t_ev = t if inp.clock_known else None
        for ch in d.changes:
            if isinstance(ch, StateChange):
                if ch.error is not None:
                    log.error("t=%.3f s: control law failed: %s", t, ch.error)
                lvl = (
                    logging.INFO
                    if ch.new in (CtrlState.RUNNING, CtrlState.WAITING)
                    else logging.ERROR
                )
                log.log(
                    lvl,
                    "t=%.3f s: state %s -> %s (fault %s)",
                    t,
                    ch.old.name,
                    ch.new.name,
                    ch.fault.name,
                )
                self.node.publish("events", t, event=f"controller {ch.new.name} ({ch.fault.name})")
                self.node.emit("state", t_ev, **{"from": ch.old, "to": ch.new, "fault": ch.fault})
            elif isinstance(ch, OriginFound):
                self.first_control_wall = self.clock.wall()
                if ch.resumed:
                    log.info(
                        "plant under control since t=%.3f s: resuming the scenario at %.3f s",
                        ch.t0,
                        t - ch.t0,
                    )
            elif isinstance(ch, OverrideChange):
                if ch.on:
                    log.info(
                        "set-points override from the bus: (%.3f, %.3f) K", ch.dT1_ref, ch.dT2_ref
                    )
                else:
                    log.info("set-points override released: following the scenario again")
                self.node.emit("override", t_ev, on=ch.on, dT1_ref=ch.dT1_ref, dT2_ref=ch.dT2_ref)
            elif isinstance(ch, TakeoverChange) and ch.complete:
                log.info("takeover complete: the law is in charge")

    def _align(self, tick: Tick, rx: float) -> None:
        """Phase-lock the deadline grid to the temperature frames' arrival."""
        p = self.period
        err = ((tick.deadline - (rx + self.margin)) + 0.5 * p) % p - 0.5 * p
        self._phase_err = 0.9 * self._phase_err + 0.1 * err
        first = self.realigns == 0
        if first or (abs(self._phase_err) > 0.2 * p and tick.wake - self._last_realign > 1.0):
            nxt = rx + self.margin
            while nxt <= tick.wake + 0.25 * p:
                nxt += p
            self.loop.realign(nxt)
            self._last_realign = tick.wake
            self._phase_err = 0.0
            self.realigns += 1

    def _write(self, tick: Tick, inp: Inputs, d: Decision, rx: float | None) -> None:
        t = inp.t_plant
        if self.faults:
            t0 = self.modes.t0
            self.node.fault_tick(None if t0 is None else t - t0, t)
        self.node.send("HeatCmd", CtrlState=int(d.state), Tf1_cmd=d.u[0], Tf2_cmd=d.u[1])
        self._last_heat_tx = self.clock.monotonic()
        if (
            rx is not None
            and inp.temps is not None
            and inp.temps.fresh
            and d.state is CtrlState.RUNNING
        ):
            self.latency.add(self.clock.monotonic() - rx)
        if self.node.due("CtrlStatus", tick.index):
            self._send_status(d.out)
        if tick.index % self.tel_every == 0 or d.state is not CtrlState.RUNNING:
            self._publish(t, d)

    def _send_status(self, out: ControlOutput | None) -> None:
        m = self.modes
        flags = status_flags(out, forced=self.forced, override=m.override, fault=m.fault)
        frames = status_frames(out, state=m.state, fault=m.fault, flags=flags, clip=self.node.clip)
        for name, signals in frames.items():
            self.node.send(name, **signals)

    def _publish(self, t: float, d: Decision) -> None:
        if self.node.tel is None:
            return
        self.node.publish("state", t, **state_fields(d))
        if t - self._last_timing_pub >= 1.0:
            self._last_timing_pub = t
            self.node.publish("timing", t, **self.timing())

    def timing(self) -> dict[str, float]:
        lp = self.loop
        out: dict[str, float] = {}
        for name, st in (
            ("lateness", lp.lateness),
            ("compute", lp.compute),
            ("latency", self.latency),
        ):
            p50, p99, mx = st.summary()
            out.update({f"{name}_p50": p50, f"{name}_p99": p99, f"{name}_max": mx})
        out.update(overruns=lp.overruns, cycles=lp.cycles, realigns=self.realigns)
        return out

    def final_safe(self) -> None:
        """On a clean stop, say so on the bus: zero heat, state SAFE.  Half a period after
        the last HeatCmd at the earliest: the plant refuses a command that follows the
        previous one much sooner than one period (EARLY, :mod:`hil.protocol.e2e_sm`)."""
        self.modes.stop()
        if self._last_heat_tx is not None:
            wait = self._last_heat_tx + 0.5 * self.period - self.clock.monotonic()
            if wait > 0:
                self.clock.sleep(wait)
        self.node.send("HeatCmd", CtrlState=int(CtrlState.SAFE), Tf1_cmd=0.0, Tf2_cmd=0.0)
        self._send_status(None)

    def summary(self) -> dict[str, object]:
        m, node, lst = self.modes, self.node, self.node.listener
        summary: dict[str, object] = {
            "state": m.state.name,
            "t0": m.t0,
            "first_control_wall": self.first_control_wall,
            "sim_time_s": self.plant_time(self.clock.monotonic()),
            **self.timing(),
            "infeasible_cycles": m.infeasible_cycles,
            "takeovers": m.takeovers,
            "saturated_cycles": m.saturated_cycles,
            "tx_frames": node.tx_frames,
            "tx_errors": node.tx_errors,
            "rx_ok": lst.accepted,
            "rx_rejected": lst.rejected,
            "rejects": lst.rejects(),
            "last_reject": lst.last_reject,
            "e2e": node.e2e_summary(),
            "privileged": self.privileged.summary(),
        }
        if self.faults:
            summary["faults"] = node.fault_summary()
        return summary

    def run(self) -> dict[str, object]:
        failed = apply_realtime(**self.rig.realtime.model_dump())
        for f in failed:
            log.info("real-time setting not applied (running without): %s", f)
        dropped = self.node.discard_pending()
        if dropped:
            log.info("controller: %d frame(s) queued before the loop started dropped", dropped)
        try:
            self.loop.run(self.step, self.stop)
        finally:  # a clean stop or a bug in a cycle: either way the bus hears SAFE last
            self.final_safe()
        summary = self.summary()
        tm = self.timing()
        log.info(
            "controller stopped: %d cycles, %d overruns; lateness p50/p99/max = "
            "%.0f/%.0f/%.0f us, compute %.0f/%.0f/%.0f us, sensor-to-command "
            "%.0f/%.0f/%.0f us",
            tm["cycles"],
            tm["overruns"],
            *(
                1e6 * tm[f"{n}_{q}"]
                for n in ("lateness", "compute", "latency")
                for q in ("p50", "p99", "max")
            ),
        )
        return summary


def main_controller(
    *,
    scenario: Scenario,
    rig: Rig,
    bus: can.BusABC,
    codec: Codec,
    telemetry: Publisher | None,
    speed: float,
    forced: bool,
    duration: float | None,
    ready_file: Path | None,
    summary_file: Path | None,
    stop: StopFlag | None = None,
    events: EventLog | None = None,
) -> int:
    ctl = Controller(
        scenario=scenario,
        rig=rig,
        bus=bus,
        codec=codec,
        telemetry=telemetry,
        speed=speed,
        forced=forced,
        duration=duration,
        stop=stop,
        ready_file=ready_file,
        events=events,
    )
    summary = ctl.run()
    write_json(summary_file, summary)
    return ctl.stop.exit_code
