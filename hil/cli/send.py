"""``hil send``: the operator node from the command line.

    hil send SetPoints dT1_ref=600 dT2_ref=700     # override the scenario's references
    hil send FollowScenario                        # release the override
    hil send ResetInterlock                        # PlantCommand Command=reset_interlock
    hil send SetPoints dT1_ref=600 dT2_ref=700 --for 5   # at its DBC cycle time, 5 s
    hil send --list                                # the operator's messages and signals

Values are physical (in the DBC's units) or a value-table name, checked against the
DBC.  E2E (CRC and rolling counter) is filled in by the rig's encoder; the counter of
each message goes on across invocations (a state file, see ``--state``).  The bus is
the rig file's ``[bus]``, ``--interface``/``--channel`` override it.

SetPoints and PlantCommand are privileged: with a key (``--key FILE``, else the rig
file's ``security.key_file``) each frame is followed by its authenticator frame
(SetPointsAuth, PlantCommandAuth); without one they are sent bare only when the rig
file allows unauthenticated ones (``security.allow_unauthenticated``, a lab bench).
"""

from __future__ import annotations

import argparse
import logging
import math
from pathlib import Path
from typing import TYPE_CHECKING

from hil.cli._options import add_config_option

if TYPE_CHECKING:
    from hil.config.security import SecuritySection
    from hil.protocol.codec import Codec
    from hil.runtime.secure import Signer

