"""``hil up``: the whole rig in one command.

Validates every file first (rig, scenario, DBC, Zenoh configuration, the
design's feasibility) and starts nothing if any is wrong.  Then starts the
recorder (when ``--record``), the plant emulator and the controller as separate
processes, waits until each is ready, and supervises them: a child that dies
ends the run, the others are stopped cleanly, and the exit status says so.
At the end, the metrics of ``hil review`` computed from the recording.

``--bus auto`` uses native SocketCAN vcan0 where the kernel has it (creating it
if permitted), and otherwise runs the whole rig inside ``hil sandbox``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

from hil import PROJECT_ROOT

log = logging.getLogger("hil.up")

NATIVE_SPEED = 10.0
SANDBOX_SPEED = 2.0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("up", help="run the whole rig (emulator, controller, recorder)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, metavar="RIG.toml")
    p.add_argument("--scenario", default="paper-set2", metavar="NAME_OR_PATH")
    p.add_argument("--speed", type=float, default=None, metavar="N",
                   help=f"simulated seconds per wall second (default {NATIVE_SPEED:g} on native "
                   f"vcan, {SANDBOX_SPEED:g} in the sandbox, whose single emulated CPU "
                   "sustains less)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="simulated seconds of control (default: the scenario's duration_s)")
    p.add_argument("--record", type=Path, metavar="FILE.rrd", help="record the run to Rerun")
    p.add_argument("--live", action="store_true", help="also show the recording live")
    p.add_argument("--tap", action="store_true",
                   help="also run the passive bus tap (decoded frames into the recording, "
                   "raw trace to <run-dir>/bus.log)")
    p.add_argument("--bus", choices=["auto", "native", "sandbox"], default="auto")
    p.add_argument("--channel", default=None, help="CAN channel (default: the rig file's)")
    p.add_argument("--force", action="store_true", help="run an infeasible design anyway")
    p.add_argument("--run-dir", type=Path, metavar="DIR",
                   help="where logs and summaries go (default out/runs/<time>-<scenario>)")
    p.add_argument("--json", action="store_true", help="print the final report as JSON")
    p.set_defaults(func=run)


def _validate(args: argparse.Namespace):
    """Load and check everything; raise ConfigError/InfeasibleDesign before any start."""
    from hil.analysis import analyze
    from hil.config import load_codec, load_rig, load_scenario, zenoh_config_path
    from hil.errors import ConfigError, InfeasibleDesign

    rig = load_rig(args.config)
    sc = load_scenario(args.scenario)
    load_codec(rig, args.config)  # the DBC exists, parses, has every frame/signal used
    zc = zenoh_config_path(rig)
    if rig.telemetry.enabled and not zc.exists():
        raise ConfigError(f"{args.config or 'config/rig.toml'}: key 'telemetry.zenoh_config': "
                          f"{zc} not found")
    if args.speed is not None and (not args.speed > 0 or args.speed > 1000):
        raise ConfigError(f"--speed: {args.speed} outside (0, 1000]")
    if args.record is not None and args.record.suffix != ".rrd":
        raise ConfigError(f"--record: {args.record} should end in .rrd")
    res = analyze(sc)
    if not res.feasible and not args.force:
        for p in [res.initial, *res.points, res.worst]:
            if not p["feasible"]:
                raise InfeasibleDesign(p["failing"], p["failing_value"], (p["dT1"], p["dT2"]),
                                       detail="no positive gains satisfy eq. 22 "
                                       "(--force runs it anyway)")
    return rig, sc


def _bus_mode(args: argparse.Namespace, channel: str) -> str:
    from hil import sandbox
    from hil.errors import BusError, SandboxError

    if args.bus != "auto":
        return args.bus
    if sandbox.vcan_available(channel):
        return "native"
    if sandbox.kernel_has_vcan():
        try:
            sandbox.ensure_vcan(channel)
            return "native"
        except BusError as exc:
            log.info("cannot create %s natively (%s): using the sandbox", channel, exc)
    try:
        sandbox.find_uml()
    except SandboxError as exc:
        raise SandboxError(f"no {channel} on this kernel and no way to make one, and the vcan "
                           f"sandbox is not available: {exc}") from None
    return "sandbox"


def _in_sandbox(argv: list[str], args: argparse.Namespace) -> int:
    from hil.sandbox import run_in_sandbox

    inner = [sys.executable, "-m", "hil.cli", *argv]
    inner = [a for a in inner if not a.startswith("--bus=")]
    if "--bus" in inner:
        i = inner.index("--bus")
        del inner[i:i + 2]
    inner += ["--bus", "native"]
    if args.speed is None:
        inner += ["--speed", str(SANDBOX_SPEED)]
    elif args.speed > SANDBOX_SPEED * 1.5:
        log.warning("--speed %g in the sandbox: its single emulated CPU sustains about %g; "
                    "expect overruns and stale-data trips", args.speed, SANDBOX_SPEED)
    log.info("no vcan on this kernel: running the rig inside the UML sandbox")
    return run_in_sandbox(inner, cwd=Path.cwd(), timeout=None)


class Progress:
    """A progress line over simulated time (estimated from wall time x speed)."""

    def __init__(self, total: float, speed: float) -> None:
        self.total, self.speed = total, speed
        self.t0 = time.monotonic()
        self.tty = sys.stderr.isatty()
        self._last_pct = -10

    def __call__(self) -> None:
        sim = min(self.total, (time.monotonic() - self.t0) * self.speed)
        pct = int(100 * sim / self.total)
        if self.tty:
            bar = "#" * (pct // 4)
            print(f"\r  [{bar:<25}] {sim:6.1f} / {self.total:g} s simulated", end="",
                  file=sys.stderr, flush=True)
        elif pct >= self._last_pct + 10:
            self._last_pct = pct - pct % 10
            print(f"  {sim:6.1f} / {self.total:g} s simulated", file=sys.stderr, flush=True)

    def done(self) -> None:
        if self.tty:
            print(file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    from hil.config import zenoh_config_path
    from hil.daemon import StopFlag
    from hil.errors import HilError
    from hil.supervisor import Child, ChildFailed, Supervisor, describe_exit

    t_start = time.time()
    rig, sc = _validate(args)
    channel = args.channel or rig.bus.channel or "vcan0"
    mode = _bus_mode(args, channel)
    if mode == "sandbox" and os.environ.get("KILN_HIL_SANDBOX") != "1":
        return _in_sandbox(sys.argv[1:] if args is not None else [], args)

    if args.speed is None:
        args.speed = SANDBOX_SPEED if os.environ.get("KILN_HIL_SANDBOX") == "1" else NATIVE_SPEED
    stop = StopFlag().install()
    stamp = time.strftime("%Y%m%d-%H%M%S")
    run_dir = args.run_dir or PROJECT_ROOT / "out" / "runs" / f"{stamp}-{sc.name}"
    run_dir.mkdir(parents=True, exist_ok=True)
    duration = args.duration or sc.duration_s
    py = [sys.executable, "-m", "hil.cli", "--log-level", logging.getLevelName(
        logging.root.level) if logging.root.level else "INFO"]
    common = ["--scenario", str(_scenario_path(args.scenario)), "--speed", str(args.speed),
              "--channel", channel]
    if args.config:
        common += ["--config", str(args.config)]
    sup = Supervisor(run_dir, stop=stop)
    failure: str | None = None
    rec = args.record.resolve() if args.record else None
    ready_timeout = 60.0
    try:
        if rec is not None:
            rec.parent.mkdir(parents=True, exist_ok=True)
            r = Child("recorder", [*py, "record", "--out", str(rec), "--rig", rig.rig.name,
                                   "--zenoh", str(zenoh_config_path(rig)),
                                   "--ready-file", str(run_dir / "recorder.ready"),
                                   *(["--live"] if args.live else [])], run_dir)
            sup.start(r, ready_timeout=ready_timeout)
        if args.tap:
            tp = Child("tap", [*py, "tap", "--speed", str(args.speed), "--channel", channel,
                               "--every", "10",
                               "--log", str(run_dir / "bus.log"), "--rig", rig.rig.name],
                       run_dir)
            tp.argv = [*tp.argv, "--ready-file", str(tp.ready_file), "--summary",
                       str(tp.summary_file),
                       *(["--config", str(args.config)] if args.config else [])]
            sup.start(tp, ready_timeout=ready_timeout)
        em = Child("emulator", [*py, "emulator", *common], run_dir)
        em.argv = [*em.argv, "--ready-file", str(em.ready_file), "--summary", str(em.summary_file),
                   "--trace", str(run_dir / "emulator-trace.npz")]
        ct = Child("controller", [*py, "controller", *common, "--duration", str(duration)],
                   run_dir)
        ct.argv = [*ct.argv, "--ready-file", str(ct.ready_file), "--summary",
                   str(ct.summary_file), *(["--force"] if args.force else [])]
        # Either order works (the controller waits for the plant's frames), so the two
        # start together and their start-up costs overlap.
        sup.start_all([em, ct], ready_timeout=ready_timeout)
        print(f"rig up: {sc.name} at {args.speed:g}x on {channel} ({mode}); logs in {run_dir}",
              file=sys.stderr)
        prog = Progress(duration, args.speed)
        dead = sup.watch(tick=prog)
        prog.done()
        if dead is not None and not (dead is ct and dead.returncode == 0):
            failure = (f"{dead.name} {describe_exit(dead.returncode or 0)} during the run; "
                       f"its log ({dead.log_file}):\n{dead.tail()}")
        elif dead is None:
            failure = "stopped by signal"
    except ChildFailed as exc:
        failure = str(exc)
    except KeyboardInterrupt:
        failure = "stopped by signal"
    finally:
        codes = sup.stop_all(order=["controller", "tap", "emulator", "recorder"])
    report: dict[str, object] = {"scenario": sc.name, "speed": args.speed, "bus": mode,
                                 "channel": channel, "run_dir": str(run_dir),
                                 "exit_codes": codes, "wall_s": time.time() - t_start}
    for name in ("emulator", "controller", "tap"):
        f = run_dir / f"{name}.json"
        if f.exists():
            report[name] = json.loads(f.read_text())
    ctl = report.get("controller")
    if isinstance(ctl, dict) and ctl.get("first_control_wall"):
        report["time_to_first_control_s"] = ctl["first_control_wall"] - t_start
    if rec is not None and rec.exists():
        try:
            from hil.review import review_recording

            report["recording"] = str(rec)
            report["metrics"] = review_recording(rec)
        except HilError as exc:
            failure = failure or f"review of {rec} failed: {exc}"
    _print_report(report, as_json=args.json)
    if failure:
        print(f"error: {failure}", file=sys.stderr)
        return stop.exit_code or 1
    return 0


def _scenario_path(name_or_path: str) -> Path:
    from hil.config import resolve_scenario

    return resolve_scenario(name_or_path).resolve()


def _print_report(report: dict, *, as_json: bool) -> None:
    if as_json:
        print(json.dumps(report, indent=2, default=str))
        return
    from hil.report import metrics_table

    m = report.get("metrics")
    if isinstance(m, dict):
        print(metrics_table(m, title=f"{report['scenario']}: HIL run, from the recording "
                            f"{report.get('recording')}"))
    c = report.get("controller")
    if isinstance(c, dict):
        print(f"  controller: {c.get('cycles')} cycles, {c.get('overruns')} overruns, "
              f"lateness p99 {1e6 * (c.get('lateness_p99') or 0):.0f} us, sensor-to-command "
              f"p99 {1e6 * (c.get('latency_p99') or 0):.0f} us")
    if "time_to_first_control_s" in report:
        print(f"  time from `hil up` to the first controlled cycle: "
              f"{report['time_to_first_control_s']:.2f} s; wall time {report['wall_s']:.1f} s")
