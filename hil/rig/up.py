"""``hil up``'s run: the whole rig as supervised processes, and its report.

:func:`validate` checks every file first (rig, scenario, DBC, Zenoh configuration, the
design's feasibility) so that nothing starts if any is wrong.  :class:`RigRun` then
starts the recorder (with ``record``), the optional bus tap, the plant emulator and
the controller as separate processes, waits until each is ready and supervises them:
a child that dies ends the run, the others are stopped cleanly, and the exit status
says so.  At the end, the metrics of ``hil review`` computed from the recording.

With ``bus="auto"`` the rig uses native SocketCAN vcan0 where the kernel has it
(creating it if permitted), and otherwise runs inside ``hil sandbox``: the daemons in
the guest, the recorder on the host over a link into it where one can be made
(:mod:`hil.rig.host_recorder`), so that it has a CPU of its own.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.faults.spec import SUPERVISOR_KINDS
from hil.recording.rrd import partial_path
from hil.reports.progress import SimProgress
from hil.rig import machine_faults
from hil.rig.commands import (
    controller_cmd_argv,
    controller_env,
    default_run_dir,
    python_cli,
    record_footer,
    recorder_argv,
    scenario_path,
    without,
)
from hil.rig.injector import Injector
from hil.rig.options import NATIVE_SPEED, SANDBOX_SPEED, UpOptions
from hil.rig.pace import AUTO, PaceCheck, check_auto, probe_speed, start_check
from hil.rig.report import UpResult, exit_status, judge_run, review_into, write_report
from hil.rig.supervisor import Child, ChildFailed, Supervisor, describe_exit, shutdown_budget
from hil.rig.validate import bus_mode, validate
from hil.runtime.events import read_events
from hil.runtime.host import in_guest
from hil.runtime.process import TELEMETRY_NICE, StopFlag, write_atomic

if TYPE_CHECKING:
    from hil.config.schema import Rig, Scenario

log = logging.getLogger("hil.up")

#: How long a child may take to say it is ready (start-up in the guest takes seconds).
READY_TIMEOUT_S = 60.0
#: The grace each child gets at the end: the tap's drain, the recorder's flush.
STOP_GRACE_S = 20.0
#: The order the children stop in: the bus quiet before the tap logs its last frames,
#: the recorder last so that it has every publisher's samples.
STOP_ORDER = ("controller", "emulator", "tap", "recorder")
#: Wall s the guest's ``hil up`` has after a signal before the sandbox kills the guest:
#: each child's grace in turn, then the report and the review.
GUEST_STOP_S = shutdown_budget(len(STOP_ORDER), STOP_GRACE_S)
#: Wall s a controller that is not the built-in one (it writes no ready file unless it
#: wants to: ``KILN_HIL_READY_FILE``) must live to count as started.
FOREIGN_READY_S = 1.0
#: Sim s: a controller of the user's that exits 0 this close to the end of its
#: duration has ended the run, not failed it.
END_SLACK_S = 1.0


def up(opts: UpOptions) -> UpResult:
    """Validate, then run the rig here or in the sandbox; how it ended."""
    auto = opts.speed == AUTO  # --speed auto: measured first (hil.rig.pace.probe_speed)
    if auto:
        opts.speed = None
    rig, sc = validate(opts)
    bus = bus_mode(opts, rig)
    if bus.mode == "sandbox" and not in_guest():
        if auto:  # the guest measures it: its command line keeps --speed auto
            opts.speed = SANDBOX_SPEED
        return _in_sandbox(opts, rig, sc)
    opts.speed = bus.speed  # 10x on a vcan, 1x on a real bus (load-checked) unless given
    if auto:
        check_auto(bus.interface, bus.channel)
        opts.run_dir = opts.run_dir or default_run_dir(sc.name)
        opts.speed = probe_speed(
            py=python_cli(),
            scenario=scenario_path(opts.scenario),
            config=opts.config,
            rig=rig,
            channel=bus.channel,
            interface=bus.interface,
            default=bus.speed,
            rate_hz=sc.design.rate_hz,
            run_dir=opts.run_dir,
            force=opts.force,
        )
    return RigRun(opts, rig, sc, channel=bus.channel, mode=bus.mode, interface=bus.interface).run()


def _in_sandbox(opts: UpOptions, rig: Rig, sc: Scenario) -> UpResult:
    """This ``hil up`` in the UML guest, its recorder on the host where it can be."""
    from hil.errors import ConfigError
    from hil.rig import host_recorder
    from hil.rig.sandbox import run_in_sandbox

    inner = [
        sys.executable,
        "-m",
        "hil.cli",
        *without(opts.argv, "--bus", "--recorder", "--zenoh"),  # --zenoh: in the env
        "--bus",
        "native",
    ]
    if opts.speed is None:
        inner += ["--speed", str(SANDBOX_SPEED)]
    elif opts.speed > SANDBOX_SPEED * 1.5:
        log.warning(
            "--speed %g in the sandbox: its single emulated CPU sustains about %g; "
            "expect overruns and stale-data trips",
            opts.speed,
            SANDBOX_SPEED,
        )
    log.info("no vcan on this kernel: running the rig inside the UML sandbox")
    why_not = (
        "--recorder guest" if opts.recorder == "guest" else host_recorder.unsuitable(opts, rig)
    )
    if opts.recorder == "host" and why_not is not None:
        raise ConfigError(f"--recorder host: {why_not}")

    def in_guest_only() -> int:
        return run_in_sandbox(inner, cwd=Path.cwd(), timeout=None, grace=GUEST_STOP_S)

    if why_not is not None or opts.record is None:
        if opts.record is not None:
            log.info("the recorder runs in the guest: %s", why_not)
        return UpResult(in_guest_only(), None)
    run_dir = (opts.run_dir or default_run_dir(sc.name)).resolve()
    return host_recorder.run(
        inner,
        opts,
        rig,
        run_dir=run_dir,
        recorder_argv=recorder_argv(python_cli(), opts.record.resolve(), rig, opts, run_dir),
        fallback=in_guest_only if opts.recorder == "auto" else None,
        grace=GUEST_STOP_S,
    )


def start_foreign(sup: Supervisor, em: Child, ct: Child, *, label: str) -> None:
    """Start the emulator and a controller that is not the built-in one, and wait until
    both are ready: the controller once it has lived FOREIGN_READY_S or written its
    ready file (``KILN_HIL_READY_FILE``); a ChildFailed naming it (``label``) if it
    cannot be started or exits before."""
    sup.spawn(em)
    try:
        sup.spawn(ct)
    except OSError as exc:
        raise ChildFailed(f"{label} could not be started: {exc}") from None
    deadline = ct.started + FOREIGN_READY_S
    while time.monotonic() < deadline and not ct.ready_file.exists():
        rc = ct.returncode
        if rc is not None:
            raise ChildFailed(
                f"{label} {describe_exit(rc)} as it started; its log ({ct.log_file}):\n{ct.tail()}"
            )
        time.sleep(0.02)
    if ct.returncode is None and not ct.ready_file.exists():
        write_atomic(ct.ready_file, f"{time.time()}\n")
    try:
        sup.wait_ready(em, ready_timeout=READY_TIMEOUT_S)
        sup.wait_ready(ct, ready_timeout=READY_TIMEOUT_S)
    except ChildFailed:
        rc = ct.returncode
        if rc is None:
            raise
        raise ChildFailed(
            f"{label} {describe_exit(rc)} as it started (before the rig was up); its log "
            f"({ct.log_file}):\n{ct.tail()}"
        ) from None


class RigRun:
    """One run of the rig on a bus this process can use (native vcan, or in the guest)."""

    def __init__(
        self,
        opts: UpOptions,
        rig: Rig,
        sc: Scenario,
        *,
        channel: str,
        mode: str,
        interface: str = "socketcan",
    ) -> None:
        from hil.runtime.memory import MemoryLog

        self.opts, self.rig, self.sc, self.channel = opts, rig, sc, channel
        self.interface = interface
        self.kind = opts.controller_kind
        self._t_control: float | None = None  # the plant's control start (sim s)
        self._plant_origin: float | None = None  # monotonic s of the plant's sim time 0
        self._plant_origin_text = ""  # the ready file it was read from
        # The bus as the report names it: a run inside the guest is a sandboxed run, even
        # though the guest's own ``hil up`` uses its vcan0 natively.
        self.mode = "sandbox" if in_guest() else mode
        self.t_start = time.time()
        self._t_start_mono = time.monotonic()  # the run's wall_s: no clock step in it
        self.speed = opts.speed or (SANDBOX_SPEED if in_guest() else NATIVE_SPEED)
        self.stop = StopFlag().install()
        self.run_dir = opts.run_dir or default_run_dir(sc.name)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.duration = opts.duration or sc.duration_s
        self.py = python_cli()
        self.sup = Supervisor(self.run_dir, stop=self.stop, grace=STOP_GRACE_S)
        self.mem = MemoryLog(period_s=1.0)  # the children's RSS, every second (wall)
        # recorder_outside: the host side runs the recorder (hil.rig.host_recorder)
        self.rec = opts.record.resolve() if opts.record and not opts.recorder_outside else None
        self.children: dict[str, Child] = {}
        self.injectors: list[Injector] = []
        # Before anything starts: no clock of the host's stepped, no real disk filled.
        machine_faults.check(opts.faults, record=opts.record, guest=in_guest())
        self._embedded: list[str] = []
        if self.kind == "embedded":  # before anything starts: a build error stops it here
            from hil.rig.embedded import embedded_argv

            # The C reference controller: built if needed, its parameter file written.
            self._embedded = embedded_argv(
                scenario_path(opts.scenario), self.run_dir, rig=opts.config
            )
        self.pace: PaceCheck | None = None

    # ----------------------------------------------------------------- children
    def _events(self, name: str) -> list[str]:
        return ["--events", str(self.run_dir / f"{name}.events.jsonl")]

    def _daemon_args(self) -> list[str]:
        common = [
            "--scenario",
            str(scenario_path(self.opts.scenario)),
            "--speed",
            str(self.speed),
            "--channel",
            self.channel,
        ]
        for text in self.opts.fault:
            common += ["--fault", text]
        if self.opts.config:
            common += ["--config", str(self.opts.config)]
        return common

    def _start_telemetry_consumers(self) -> None:
        from hil.config.schema import zenoh_config_path

        if self.rec is not None:
            self.rec.parent.mkdir(parents=True, exist_ok=True)
            r = Child(
                "recorder",
                [
                    *recorder_argv(self.py, self.rec, self.rig, self.opts, self.run_dir),
                    "--zenoh",
                    str(zenoh_config_path(self.rig)),
                ],
                self.run_dir,
                nice=TELEMETRY_NICE,
            )
            self.sup.start(r, ready_timeout=READY_TIMEOUT_S)
            self.children["recorder"] = r
        if self.opts.tap:
            tp = Child(
                "tap",
                [
                    *self.py,
                    "tap",
                    "--speed",
                    str(self.speed),
                    "--channel",
                    self.channel,
                    "--every",
                    "10",
                    "--log",
                    str(self.run_dir / "bus.log"),
                    "--rig",
                    self.rig.rig.name,
                    "--cmd-period",
                    repr(1.0 / self.sc.design.rate_hz),
                ],
                self.run_dir,
                nice=TELEMETRY_NICE,
            )
            tp.argv = [
                *tp.argv,
                "--ready-file",
                str(tp.ready_file),
                "--summary",
                str(tp.summary_file),
                *self._events("tap"),
                *(["--config", str(self.opts.config)] if self.opts.config else []),
            ]
            self.sup.start(tp, ready_timeout=READY_TIMEOUT_S)
            self.children["tap"] = tp

    def _daemons(self) -> tuple[Child, Child | None]:
        common = self._daemon_args()
        em = Child("emulator", [*self.py, "emulator", *common], self.run_dir)
        em.argv = [
            *em.argv,
            "--ready-file",
            str(em.ready_file),
            "--summary",
            str(em.summary_file),
            "--trace",
            str(self.run_dir / "emulator-trace.npz"),
            *self._events("emulator"),
        ]
        self.children["emulator"] = em
        ct = self._controller(common)
        if ct is not None:
            self.children["controller"] = ct
        return em, ct

    def _controller(self, common: list[str]) -> Child | None:
        """The controller process of ``--controller`` / ``--controller-cmd`` (None:
        ``none``), with the ``KILN_HIL_*`` environment (:func:`controller_env`)."""
        from hil.config.schema import dbc_path
        from hil.resources import RIG_FILE

        if self.kind == "none":
            return None
        ct = Child("controller", [], self.run_dir)
        ct.env = controller_env(
            channel=self.channel,
            interface=self.interface,
            speed=self.speed,
            scenario=scenario_path(self.opts.scenario),
            dbc=dbc_path(self.rig),
            rig_file=self.opts.config or RIG_FILE,
            duration=self.duration,
            ready_file=ct.ready_file,
        )
        if self.kind == "builtin":
            ct.argv = [
                *self.py,
                "controller",
                *common,
                "--duration",
                str(self.duration),
                "--ready-file",
                str(ct.ready_file),
                "--summary",
                str(ct.summary_file),
                *self._events("controller"),
                *(["--force"] if self.opts.force else []),
            ]
            return ct
        if self.kind == "embedded":
            ct.argv = [
                *self._embedded,
                "--ready-file",
                str(ct.ready_file),
                "--summary",
                str(ct.summary_file),
            ]
        else:
            assert self.opts.controller_cmd is not None
            ct.argv = controller_cmd_argv(self.opts.controller_cmd)
        ct.standby = False  # type: ignore[attr-defined]  # no --standby: restarted afresh
        return ct

    @property
    def controller_label(self) -> str:
        """The controller as the user asked for it, for messages."""
        if self.kind == "cmd":
            return f"the controller (--controller-cmd {self.opts.controller_cmd!r})"
        return f"the controller (--controller {self.kind})"

    def _start_daemons(self, em: Child, ct: Child | None) -> None:
        """Start the emulator and the controller together (either order works: the
        plant holds until a controller runs) and wait until both are ready.  A
        controller that is not the built-in one counts as ready once it has lived
        FOREIGN_READY_S (or wrote its ready file); its early death names it."""
        if ct is None or self.kind == "builtin":
            self.sup.start_all(
                [c for c in (em, ct) if c is not None], ready_timeout=READY_TIMEOUT_S
            )
            return
        start_foreign(self.sup, em, ct, label=self.controller_label)

    def _control_start(self) -> float | None:
        """The plant's control start (sim s): its first ``mode`` event to RUNNING."""
        if self._t_control is None:
            for e in read_events(self.run_dir / "emulator.events.jsonl", event="mode"):
                if e.get("to") == "RUNNING" and e.get("t") is not None:
                    self._t_control = float(e["t"])
                    break
        return self._t_control

    def _plant_time(self) -> float | None:
        """The plant's sim time now, from its ready file's origin (wall s of sim 0), taken
        onto the monotonic clock when read (again when a restarted emulator writes a new
        one): a step of the wall clock later (a ``clock_step`` fault) does not move it."""
        try:
            text = self.children["emulator"].ready_file.read_text()
        except OSError:
            return None
        if text != self._plant_origin_text:  # first read, or a restarted emulator's
            try:
                origin = float(text)
            except ValueError:
                return None
            self._plant_origin = origin - (time.time() - time.monotonic())
            self._plant_origin_text = text
        if self._plant_origin is None:
            return None
        return (time.monotonic() - self._plant_origin) * self.speed

    def _duration_reached(self, slack: float = 0.0) -> bool:
        """Whether the plant has been under control for the run's duration: how a run
        whose controller is not the built-in one (which stops itself) ends."""
        t0, now = self._control_start(), self._plant_time()
        return t0 is not None and now is not None and now >= t0 + self.duration - slack

    def _prepare_faults(self) -> None:
        own = [f for f in self.opts.faults if f.kind in SUPERVISOR_KINDS]
        if not own:
            return
        # Ready before the control starts: a replacement's bus, clock and telemetry take
        # seconds to open on a loaded guest, and its start-up overlaps the daemons' own.
        injector = Injector(
            own,
            self.sup,
            rig=self.rig,
            args=self.opts,
            speed=self.speed,
            channel=self.channel,
            py=self.py,
            run_dir=self.run_dir,
            children=dict(self.children),
            ready_timeout=READY_TIMEOUT_S,
        )
        self.injectors.append(injector)
        injector.prepare()

    def _sample_memory(self, force: bool = False) -> None:
        self.mem.sample(
            {
                c.log_file.stem: c.proc.pid
                for c in self.sup.children
                if c.proc is not None and c.returncode is None
            },
            force=force,
        )

    # --------------------------------------------------------------------- run
    def _supervise(self) -> str | None:
        """Start everything, watch it to the end; the failure, if any."""
        self._start_telemetry_consumers()
        em, ct = self._daemons()
        self._prepare_faults()
        self._start_daemons(em, ct)
        who = "" if self.kind == "builtin" else f", {self.controller_label.removeprefix('the ')}"
        print(
            f"rig up: {self.sc.name} at {self.speed:g}x on {self.channel} ({self.mode}){who}; "
            f"logs in {self.run_dir}",
            file=sys.stderr,
        )
        if ct is None:
            print(
                f"--controller none: the plant holds until a node sends HeatCmd on "
                f"{self.channel}; the run ends {self.duration:g} s (sim) after it takes "
                "over, or on Ctrl-C",
                file=sys.stderr,
            )
        prog = SimProgress(self.duration, self.speed)
        self._sample_memory(force=True)
        # Its first seconds on the wire: can this machine keep the speed-up at all?
        self.pace = start_check(
            self.rig,
            self.opts.config,
            channel=self.channel,
            interface=self.interface,
            speed=self.speed,
            rate_hz=self.sc.design.rate_hz,
            # A controller under test keeps its own pace (the wire says which): what
            # this machine must keep is the plant's.
            frames=("PlantTemps", "HeatCmd") if self.kind == "builtin" else ("PlantTemps",),
            faults=self.opts.faults,
        )
        too_fast = (lambda: False) if self.pace is None else self.pace.failed

        def tick() -> None:
            prog()
            for inj in self.injectors:
                inj.tick()
            self._sample_memory()

        # The built-in controller stops itself after its duration; any other controller
        # is stopped here once the plant has been under control that long.
        ends = (lambda: False) if self.kind == "builtin" else self._duration_reached

        def until() -> bool:
            return ends() or too_fast()

        dead = self.sup.watch(tick=tick, until=until)
        while dead is not None and self.injectors and self.injectors[0].absorb(dead):
            dead = self.sup.watch(tick=tick, until=until)
        prog.done()
        if dead is None and self.pace is not None and too_fast():
            print(f"error: {self.pace.reasons()[0]}; stopping the run", file=sys.stderr)
            return None  # not a failure of the rig: the run is INVALID (its verdict)
        if dead is None:
            done = self.kind != "builtin" and self._duration_reached()
            return None if done else "stopped by signal"
        ok = self.kind == "builtin" or self._duration_reached(slack=END_SLACK_S)
        if dead.name == "controller" and dead.returncode == 0 and ok:
            return None
        name = (
            self.controller_label
            if dead.name == "controller" and self.kind != "builtin"
            else dead.name
        )
        return (
            f"{name} {describe_exit(dead.returncode or 0)} during the run; "
            f"its log ({dead.log_file}):\n{dead.tail()}"
        )

    def run(self) -> UpResult:
        failure: str | None = None
        try:
            failure = self._supervise()
        except ChildFailed as exc:
            failure = str(exc)
        except KeyboardInterrupt:
            failure = "stopped by signal"
        finally:
            for inj in self.injectors:
                inj.close()
            if self.pace is not None:
                self.pace.close()
            self._sample_memory(force=True)
            codes = self.sup.stop_all(order=list(STOP_ORDER))
        report = self._report(codes)
        verdict = judge_run(
            report,
            self.run_dir,
            bounds=self.rig.validity,
            faults=self.opts.faults,
            duration=self.duration,
            early=self.pace.reasons() if self.pace is not None else (),
            dbc=self.rig.bus.dbc,
        )
        failure = failure or "; ".join(verdict.get("recorder") or []) or None
        # Written before the review, which can take long (or fail): nothing is lost.
        write_report(self.run_dir / "report.json", report)
        if self.opts.recorder_outside:  # the host side reviews and reports
            return UpResult(self._exit_code(failure, report), None, failure)
        reviewed = self._review(report)
        failure = failure or reviewed
        return UpResult(self._exit_code(failure, report), report, failure)

    def _exit_code(self, failure: str | None, report: dict[str, Any] | None = None) -> int:
        """0, the signal's exit status (130/143), 5 for a failed run, 6 for an INVALID one."""
        return exit_status(failure, report, signal_code=self.stop.exit_code)

    def _report(self, codes: dict[str, int]) -> dict[str, Any]:
        from hil.runtime.memory import WARM_S

        report: dict[str, Any] = {
            "scenario": self.sc.name,
            "controller_kind": self.kind,
            "controller_argv": list(self.children["controller"].argv)
            if "controller" in self.children
            else None,
            "speed": self.speed,
            "bus": self.mode,
            "channel": self.channel,
            "run_dir": str(self.run_dir),
            "exit_codes": codes,
            "wall_s": time.monotonic() - self._t_start_mono,
        }
        for name in ("emulator", "controller", "tap"):
            f = self.run_dir / f"{name}.json"
            if f.exists():
                report[name] = json.loads(f.read_text())
        if self.injectors:
            report["faults"] = self.injectors[0].report()
        report["memory"] = self.mem.report(warm_s=WARM_S)
        report["memory_t0_wall"] = self.mem.wall0
        self.mem.write_csv(self.run_dir / "memory.csv")
        if self.opts.record is not None:
            report["record_footer"] = record_footer(self.rig, self.opts)
        tap = report.get("tap")
        if isinstance(tap, dict) and isinstance(tap.get("wire"), dict):
            report["wire"] = tap["wire"]  # the controller's timing on the wire (the tap's)
        ctl = report.get("controller")
        if isinstance(ctl, dict) and ctl.get("first_control_wall"):
            report["time_to_first_control_s"] = ctl["first_control_wall"] - self.t_start
        return report

    def _review(self, report: dict[str, Any]) -> str | None:
        """Review the recording into ``report``; the review's failure, if any."""
        rec = self.rec
        if rec is None:
            return None
        replaced = sorted(rec.parent.glob(f"{rec.stem}.*{rec.suffix}"))
        if replaced and self.injectors and self.injectors[0].restarts.get("recorder"):
            # kill_recorder: the run is split over the killed recorder's file and its
            # replacement's; no single file has it all, so there is no one review of it.
            killed = rec if rec.exists() else partial_path(rec)  # SIGKILLed: partial
            recs = [str(killed), *(str(f) for f in replaced)]
            report["recordings"] = recs
            print(
                f"the recorder was killed and replaced: the run is in {', '.join(recs)}; "
                "review each with `hil review`",
                file=sys.stderr,
            )
            return None
        if rec.exists():
            return review_into(report, rec, review=not self.opts.no_review, scenario=self.sc)
        return None
