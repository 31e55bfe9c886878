"""Options and set-up shared by the daemon subcommands (emulator, controller)."""

from __future__ import annotations

import argparse
import contextlib
import logging
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from hil.cli._options import add_config_option, add_events_option
from hil.cli._zenoh import add_zenoh_option
from hil.config.dbc import check_scenario, load_codec
from hil.config.schema import (
    Rig,
    Scenario,
    check_setup,
    load_rig,
    load_scenario,
    resolve_scenario,
)
from hil.errors import BusError, ConfigError
from hil.runtime.events import EventLog
from hil.telemetry.connect import open_telemetry
from hil.telemetry.late import LateTelemetry

if TYPE_CHECKING:
    import can

    from hil.protocol.codec import Codec
    from hil.telemetry.publisher import Telemetry

log = logging.getLogger("hil")
#: What :func:`opened` yields: the bus, the codec and the telemetry (None without).
Opened = tuple["can.BusABC", "Codec", "Telemetry | LateTelemetry | None"]
#: Wall s the emulator listens before it transmits, for another plant on the bus: 20
#: PlantTemps periods at 1x, and a moment against a start-up of seconds.
PLANT_LISTEN_S = 0.2
#: The frames only a plant sends: any of them on the bus before ours is another plant's.
PLANT_FRAMES = ("PlantTemps", "PlantStatus", "PlantClock", "PlantSession")
#: How long a daemon's telemetry may take at exit to hand its queued samples to a
#: recorder that lags (publishers block on a slow subscriber instead of dropping).
TELEMETRY_CLOSE_S = 8.0


def add_common(p: argparse.ArgumentParser, *, default_scenario: str = "paper-set2") -> None:
    add_config_option(p)
    p.add_argument(
        "--scenario",
        default=default_scenario,
        metavar="NAME_OR_PATH",
        help=f"a shipped scenario's name or a TOML file (default {default_scenario})",
    )
    p.add_argument(
        "--speed",
        type=float,
        default=1.0,
        metavar="N",
        help="run N times faster than real time (default 1)",
    )
    p.add_argument(
        "--duration", type=float, metavar="S", help="stop after S seconds of simulated time"
    )
    p.add_argument("--interface", help="python-can interface (overrides the rig file)")
    p.add_argument("--channel", help="python-can channel (overrides the rig file)")
    p.add_argument("--rig", dest="rig_name", metavar="NAME", help="rig name for telemetry")
    p.add_argument("--no-telemetry", action="store_true", help="do not publish over Zenoh")
    add_zenoh_option(p)
    p.add_argument(
        "--ready-file",
        type=Path,
        metavar="PATH",
        help="write this file once running (for supervisors); the emulator's "
        "holds the wall time (epoch s) of its sim time 0",
    )
    p.add_argument(
        "--summary",
        type=Path,
        metavar="FILE.json",
        help="write counters and timing statistics here at exit",
    )
    add_events_option(
        p, what="structured events (state and mode changes, watchdog trips, the telemetry's tally)"
    )
    p.add_argument(
        "--standby",
        action="store_true",
        help="load everything and open the bus, then wait for SIGUSR1 before "
        "opening the telemetry and starting (hil up's restart faults: a warm "
        "replacement)",
    )
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND:START:DUR[:k=v,...]",
        help="inject a fault (repeatable; added to the scenario's [[faults]]; "
        "each daemon applies its own kinds, see hil.faults.spec)",
    )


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
    sc = load_scenario(args.scenario)
    rig_where = str(args.config or "config/rig.toml")
    check_setup(rig, sc, rig_where=rig_where, scenario_where=str(resolve_scenario(args.scenario)))
    if getattr(args, "fault", None):
        from hil.faults.spec import parse_faults

        sc = sc.model_copy(update={"faults": [*sc.faults, *parse_faults(args.fault)]})
    return Setup(rig=rig, scenario=sc)


def standby(args: argparse.Namespace, stop) -> bool:
    """With ``--standby``: stand by until SIGUSR1 (:func:`hil.runtime.standby.stand_by`);
    False when stopped meanwhile.  Without it: True at once."""
    if not getattr(args, "standby", False):
        return True
    from hil.runtime.standby import stand_by

    return stand_by(args.ready_file, stop)


