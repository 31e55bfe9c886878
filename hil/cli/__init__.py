"""The ``hil`` command: one module per subcommand, each with ``add_parser`` and ``run``.

The parser has no side effects.  Errors derived from :class:`hil.errors.HilError`
print one line ``error: ...`` and exit with the error's code (one per class of error:
:data:`hil.errors.EXIT_CODES`, listed in ``hil --help``); ``--debug`` shows the
traceback instead.  A reader that closes stdout early (``hil ... --json | head``) ends
the command quietly, as a closed pipe ends any Unix filter.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from typing import NoReturn

from hil import __version__
from hil.errors import EXIT_CODES, EXIT_SIGINT, EXIT_SIGPIPE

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
    "send": "send",
    "embedded": "embedded",
    "fmu": "fmu",
}


def exit_codes_epilog() -> str:
    """The exit codes as ``hil --help`` lists them."""
    rows = "\n".join(f"  {code:>3}  {meaning}" for code, meaning in EXIT_CODES.items())
    return f"exit status:\n{rows}"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hil",
        description="kiln-hil: HIL rig for the MIMO sliding-mode kiln controller "
        "(Palmieri et al., Machines 2019).",
        epilog=exit_codes_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--version", action="version", version=f"kiln-hil {__version__}", help="print the version"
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
    """Run one ``hil`` command; its exit status."""
    try:
        rc = _main(argv)
        sys.stdout.flush()  # here, not at exit: a closed pipe is caught below
    except BrokenPipeError:
        return _stdout_closed()
    return rc


def entry() -> NoReturn:
    """The ``hil`` console script and ``python -m hil.cli``: :func:`main`, then the end of
    the process."""
    rc = main()
    fmu = sys.modules.get("plant_emulator.fmu.load")
    if fmu is not None and fmu.python_fmu_loaded():
        # A pythonfmu FMU ran inside this interpreter and Python's finalization can abort
        # on the heap it leaves behind; every file is written by now, so end without it.
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    sys.exit(rc)


def _stdout_closed() -> int:
    """The reader of stdout went away: point stdout at /dev/null so that Python's own
    flush at exit finds nowhere to fail, and exit as a process killed by SIGPIPE does
    (what ``set -o pipefail`` sees from ``yes | head``)."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)
    return EXIT_SIGPIPE


def _main(argv: list[str] | None) -> int:
    from hil.cli._zenoh import use_zenoh_option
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
        use_zenoh_option(args)
        rc = args.func(args)
    except HilError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return EXIT_SIGINT
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    entry()
