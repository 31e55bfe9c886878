"""``hil tap``: passive bus tap; decoded frames to Zenoh, the raw trace to a CAN log."""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from hil.cli._options import add_config_option, add_events_option, add_nice_option
from hil.cli._zenoh import add_zenoh_option
from hil.runtime.process import lower_priority

log = logging.getLogger("hil.runtime.tap")
#: The tap runs at nice +10 beside real-time daemons: its socket holds ~30 s of the bus
#: (a CAN frame costs about 1 kB of buffer in the kernel) while it waits for CPU.
RX_BUFFER_BYTES = 32 * 1024 * 1024


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "tap", help="passive bus tap (decode every frame, log the raw trace)", description=__doc__
    )
    add_config_option(p)
    p.add_argument("--interface", help="python-can interface (overrides the rig file)")
    p.add_argument("--channel", help="python-can channel (overrides the rig file)")
    p.add_argument(
        "--speed",
        type=float,
        default=1.0,
        metavar="N",
        help="the rig's speed-up, to put frames on the simulated timeline",
    )
    p.add_argument(
        "--log",
        type=Path,
        metavar="FILE.SUFFIX",
        help="write the raw trace, every frame marked received, in any format python-can "
        "writes, by suffix: .asc, .blf, .csv, .db, .log (candump), .mf4 (needs asammdf), "
        ".trc, .txt, and .gz of the text ones (.asc.gz, .log.gz, ...)",
    )
    p.add_argument(
        "--every",
        type=int,
        default=1,
        metavar="N",
        help="publish every Nth frame of each ID to Zenoh (the log keeps all)",
    )
    p.add_argument(
        "--cmd-period",
        type=float,
        default=None,
        metavar="S",
        help="the controller's nominal HeatCmd period in simulated s (the scenario's "
        "1/design.rate_hz; default the DBC's cycle time): on-wire timing is measured "
        "against it (the 'wire' stream and the summary)",
    )
    p.add_argument("--rig", dest="rig_name", metavar="NAME", help="rig name for telemetry")
    p.add_argument("--no-telemetry", action="store_true", help="do not publish over Zenoh")
    add_zenoh_option(p)
    p.add_argument("--wall-s", type=float, metavar="S", help="stop after S wall seconds")
    p.add_argument("--ready-file", type=Path, metavar="PATH", help="write this once tapping")
    p.add_argument("--summary", type=Path, metavar="FILE.json", help="counts here at exit")
    add_events_option(p, what="the telemetry's counts at its close (the 'telemetry' event)")
    add_nice_option(p)
    p.add_argument(
        "--standby",
        action="store_true",
        help="load everything, then wait for SIGUSR1 before opening the bus and "
        "the telemetry (hil up's kill_tap: a warm replacement)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    lower_priority(args.nice, "tap")  # first: threads started later inherit it
    import can

    from hil.cli._daemon import standby
    from hil.config.dbc import load_codec
    from hil.config.schema import load_rig
    from hil.runtime.bus import enlarge_rx_buffer, open_bus
    from hil.runtime.events import EventLog
    from hil.runtime.process import StopFlag, write_atomic, write_json
    from hil.runtime.tap import MarkReceived, Tap, check_log_path, open_log
    from hil.telemetry.connect import open_telemetry

    stop = StopFlag().install()
    rig = load_rig(args.config)
    if args.rig_name:
        rig = rig.model_copy(update={"rig": rig.rig.model_copy(update={"name": args.rig_name})})
    if args.log is not None:
        check_log_path(args.log)
    codec = load_codec(rig, args.config)
    if not standby(args, stop):
        return 0
    bus = open_bus(
        interface=args.interface or rig.bus.interface,
        channel=args.channel or rig.bus.channel,
        options=rig.bus.options(),
    )
    granted = enlarge_rx_buffer(bus, RX_BUFFER_BYTES)
    if granted is not None:
        log.info("tap: kernel receive buffer %d kB", granted // 1024)
    events = EventLog(args.events, source="tap")
    tel = (
        None
        if args.no_telemetry or not rig.telemetry.enabled
        else open_telemetry(rig, role="tap", source="bus", events=events)
    )
    tap = Tap(codec, tel, speed=args.speed, every=args.every, cmd_period_s=args.cmd_period)
    listeners: list[can.Listener] = [tap]
    writer = None
    if args.log is not None:
        writer = open_log(args.log)
        listeners.append(MarkReceived(writer))
    fanout = _Fanout(listeners)
    notifier = can.Notifier(bus, [fanout], timeout=0.05)
    if args.ready_file:
        write_atomic(args.ready_file, f"{time.time()}\n")
    log.info("tap ready on %s%s", bus.channel_info, f", logging to {args.log}" if args.log else "")
    t_end = time.monotonic() + args.wall_s if args.wall_s else None
    try:
        while not stop.wait(0.1):
            if t_end is not None and time.monotonic() >= t_end:
                break
    finally:
        notifier.stop()
        # Frames the kernel had already queued when the stop came were on the wire too
        # (on a busy CPU the tap lags its socket by a second or more): log them as well.
        _drain(bus, fanout, max_s=DRAIN_S)
        if writer is not None:
            writer.stop()
        tap.publish_wire()  # the whole run's on-wire timing, last
        if tel is not None:
            tel.close()
        events.close()
        bus.shutdown()
    summary = tap.summary()
    write_json(args.summary, summary)
    log.info("tap stopped: %d frames, verdicts %s", summary["frames"], summary["verdicts"])
    return stop.exit_code


#: wall s the tap drains its socket at the stop: short enough that, with the log's and
#: Zenoh's close after it, the tap ends within the 20 s `hil up` grants a child to stop,
#: also on a loaded guest after an hour-long soak (a longer drain gets it SIGKILLed)
DRAIN_S = 8.0


class _Fanout:
    """One listener for the Notifier passing each frame to the tap's listeners; its
    ``stop`` is a no-op, so the Notifier's stop leaves the log open for the drain."""

    def __init__(self, listeners: list) -> None:
        self.listeners = listeners

    def on_message_received(self, msg: object) -> None:
        for listener in self.listeners:
            listener.on_message_received(msg)

    __call__ = on_message_received  # what the Notifier calls

    def on_error(self, exc: Exception) -> None:
        """A failed receive (the interface down, ENETDOWN): logged, and the Notifier's
        thread goes on (without this it ends, and the tap logs nothing more)."""
        self.errors = getattr(self, "errors", 0) + 1
        if self.errors in (1, 100) or self.errors % 10000 == 0:
            log.warning("tap: receive failed (%d so far): %s", self.errors, exc)
        time.sleep(0.01)  # an interface that stays down: no busy loop

    def stop(self) -> None:
        pass


def _drain(bus: object, listener: _Fanout, *, max_s: float) -> int:
    """Hand what the socket still holds to ``listener`` (at most ``max_s`` wall seconds:
    the bus may still be busy); returns the number of frames."""
    n, end = 0, time.monotonic() + max_s
    while (msg := bus.recv(timeout=0.0)) is not None:  # type: ignore[attr-defined]
        listener.on_message_received(msg)
        n += 1
        if time.monotonic() >= end:
            log.warning(
                "tap: %d frames logged after the stop and still more queued after "
                "%g s: the log ends before the bus did",
                n,
                max_s,
            )
            return n
    if n:
        log.info("tap: %d frames still queued at the stop, logged", n)
    return n