@contextlib.contextmanager
def opened(
    args: argparse.Namespace,
    setup: Setup,
    *,
    role: str,
    receive: tuple[str, ...] | None = None,
    standby_stop: Callable[[], bool] | None = None,
    events: EventLog | None = None,
    wait_for_subscriber: bool = False,
) -> Iterator[Opened | None]:
    """Open bus, codec and telemetry (in that order); close them in reverse.

    ``receive``: frames to let through the bus's (kernel) filters; None = every frame.
    ``standby_stop``: with ``--standby``, stand by between opening the bus and the
    telemetry (whose fixed Zenoh port the process being replaced still holds); yields
    None if stopped meanwhile.  ``events``: where the telemetry writes its tally at close.
    ``wait_for_subscriber``: open the telemetry, then give a recorder up to
    ``telemetry.subscriber_wait_s`` to match before yielding (:func:`wait_for_recorder`).
    The controller does, so that the recording has the control from its first cycle
    (control starts with its first command).  The plant does not: its bus output must
    never wait on telemetry, so its telemetry opens beside the loop
    (:class:`~hil.telemetry.late.LateTelemetry`) and nothing waits for a recorder.
    """
    from hil.runtime.bus import open_bus

    codec = load_codec(setup.rig, args.config)
    check_scenario(
        setup.scenario,
        codec,
        str(resolve_scenario(args.scenario)),
        setup.rig,
        str(args.config or "config/rig.toml"),
    )
    b = setup.rig.bus
    extra = None
    if receive is not None:
        extra = {
            "can_filters": [
                {"can_id": codec.frame_id(n), "can_mask": 0x7FF, "extended": False} for n in receive
            ]
        }
    bus = open_bus(interface=args.interface, channel=args.channel, options=b.options(), extra=extra)
    tel: Telemetry | LateTelemetry | None = None
    try:
        if standby_stop is not None and not standby(args, standby_stop):
            yield None
            return
        if setup.rig.telemetry.enabled and not args.no_telemetry:
            if wait_for_subscriber:
                tel = open_telemetry(setup.rig, role=role, events=events)
                wait_for_recorder(tel, setup.rig.telemetry.subscriber_wait_s)
            else:
                tel = LateTelemetry(lambda: open_telemetry(setup.rig, role=role, events=events))
        yield bus, codec, tel
    finally:
        if tel is not None:
            tel.close(timeout=TELEMETRY_CLOSE_S)
        bus.shutdown()


def wait_for_recorder(tel: object | None, timeout: float) -> None:
    """Before the loop starts: give a running recorder up to ``timeout`` s to match our
    ``state`` stream (the subscription reaches a new Zenoh peer a moment after it connects;
    on a busy machine, under a real-time loop, that moment can be a second), so the
    recording has the run from its first sample.  No subscriber by then: publish anyway."""
    if tel is None or timeout <= 0:
        return
    t0 = time.monotonic()
    if tel.wait_for_subscribers("state", timeout=timeout):  # type: ignore[attr-defined]
        log.info("telemetry: a subscriber matched after %.2f s", time.monotonic() - t0)
    else:
        log.info(
            "telemetry: no subscriber after %.1f s (no recorder running?): publishing anyway",
            timeout,
        )


def event_log(args: argparse.Namespace, *, source: str) -> EventLog:
    """The process's events (``--events``; an EventLog that drops them without one)."""
    path = getattr(args, "events", None)
    return EventLog(Path(path) if path else None, source=source)


def discard_queued(bus: can.BusABC, *, limit: int = 1_000_000) -> int:
    """Drop every frame the socket holds (never blocks); the frames dropped.  An error
    the socket kept meanwhile (the interface went down, ENETDOWN) is logged, not raised:
    a process on standby must not die of it when released."""
    import can

    n = errors = 0
    while n < limit and errors < 10:
        try:
            if bus.recv(timeout=0.0) is None:
                break
        except can.CanError as exc:
            errors += 1
            log.warning("discarding queued frames: %s", exc)
            continue
        n += 1
    return n


def refuse_other_plant(
    bus: can.BusABC,
    codec: Codec,
    *,
    listen_s: float = PLANT_LISTEN_S,
    channel: str | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> None:
    """Listen ``listen_s`` wall seconds before the emulator's first frame; raise
    :class:`BusError` if another plant broadcasts on the bus (a ghost emulator of an
    earlier run, a second rig on the same bus, a real plant): two plants would mix their
    temperatures into one loop.  Frames of other kinds read meanwhile are dropped: the
    controller sends nothing before the plant's first temperatures."""
    import can

    ids = {codec.frame_id(n): n for n in PLANT_FRAMES}
    seen: dict[str, int] = {}
    control_start: float | None = None
    deadline = clock() + listen_s
    while (left := deadline - clock()) > 0:
        try:
            msg = bus.recv(timeout=left)
        except can.CanError as exc:  # an error the socket kept (the interface was down)
            log.warning("listening for another plant: %s", exc)
            continue
        if msg is None:
            break
        name = ids.get(msg.arbitration_id)
        if name is None or msg.is_error_frame or msg.is_remote_frame:
            continue
        seen[name] = seen.get(name, 0) + 1
        if name == "PlantSession":
            with contextlib.suppress(Exception):
                control_start = float(codec.decode_unchecked(msg).signals["ControlStart"])
    if not seen:
        return
    what = ", ".join(f"{n} {name}" for name, n in sorted(seen.items(), key=lambda kv: -kv[1]))
    where = f" on {channel}" if channel else ""
    since = f" (its control started at t={control_start:g} s)" if control_start else ""
    raise BusError(
        f"another plant is broadcasting{where}: {what} frame(s) in {listen_s:g} s before "
        f"this emulator sent any{since}.  A ghost emulator of an earlier run, or a second "
        "rig on the same bus; stop it (`pgrep -af 'hil.* emulator'`) or use another channel"
    )
