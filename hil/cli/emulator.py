"""``hil emulator``: the plant emulator daemon (the kilns' sensors and heat sources on CAN)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from hil.cli import _daemon

log = logging.getLogger("plant_emulator")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("emulator", help="run the plant emulator daemon", description=__doc__)
    _daemon.add_common(p)
    p.add_argument(
        "--trace",
        type=Path,
        metavar="FILE.npz",
        help="write the true trajectory (every tick) here at exit",
    )
    p.add_argument(
        "--listen-first",
        action="store_true",
        help="with --standby: still refuse a bus where another plant broadcasts once "
        "released (a second rig started ahead, not a replacement)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.runtime.process import StopFlag
    from plant_emulator.daemon import main_emulator

    stop = StopFlag().install()
    setup = _daemon.load(args)
    with (
        _daemon.event_log(args, source="emulator") as events,
        _daemon.opened(args, setup, role="plant", standby_stop=stop, events=events) as opened,
    ):
        if opened is None:  # stopped on standby
            return stop.exit_code
        bus, codec, tel = opened
        if args.standby:  # frames queued on standby are old: not commands to apply now
            n = _daemon.discard_queued(bus)
            if n:
                log.info("discarded %d frames received on standby", n)
        # A replacement on standby takes over its own rig's plant: no listen.
        if not args.standby or args.listen_first:
            _daemon.refuse_other_plant(bus, codec, channel=args.channel)
        return main_emulator(
            scenario=setup.scenario,
            rig=setup.rig,
            bus=bus,
            codec=codec,
            telemetry=tel,
            speed=args.speed,
            duration=args.duration,
            ready_file=args.ready_file,
            summary_file=args.summary,
            trace_file=args.trace,
            stop=stop,
            events=events,
        )
