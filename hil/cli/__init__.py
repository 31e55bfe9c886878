"""The ``hil`` command: one module per subcommand, each with ``add_parser`` and ``run``.

Nothing is imported at module level beyond argparse, so ``hil --help`` is fast
and has no side effects; a subcommand's module is imported only when used.
Errors derived from :class:`hil.errors.HilError` print one line ``error: ...``
and exit with the error's code; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

#: Subcommand name -> module under ``hil.cli`` (imported lazily).
SUBCOMMANDS: dict[str, str] = {
    "analyze": "analyze",
    "simulate": "simulate",
    "sweep": "sweep",
    "emulator": "emulator",
    "controller": "controller",
    "sandbox": "sandbox",
    "vcan": "vcan",
    "record": "record",
    "tap": "tap",
    "review": "review",
    "up": "up",
    "babble": "babble",
    "campaign": "campaign",
    "soak": "soak",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hil",
        description="kiln-hil: HIL rig for the MIMO sliding-mode kiln controller "
        "(Palmieri et al., Machines 2019).",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    parser.add_argument(
        "--log-level",
        default="INFO",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="logging level of the daemons (default INFO)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in SUBCOMMANDS.values():
        importlib.import_module(f"hil.cli.{module}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from hil.errors import HilError

    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, args.log_level),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    for noisy in ("matplotlib", "PIL", "can", "zenoh"):
        logging.getLogger(noisy).setLevel(max(logging.WARNING, logging.root.level))
    try:
        rc = args.func(args)
    except HilError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return 130
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