log = logging.getLogger("hil.send")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "send",
        help="send an operator frame (SetPoints, PlantCommand, ...) with E2E",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "message",
        nargs="?",
        metavar="MESSAGE",
        help="a DBC message the OPERATOR node sends, or a shortcut "
        "(ResetInterlock, ResetWatchdog, FollowScenario)",
    )
    p.add_argument(
        "signals", nargs="*", metavar="SIGNAL=VALUE", help="signal values (physical or by name)"
    )
    add_config_option(p)
    p.add_argument("--interface", help="python-can interface (overrides the rig file)")
    p.add_argument("--channel", help="python-can channel (overrides the rig file)")
    rep = p.add_mutually_exclusive_group()
    rep.add_argument(
        "--repeat", type=int, metavar="N", help="send N frames, one per cycle (see --period)"
    )
    rep.add_argument(
        "--for",
        dest="for_s",
        type=float,
        metavar="S",
        help="send for S simulated seconds, one frame per cycle (see --period)",
    )
    p.add_argument(
        "--period",
        type=float,
        metavar="S",
        help="the cycle in simulated seconds (default the message's GenMsgCycleTime)",
    )
    p.add_argument(
        "--speed",
        type=float,
        default=1.0,
        metavar="N",
        help="the rig's speed-up: a cycle of S simulated seconds is S/N wall seconds (default 1)",
    )
    p.add_argument(
        "--counter",
        type=int,
        metavar="N",
        help="start from this E2E counter (0..14) instead of the stored one",
    )
    p.add_argument(
        "--state",
        type=Path,
        metavar="FILE.json",
        help="the counter state file (default $KILN_HIL_STATE_DIR/counters.json, else "
        "$XDG_STATE_HOME/kiln-hil/counters.json, else ~/.local/state/kiln-hil/counters.json)",
    )
    p.add_argument(
        "--key",
        type=Path,
        metavar="FILE",
        help="the AES-128 key (16 bytes or 32 hex digits, mode 600) that authenticates "
        "SetPoints/PlantCommand (default the rig file's security.key_file)",
    )
    p.add_argument("--force", action="store_true", help="send a message another node owns (a test)")
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="print the frame(s) as cansend takes them; send nothing, keep the counter",
    )
    p.add_argument(
        "--list", action="store_true", help="list the operator's messages and their signals"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.config.dbc import load_codec
    from hil.config.schema import load_rig
    from hil.errors import ConfigError
    from hil.protocol.e2e import COUNTER_MAX
    from hil.runtime import operator
    from hil.runtime.counters import CounterStore
    from hil.runtime.process import StopFlag
    from hil.runtime.sender import Sent, cansend_text, send_frames

    rig = load_rig(args.config)
    codec = load_codec(rig, args.config)
    if args.list:
        print(listing(codec))
        return 0
    if not args.message:
        raise ConfigError("send: name a message (hil send --list shows them)")
    if not (args.speed > 0 and math.isfinite(args.speed)):
        raise ConfigError(f"--speed: {args.speed} must be > 0")
    if args.counter is not None and not 0 <= args.counter <= COUNTER_MAX:
        raise ConfigError(f"--counter: {args.counter} outside [0, {COUNTER_MAX}]")
    frame = operator.build(
        codec,
        args.message,
        operator.parse_assignments(args.message, args.signals),
        force=args.force,
    )
    signer = make_signer(frame.name, codec, rig.security, args.key)
    count, period = schedule(frame.name, frame.frame.cycle_time_s, frame.frame.send_type, args)
    wall_period = period / args.speed
    # The counters are kept per bus: the interface and channel the bus opens with
    # (the options, the rig file, then python-can's own configuration).
    from hil.runtime.canconfig import resolve_config

    cfg = resolve_config(interface=args.interface, channel=args.channel, options=rig.bus.options())
    bus_key = f"{cfg.interface}:{cfg.channel}"
    store = CounterStore(args.state)
    stop = StopFlag().install()
    fid = codec.frame_id(frame.name)

    def report(s: Sent) -> None:
        what = "would send" if args.dry_run else "sent"
        auth = ""
        if signer is not None and s.auth is not None:
            aid = codec.frame_id(signer.auth_frame)
            auth = f" + {signer.auth_frame} {cansend_text(aid, s.auth)} counter {s.auth_counter}"
        print(
            f"{what} {frame.name} {cansend_text(fid, s.data)} counter {s.counter}{auth}: "
            f"{frame.describe()}",
            flush=True,
        )

    with store.locked():
        bus = None
        if not args.dry_run:
            from hil.runtime.bus import open_bus

            bus = open_bus(
                interface=args.interface, channel=args.channel, options=rig.bus.options()
            )
        try:
            sent = send_frames(
                bus,
                codec,
                frame,
                store=store,
                bus_key=bus_key,
                count=count,
                period_s=wall_period,
                counter=args.counter,
                wait=stop.wait,
                on_sent=report if count == 1 or args.dry_run else lambda s: None,
                signer=signer,
            )
        finally:
            if bus is not None:
                bus.shutdown()
    if count > 1 and not args.dry_run and sent:
        auth = f" (each with its {signer.auth_frame})" if signer is not None else ""
        print(
            f"sent {len(sent)} x {frame.name}{auth} every {wall_period:g} s (wall), counters "
            f"{sent[0].counter}..{sent[-1].counter}: {frame.describe()}"
        )
    return stop.exit_code


def make_signer(
    name: str, codec: Codec, security: SecuritySection, key: Path | None
) -> Signer | None:
    """The signer for privileged frame ``name`` (None: sent without an authenticator,
    which only a rig that allows unauthenticated ones takes); a ConfigError when the
    receivers would refuse what is sent."""
    from hil.errors import ConfigError
    from hil.runtime.operator import privileged
    from hil.runtime.secure import Signer, read_key, secured_pdus

    if name not in privileged(codec):
        if key is not None:
            raise ConfigError(f"--key: {name} is not a privileged frame (it has no authenticator)")
        return None
    path = key if key is not None else security.key_file
    if path is None:
        if security.allow_unauthenticated:
            return None
        raise ConfigError(
            f"{name} is a privileged frame and the rig file's [security] has no key_file and "
            "allow_unauthenticated false, so the daemons refuse it: give --key FILE (the rig's "
            "key), or set security.allow_unauthenticated = true on a lab bench"
        )
    return Signer(read_key(path), secured_pdus(codec)[name])


def schedule(
    name: str, cycle_s: float | None, send_type: str | None, args: argparse.Namespace
) -> tuple[int, float]:
    """(frames, period in simulated s) from --repeat / --for / --period and the DBC."""
    from hil.errors import ConfigError

    if args.repeat is None and args.for_s is None:
        return 1, 0.0
    if args.period is not None:
        if not (args.period > 0 and math.isfinite(args.period)):
            raise ConfigError(f"--period: {args.period} must be > 0")
        period = args.period
    elif cycle_s:
        period = cycle_s
    else:
        raise ConfigError(
            f"{name} has no cycle time in the DBC (GenMsgSendType {send_type or '-'}, "
            "GenMsgCycleTime 0): give --period S to repeat it"
        )
    if args.repeat is not None:
        if args.repeat < 1:
            raise ConfigError(f"--repeat: {args.repeat} must be at least 1")
        return args.repeat, period
    if not (args.for_s > 0 and math.isfinite(args.for_s)):
        raise ConfigError(f"--for: {args.for_s} must be > 0")
    return max(1, round(args.for_s / period)), period


def listing(codec) -> str:
    """The operator's messages, their cycle and signals with range or value table."""
    from hil.protocol.codec import counter_name, crc_name
    from hil.runtime import operator

    lines = []
    for f in operator.operator_messages(codec):
        cyc = f"every {f.cycle_time_s:g} s" if f.cycle_time_s else "on event"
        lines.append(f"{f.name} (0x{f.frame_id:03X}, {f.send_type or '-'}, {cyc})")
        for s in f.signals:
            if s.name in (crc_name(f.name), counter_name(f.name)):
                continue
            lines.append(f"  {s.name:<10} {operator.allowed(s)}  {s.comment}".rstrip())
        for k, v in operator.DEFAULTS.get(f.name, {}).items():
            lines.append(f"  (default {k}={v})")
    lines.append("shortcuts:")
    for k, (msg, sigs) in operator.SHORTCUTS.items():
        lines.append(f"  {k:<15} {msg} " + " ".join(f"{a}={b}" for a, b in sigs.items()))
    return "\n".join(lines)
