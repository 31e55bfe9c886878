"""``hil soak``: an hour (simulated) of the recorded rig with a fault every two minutes.

One ``hil up --bus native --record --tap`` run of paper-set2 for --duration
simulated seconds, with a fault (in turn: frame loss, sensor noise, delay,
actuator gain, corruption, sensor offset, a step in c, duplicates, a silent bus,
a door opened) every --every seconds.  Reports the resident memory of each
process at the start, after a minute and at the end, the overruns, the CAN frames
and telemetry samples lost, and the plant's safety.  Writes DIR/soak.md and
DIR/soak.json; exits 5 when a safety property is violated.  Without vcan on this
kernel the rig runs inside the UML sandbox (at --speed 2), its recorder on the host
where it can (``hil up --recorder``).  ``--controller`` / ``--controller-cmd``: against
another controller (as ``hil up``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hil.cli._runs import SANDBOX_SPEED, add_run_options, in_guest, speed_and_where
from hil.cli.up import add_controller_options, controller_args
from hil.errors import EXIT_FAILED, EXIT_OK


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "soak",
        help="a long run with periodic faults: memory, losses, safety",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_run_options(p, duration="3600", out="out/soak")
    p.add_argument(
        "--analyze", action="store_true", help="no run: the report again from the soak run in --out"
    )
    p.add_argument(
        "--every",
        type=float,
        default=None,
        metavar="S",
        help="a 10 s fault every S simulated s (default 120)",
    )
    p.add_argument(
        "--footer",
        action="store_true",
        help="end the recording with rerun's footer (its chunk index, which the "
        "recorder keeps in memory until the end); by default a soak records "
        "without it, as hil up --no-footer",
    )
    p.add_argument(
        "--recorder",
        choices=["auto", "guest", "host"],
        default="auto",
        help="without native vcan: where the recorder runs (hil up --recorder)",
    )
    add_controller_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.config.schema import load_rig, load_scenario
    from hil.errors import ConfigError
    from hil.studies import soak

    load_rig(args.config)
    scenario = args.scenario or soak.SCENARIO
    load_scenario(scenario)
    duration = args.duration or soak.DURATION_S
    every = args.every or soak.EVERY_S
    try:
        soak.schedule(duration, every=every)
    except ValueError as exc:
        raise ConfigError(f"--every {every:g}: {exc}") from None
    if args.speed is not None and not 0 < args.speed <= 1000:
        raise ConfigError(f"--speed: {args.speed} outside (0, 1000]")
    ctl = controller_args(args, what="a soak")
    out = (args.out or Path("out") / "soak").resolve()
    if args.analyze:
        res, md = soak.reanalyze(out, config=args.config)
        return _write(out, res, md, as_json=args.json)
    from hil.rig.vcan import vcan_available

    up_args: tuple[str, ...] = ()
    if in_guest() or vcan_available("vcan0"):
        speed, where = speed_and_where(args)
        bus = "native"
    else:  # hil up boots the sandbox itself, with its recorder where --recorder says
        speed, bus = args.speed or SANDBOX_SPEED, "sandbox"
        where = "UML sandbox, vcan0"
        up_args = ("--recorder", args.recorder)
    command = "hil " + " ".join(a for a in sys.argv[1:])
    res, md = soak.run_soak(
        out=out,
        speed=speed,
        scenario=scenario,
        duration=duration,
        every=every,
        config=args.config,
        command=command,
        where=where,
        footer=args.footer,
        bus=bus,
        up_args=(*up_args, *ctl),
    )
    return _write(out, res, md, as_json=args.json)


def _write(out: Path, res: dict, md: str, *, as_json: bool) -> int:
    (out / "soak.json").write_text(json.dumps(res, indent=2, default=str) + "\n")
    (out / "soak.md").write_text(md)
    print(json.dumps(res, indent=2, default=str) if as_json else md)
    print(f"soak report: {out / 'soak.md'}, {out / 'soak.json'}", file=sys.stderr)
    if res["violations"]:
        print(f"error: {len(res['violations'])} safety violation(s)", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK
