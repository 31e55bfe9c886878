"""Options and set-up shared by the daemon subcommands (emulator, controller)."""

from __future__ import annotations

import argparse
import contextlib
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from hil.config import Rig, Scenario, load_codec, load_rig, load_scenario, zenoh_config_path
from hil.errors import ConfigError

log = logging.getLogger("hil")


def add_common(p: argparse.ArgumentParser, *, default_scenario: str = "paper-set2") -> None:
    p.add_argument("--config", type=Path, metavar="RIG.toml",
                   help="rig configuration (default config/rig.toml)")
    p.add_argument("--scenario", default=default_scenario, metavar="NAME_OR_PATH",
                   help=f"scenario (default {default_scenario})")
    p.add_argument("--speed", type=float, default=1.0, metavar="N",
                   help="run N times faster than real time (default 1)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="stop after S seconds of simulated time")
    p.add_argument("--interface", help="python-can interface (overrides the rig file)")
    p.add_argument("--channel", help="python-can channel (overrides the rig file)")
    p.add_argument("--rig", dest="rig_name", metavar="NAME", help="rig name for telemetry")
    p.add_argument("--no-telemetry", action="store_true", help="do not publish over Zenoh")
    p.add_argument("--ready-file", type=Path, metavar="PATH",
                   help="write this file once running (for supervisors)")
    p.add_argument("--summary", type=Path, metavar="FILE.json",
                   help="write counters and timing statistics here at exit")


@dataclass
class Setup:
    rig: Rig
    scenario: Scenario


def load(args: argparse.Namespace) -> Setup:
    if not args.speed > 0 or args.speed > 1000:
        raise ConfigError(f"--speed: {args.speed} outside (0, 1000]")
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration: {args.duration} must be > 0")
    rig = load_rig(args.config)
    if args.rig_name:
        rig = rig.model_copy(update={"rig": rig.rig.model_copy(update={"name": args.rig_name})})
    return Setup(rig=rig, scenario=load_scenario(args.scenario))


@contextlib.contextmanager
def opened(args: argparse.Namespace, setup: Setup, *, role: str,
           receive: tuple[str, ...] | None = None) -> Iterator[tuple]:
    """Open bus, codec and telemetry (in that order); close them in reverse.

    ``receive``: frames to let through the bus's (kernel) filters; None = every frame.
    """
    from hil.bus import open_bus

    codec = load_codec(setup.rig, args.config)
    b = setup.rig.bus
    extra = None
    if receive is not None:
        extra = {"can_filters": [{"can_id": codec.frame_id(n), "can_mask": 0x7FF,
                                  "extended": False} for n in receive]}
    bus = open_bus(interface=args.interface or b.interface, channel=args.channel or b.channel,
                   bitrate=b.bitrate, receive_own_messages=b.receive_own_messages, extra=extra)
    tel = None
    try:
        if setup.rig.telemetry.enabled and not args.no_telemetry:
            tel = open_telemetry(setup.rig, role=role)
        yield bus, codec, tel
    finally:
        if tel is not None:
            tel.close()
        bus.shutdown()


def open_telemetry(rig: Rig, *, role: str, source: str | None = None) -> object | None:
    """Telemetry over Zenoh, or None (logged) when Zenoh cannot be opened: control goes on."""
    try:
        from hil.telemetry import Telemetry, open_session

        session = open_session(zenoh_config_path(rig), role=role)
        return Telemetry(session, rig=rig.rig.name, source=source or role,
                         queue_size=rig.telemetry.queue_size)
    except Exception as exc:  # telemetry must never take the control path down
        log.error("telemetry unavailable, running without it: %s", exc)
        return None
