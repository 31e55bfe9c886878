"""The plant emulator daemon: the "hardware" of the rig, a thin shell around the model.

Each tick (``emulator.step_s`` of simulated time, :meth:`Emulator.step`) is
read → decide → step → write:

- read: drain the bus (no receive thread) into a listener that E2E-checks every
  frame (invalid ones are counted by kind, never applied) and take the newest
  valid heat command and any new PlantCommand;
- decide: :class:`plant_emulator.safety.PlantSafety` says what heat is applied
  (hold, command, watchdog, interlock, the heat sources' rating);
- write: the sampled temperatures, status, clock and session at their DBC cycle
  times, telemetry, and a log line and events for every change of mode;
- step: integrate the plant over the tick with that heat held.

Time comes from an injected :class:`hil.runtime.node.Clock`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import random
from dataclasses import dataclass, field
from pathlib import Path

import can

from hil.config.schema import Rig, Scenario
from hil.errors import FrameError
from hil.faults.schedule import FaultSchedule
from hil.faults.spec import BUS_KINDS, SUPERVISOR_KINDS
from hil.faults.transforms import SensorFaults, actuate, plant_parameters
from hil.protocol.codec import Codec
from hil.protocol.enums import PlantCommandCode, PlantMode, SensorStatus
from hil.runtime.events import EventLog
from hil.runtime.inject import FaultyBus
from hil.runtime.loop import FixedRateLoop, Tick, apply_realtime
from hil.runtime.node import SESSION_UNDER_CONTROL, Clock, Node, Publisher
from hil.runtime.process import SimClock, StopFlag, write_json
from hil.runtime.secure import PrivilegedRx
from plant_emulator.model.interface import PlantModel, PlantModelError
from plant_emulator.model.kiln import PlantState, steady_state_input
from plant_emulator.safety import Applied, Command, PlantSafety
from plant_emulator.trace import Trace

log = logging.getLogger("plant_emulator")

RECEIVES = ("HeatCmd", "PlantCommand", "PlantCommandAuth")
SENDS = ("PlantTemps", "PlantStatus", "PlantClock", "PlantSession")


@dataclass
class Sensor:
    """Measurement model: offset, Gaussian noise, quantisation (all optional)."""

    offset: tuple[float, float] = (0.0, 0.0)
    noise: float = 0.0
    quant: float = 0.0
    rng: random.Random = field(default_factory=lambda: random.Random(0))

    def read(self, x: float, ch: int) -> float:
        y = x + self.offset[ch]
        if self.noise:
            y += self.rng.gauss(0.0, self.noise)
        if self.quant:
            y = round(y / self.quant) * self.quant
        return y


class Emulator:
    """One emulator run; ``run()`` returns the summary dict (counters, mode, timing)."""

    def __init__(
        self,
        *,
        scenario: Scenario,
        rig: Rig,
        plant: PlantModel,
        bus: can.BusABC,
        codec: Codec,
        telemetry: Publisher | None,
        speed: float,
        duration: float | None = None,
        stop: StopFlag | None = None,
        ready_file: Path | None = None,
        trace: bool | Path = False,
        events: EventLog | None = None,
        clock: Clock | None = None,
    ) -> None:
        em = rig.emulator
        self.sc, self.rig, self.plant, self.bus = scenario, rig, plant, bus
        self.speed = speed
        self.duration = duration
        self.stop = stop or StopFlag()
        self.ready_file = ready_file
        self.step_s = em.step_s
        self.clock = clock or Clock()
        self.node = Node(
            "emulator",
            bus=bus,
            codec=codec,
            sends=SENDS,
            receives=RECEIVES,
            step_s=self.step_s,
            telemetry=telemetry,
            events=events,
            clock=self.clock,
            # The controller's commands through the E2E state machine, at its rate.
            checked={"HeatCmd": 1.0 / scenario.design.rate_hz},
            e2e=rig.e2e,
            speed=speed,
        )
        # PlantCommand only as the rig's [security] says (authenticated, a lab bench, or off).
        self.privileged = PrivilegedRx(
            "emulator",
            ("PlantCommand",),
            codec=codec,
            security=rig.security,
            latest=self.node.get,
            arrived=self.node.arrived,
            wall=self.clock.wall,
        )
        log.info("emulator: %s", self.privileged.describe())
        x0 = (plant.state.x1, plant.state.x2)
        self.safety = PlantSafety(
            hold=steady_state_input(plant.coeffs, *x0),
            watchdog_timeout=em.watchdog_timeout_s,
            interlock_dT=em.interlock_dT_K,
            heat_min=em.heat_min_W,
            heat_max=em.heat_max_W,
            reset_margin=em.interlock_reset_margin_K,
            reset_live_s=em.interlock_reset_live_s,
        )
        self.sensor = Sensor(
            offset=em.sensor_offset_K,
            noise=em.sensor_noise_K,
            quant=em.sensor_quant_K,
            rng=random.Random(em.seed),
        )
        self.t_range = self.node.limits("PlantTemps", "dT1")  # == dT2's
        self.tel_every = max(1, round(1.0 / (rig.telemetry.state_rate_hz * self.step_s)))
        self.loop = FixedRateLoop(
            self.step_s / speed, clock=self.clock.monotonic, sleep=self.clock.sleep, name="emulator"
        )
        # Tick 0 is one period after the loop starts (run() sets it again then).
        self.sim_clock = SimClock(speed, start=self.clock.monotonic() + self.loop.period)
        self._cmd_seq = 0
        self._last_cmd_rx: float | None = None
        self._last_plantcmd_rx: float | None = None
        self._applied = (0.0, 0.0)
        self._last_index = 0
        self._last_bus_pub = -math.inf
        self.trace: Trace | None = (
            Trace(trace if isinstance(trace, Path) else None) if trace else None
        )
        self._heat = self._applied  # what the heat sources take in (= _applied unless faults)
        self._model_error: str | None = None  # why the plant model failed (FAULT)
        self.faults = FaultSchedule(
            f
            for f in scenario.faults
            if f.kind not in SUPERVISOR_KINDS
            and (f.kind not in BUS_KINDS or getattr(f, "target", None) == "plant")
        )
        if self.faults:
            self.node.inject(self.faults, target="plant", seed=em.seed)
            self.sensor_faults = SensorFaults(self.faults.faults, seed=em.seed)
            self._base = (self.plant.kiln, self.plant.c)
            self._params = (self.plant.c, self.plant.kiln.S12)

    @property
    def control_start(self) -> float | None:
        """Sim time of the tick that first applied a running controller's command."""
        return self.safety.control_start

    @property
    def _tx(self) -> can.BusABC | FaultyBus:
        """What frames go out through: the bus itself, or the fault injector."""
        return self.node.tx

    # ------------------------------------------------------------------ fault injection
    def _fault_tick(self, t: float) -> float | None:
        """Per tick with faults: events, the plant's parameters, the bus; the fault time."""
        cs = self.control_start
        tf = None if cs is None else t - cs
        kiln, c = self._base
        params = plant_parameters(self.faults.faults, tf, c=c, S12=kiln.S12)
        if params != self._params:
            self._params = params
            self.plant.set_params(kiln=dataclasses.replace(kiln, S12=params[1]), c=params[0])
            log.warning("t=%.3f s: true plant now c = %.1f J/(kg K), S12 = %.2f m2", t, *params)
        self.node.fault_tick(tf, t)
        return tf

    def _fault_heat(self, tf: float | None, u: tuple[float, float]) -> tuple[float, float]:
        h, failed = actuate(self.faults.faults, tf, u)
        st = self.plant.state
        if failed[0]:
            st.w1 = 0.0
        if failed[1]:
            st.w2 = 0.0
        return h

    # ------------------------------------------------------------------ read
    def _read(self, tick: Tick) -> tuple[Command | None, PlantCommandCode]:
        """The newest valid heat command, and a PlantCommand received since the last tick."""
        node = self.node
        node.drain()
        cmd = None
        if (rec := node.get("HeatCmd")) is not None:
            if rec.rx_time != self._last_cmd_rx:
                self._last_cmd_rx = rec.rx_time
                self._cmd_seq += 1
            s = rec.frame.signals
            cmd = Command(
                u1=float(s["Tf1_cmd"]),
                u2=float(s["Tf2_cmd"]),
                ctrl_state=int(s["CtrlState"]),
                t_rx=self.sim_clock.sim(node.arrived(rec, tick.wake)),
                seq=self._cmd_seq,
            )
        op = PlantCommandCode.NONE
        rec = self.privileged.get("PlantCommand", tick.wake)
        if rec is not None and rec.rx_time != self._last_plantcmd_rx:
            self._last_plantcmd_rx = rec.rx_time
            op = PlantCommandCode(int(rec.frame.signals["Command"]))
        return cmd, op

    # ------------------------------------------------------------------ the tick
    def step(self, tick: Tick) -> None:
        """One tick: read → decide → write → step the plant over [t, t + dt)."""
        idx = tick.index
        t = idx * self.step_s
        if self.duration is not None and t >= self.duration:
            self.stop.set()
            return
        cmd, op = self._read(tick)
        st = self._catch_up(idx)
        if op is PlantCommandCode.RESET_WATCHDOG:
            log.info("t=%.3f s: PlantCommand reset_watchdog received", t)
        a = self.safety.update(t, cmd, (st.x1, st.x2), op, failed=self._model_error)
        self._report(t, a)
        self._applied = u = a.u
        tf = self._fault_tick(t) if self.faults else None
        # Sample and broadcast x(t), then integrate [t, t + dt) with u held.
        m1, m2, status = self._measure(st, tf)
        self._write(idx, t, st, a, (m1, m2), status)
        if self.trace is not None:  # in the order of plant_emulator.trace.KEYS
            self.trace.append((t, st.x1, st.x2, st.w1, st.w2, u[0], u[1], m1, m2, float(a.mode)))
        if idx == 0 and self.ready_file is not None:
            # The wall time of sim time 0 (tick 0's deadline), exactly: a local supervisor
            # times its faults on it (hil.runtime.inject.BusClock), tests their kills.
            origin = self.clock.wall() - (self.clock.monotonic() - self.sim_clock.start)
            self.node.ready(self.ready_file, f"{origin:.6f}\n")
            log.info("emulator ready: broadcasting on %s", self.bus.channel_info)
        self._last_index = idx + 1
        h = self._heat = self._fault_heat(tf, u) if self.faults else u
        self._step_plant(self.step_s, h, t)

    def _step_plant(self, dt: float, h: tuple[float, float], t: float) -> None:
        """Integrate [t, t + dt) with the heat h; a model that fails says so once, and
        the next tick puts the plant in FAULT (heat off, sensors FAILED, latched)."""
        try:
            self.plant.step(dt, h[0], h[1], t=t)
        except PlantModelError as exc:
            self._model_error = str(exc)
            log.error("t=%.3f s: the plant model failed: %s: heat off, PlantMode FAULT", t, exc)
            self.node.emit("plant_model_failed", t, error=str(exc))

    def _report(self, t: float, a: Applied) -> None:
        """Log and emit the tick's mode changes and a clamp to the rating."""
        s, node = self.safety, self.node
        for tr in a.transitions:
            node.publish("events", t, event=f"plant mode {tr.old.name} -> {tr.new.name}")
            node.emit("mode", t, **{"from": tr.old, "to": tr.new, "reason": tr.reason})
            if tr.new is PlantMode.WATCHDOG_TRIPPED:
                log.error(
                    "t=%.3f s: command watchdog tripped (no valid command for %.3f s): heat off",
                    t,
                    tr.silent_s,
                )
                node.emit("watchdog_trip", t, silent_s=tr.silent_s)
            elif tr.new is PlantMode.INTERLOCK and tr.dT is not None:
                log.error(
                    "t=%.3f s: over-temperature interlock: dT = (%.1f, %.1f) K above "
                    "%.1f K: heat off until reset",
                    t,
                    *tr.dT,
                    s.interlock_dT,
                )
                node.emit("interlock", t, dT1=tr.dT[0], dT2=tr.dT[1])
            elif tr.old is PlantMode.INTERLOCK:
                log.warning("t=%.3f s: over-temperature interlock reset", t)
            elif tr.old is PlantMode.WATCHDOG_TRIPPED:
                log.warning("t=%.3f s: valid commands again: watchdog cleared", t)
            elif tr.old is PlantMode.HOLDING:
                log.info(
                    "t=%.3f s: first command from a running controller: "
                    "watchdog armed, local hold released",
                    t,
                )
        if a.refused is not None:
            log.warning("t=%.3f s: interlock reset refused, heat stays off: %s", t, a.refused)
            node.emit("interlock_reset_refused", t, reason=a.refused)
        if a.clamped and s.cmd_clamped in (1, 100, 10000):
            lo, hi = s.heat_min, s.heat_max
            log.warning(
                "t=%.3f s: command (%.0f, %.0f) W outside the heat sources' rating "
                "[%g, %g] / [%g, %g] W: clamped (%d times so far)",
                t,
                *a.requested,
                lo[0],
                hi[0],
                lo[1],
                hi[1],
                s.cmd_clamped,
            )

    def _measure(self, st: PlantState, tf: float | None) -> tuple[float, float, SensorStatus]:
        """The sensors' readings of x(t), clamped into the DBC's range and flagged
        OUT_OF_RANGE when outside it (or not finite); FAILED, at the last good values,
        once the plant model has failed."""
        if self._model_error is not None:
            lo, hi = self.t_range
            return min(max(st.x1, lo), hi), min(max(st.x2, lo), hi), SensorStatus.FAILED
        m1, m2 = self.sensor.read(st.x1, 0), self.sensor.read(st.x2, 1)
        if self.faults:
            m1, m2 = self.sensor_faults.apply(tf, 0, m1), self.sensor_faults.apply(tf, 1, m2)
        lo, hi = self.t_range
        if all(math.isfinite(m) and lo <= m <= hi for m in (m1, m2)):
            return m1, m2, SensorStatus.OK
        m1 = min(max(m1, lo), hi) if math.isfinite(m1) else lo
        m2 = min(max(m2, lo), hi) if math.isfinite(m2) else lo
        return m1, m2, SensorStatus.OUT_OF_RANGE

    def _write(
        self,
        idx: int,
        t: float,
        st: PlantState,
        a: Applied,
        m: tuple[float, float],
        status: SensorStatus,
    ) -> None:
        node, u, mode = self.node, a.u, a.mode
        node.send("PlantTemps", SensorStatus=int(status), dT1=m[0], dT2=m[1])
        if node.due("PlantStatus", idx):
            node.send(
                "PlantStatus",
                PlantMode=int(mode),
                Tf1_act=node.clip("PlantStatus", "Tf1_act", st.w1),
                Tf2_act=node.clip("PlantStatus", "Tf2_act", st.w2),
            )
        if node.due("PlantClock", idx):
            node.send(
                "PlantClock",
                ClockFlags=0,
                SimTime=node.clip("PlantClock", "SimTime", t),
                RxRejected=int(node.clip("PlantClock", "RxRejected", node.listener.rejected)),
            )
        if node.due("PlantSession", idx):
            cs = self.control_start
            node.send(
                "PlantSession",
                SessionFlags=0 if cs is None else SESSION_UNDER_CONTROL,
                ControlStart=0.0 if cs is None else node.clip("PlantSession", "ControlStart", cs),
            )
        if idx % self.tel_every == 0:
            node.publish(
                "state",
                t,
                dT1=st.x1,
                dT2=st.x2,
                dT1_meas=m[0],
                dT2_meas=m[1],
                Tf1=st.w1,
                Tf2=st.w2,
                Tf1_cmd=u[0],
                Tf2_cmd=u[1],
                mode=int(mode),
                watchdog=mode is PlantMode.WATCHDOG_TRIPPED,
            )
        if t - self._last_bus_pub >= 1.0:
            self._last_bus_pub = t
            node.publish("bus", t, **self.counters())

    def _catch_up(self, idx: int) -> PlantState:
        """After skipped ticks (an overrun), integrate the missed interval with the heat
        that was being applied (it stays applied until a tick changes it), so that the
        state sampled and broadcast at tick ``idx`` is x(idx * step_s) and a new command
        acts from then on, not retroactively over the missed interval."""
        missed = idx - self._last_index
        if missed > 0:
            self._step_plant(missed * self.step_s, self._heat, self._last_index * self.step_s)
            self._last_index = idx
        return self.plant.state

    def counters(self) -> dict[str, int]:
        return {**self.node.rx_counters(), "cmd_clamped": self.safety.cmd_clamped}

    def summary(self) -> dict[str, object]:
        st, s, loop = self.plant.state, self.safety, self.loop
        lat = loop.lateness.summary()
        summary: dict[str, object] = {
            "sim_time_s": self._last_index * self.step_s,
            "mode": s.mode.name,
            "watchdog_trips": s.trips,
            "interlocks": s.interlocks,
            "interlock_resets_refused": s.resets_refused,
            "dT1": st.x1,
            "dT2": st.x2,
            "Tf1": st.w1,
            "Tf2": st.w2,
            "applied": list(self._applied),
            "control_start": self.control_start,
            "cycles": loop.cycles,
            "overruns": loop.overruns,
            "lateness_p50_s": lat[0],
            "lateness_p99_s": lat[1],
            "lateness_max_s": lat[2],
            **self.counters(),
            "last_reject": self.node.listener.last_reject,
            "e2e": self.node.e2e_summary(),
            "privileged": self.privileged.summary(),
        }
        if self.faults:
            summary["faults"] = self.node.fault_summary()
        if self._model_error is not None:
            summary["model_error"] = self._model_error
        return summary

    def run(self) -> dict[str, object]:
        failed = apply_realtime(**self.rig.realtime.model_dump())
        for f in failed:
            log.info("real-time setting not applied (running without): %s", f)
        self.sim_clock.start = self.clock.monotonic() + self.loop.period
        self.loop.run(self.step, self.stop)
        summary = self.summary()
        log.info(
            "emulator stopped at t=%.2f s (mode %s): %s",
            summary["sim_time_s"],
            summary["mode"],
            ", ".join(f"{k}={v}" for k, v in self.counters().items()),
        )
        return summary


def main_emulator(
    *,
    scenario: Scenario,
    rig: Rig,
    bus: can.BusABC,
    codec: Codec,
    telemetry: Publisher | None,
    speed: float,
    duration: float | None,
    ready_file: Path | None,
    summary_file: Path | None,
    trace_file: Path | None = None,
    stop: StopFlag | None = None,
    events: EventLog | None = None,
) -> int:
    from plant_emulator.fmu.load import close, true_plant

    plant = true_plant(scenario)  # the built-in model, or the scenario's plant FMU
    emu = Emulator(
        scenario=scenario,
        rig=rig,
        plant=plant,
        bus=bus,
        codec=codec,
        telemetry=telemetry,
        speed=speed,
        duration=duration,
        stop=stop,
        ready_file=ready_file,
        trace=trace_file or False,
        events=events,
    )
    try:
        summary = emu.run()
        write_json(summary_file, summary)
        if emu.trace is not None:
            emu.trace.save(emu.control_start)
    finally:
        if emu.trace is not None:
            emu.trace.close()
        close(plant)
    return emu.stop.exit_code


__all__ = ["Emulator", "FrameError", "main_emulator"]
