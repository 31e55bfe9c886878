"""``hil babble``: a babbling node, flooding one CAN ID (fault injection).

Sends ``--frame`` (a DBC frame name or an 11-bit ID) back to back (or at
``--rate-hz``) with garbage (random bytes) or valid-looking data (correct CRC
and its own rolling counter, signals in range) until stopped or for ``--wall-s``
wall seconds (not ``--duration``, which is simulated seconds elsewhere: a babbler
knows no simulated time).  ``hil up`` starts one for each ``babble`` fault and stops it at
the fault's end.  Prints a JSON summary (frames sent, send errors) at exit.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

log = logging.getLogger("hil.babble")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("babble", help="flood one CAN ID (fault injection)", description=__doc__)
    p.add_argument(
        "--config",
        type=Path,
        metavar="RIG.toml",
        help="rig configuration: the bus and the DBC (default config/rig.toml)",
    )
    p.add_argument("--interface", help="python-can interface (overrides the rig file)")
    p.add_argument("--channel", help="python-can channel (overrides the rig file)")
    p.add_argument(
        "--frame",
        default="PlantTemps",
        help="DBC frame name or ID (0x100, 256) to flood (default PlantTemps)",
    )
    p.add_argument(
        "--data",
        choices=["garbage", "valid"],
        default="garbage",
        help="random bytes, or frames that pass the E2E check (default garbage)",
    )
    p.add_argument(
        "--rate-hz",
        type=float,
        default=0.0,
        metavar="HZ",
        help="frames per second (default 0: back to back)",
    )
    p.add_argument(
        "--wall-s",
        type=float,
        metavar="S",
        help="stop after S wall seconds (default: when stopped)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the random payloads (default 0)")
    p.add_argument(
        "--standby", action="store_true", help="open the bus, then wait for SIGUSR1 before babbling"
    )
    p.add_argument(
        "--ready-file",
        type=Path,
        metavar="PATH",
        help="write this file (the wall time) once babbling",
    )
    p.add_argument(
        "--summary",
        type=Path,
        metavar="FILE.json",
        help="write the counts (frames sent, send errors) here at exit",
    )
    p.set_defaults(func=run)


def _frame(text: str) -> str | int:
    try:
        return int(text, 0)
    except ValueError:
        return text


def run(args: argparse.Namespace) -> int:
    import time

    from hil.config.dbc import load_codec
    from hil.config.schema import load_rig
    from hil.errors import ConfigError
    from hil.runtime.bus import open_bus
    from hil.runtime.inject import babble, babble_frames
    from hil.runtime.process import StopFlag, write_atomic, write_json

    stop = StopFlag().install()
    rig = load_rig(args.config)
    codec = load_codec(rig, args.config)
    frame = _frame(args.frame)
    try:
        # A set-point injection: each frame overrides, with references the rig accepts
        # (below the plant's interlock), so that the attack is the references, not junk.
        inject = args.data == "valid" and frame in ("SetPoints", codec.frame_id("SetPoints"))
        top = 0.9 * rig.emulator.interlock_dT_K
        frames = babble_frames(
            codec,
            frame,
            args.data,
            seed=args.seed,
            fixed={"Override": 1} if inject else None,
            bounds={"dT1_ref": (0.0, top), "dT2_ref": (0.0, top)} if inject else None,
        )
    except (KeyError, ValueError) as exc:
        raise ConfigError(f"--frame {args.frame!r}: {exc}") from None
    if not args.rate_hz >= 0:
        raise ConfigError(f"--rate-hz {args.rate_hz}: must be >= 0")
    if args.wall_s is not None and not args.wall_s > 0:
        raise ConfigError(f"--wall-s {args.wall_s}: must be > 0")
    bus = open_bus(
        interface=args.interface or rig.bus.interface,
        channel=args.channel or rig.bus.channel,
        options=rig.bus.options(),
        extra={"can_filters": [{"can_id": 0x7FF, "can_mask": 0x7FF, "extended": True}]},
    )
    from hil.runtime.standby import stand_by

    if args.standby and not stand_by(args.ready_file, stop):
        bus.shutdown()
        return stop.exit_code
    if args.ready_file:
        write_atomic(args.ready_file, f"{time.time()}\n")
    log.info(
        "babbling on %s: frame %s, %s data, %s",
        bus.channel_info,
        args.frame,
        args.data,
        f"{args.rate_hz:g} Hz" if args.rate_hz else "back to back",
    )
    t0 = time.monotonic()
    try:
        sent, errors = babble(
            bus,
            frames,
            rate_hz=args.rate_hz,
            stop=stop,
            until=t0 + args.wall_s if args.wall_s else None,
        )
    finally:
        bus.shutdown()
    wall = time.monotonic() - t0
    summary = {
        "frame": args.frame,
        "data": args.data,
        "sent": sent,
        "send_errors": errors,
        "wall_s": wall,
        "rate_hz": sent / wall if wall > 0 else 0.0,
    }
    write_json(args.summary, summary)
    print(json.dumps(summary))
    log.info("babble stopped: %d frames in %.1f s (%d send errors)", sent, wall, errors)
    return stop.exit_code
