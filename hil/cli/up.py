"""``hil up``: the whole rig in one command (see :mod:`hil.rig.up`).

Validates every file first (rig, scenario, DBC, Zenoh configuration, the design's
feasibility) and starts nothing if any is wrong.  Then starts the recorder (with
``--record``), the plant emulator and the controller (``--controller
builtin|embedded|none``, or your own program with ``--controller-cmd``) as separate
processes and supervises them: a child that dies ends the run, the others are stopped cleanly,
and the exit status says so.  At the end, the metrics of ``hil review`` computed
from the recording.

``--bus auto`` uses native SocketCAN vcan0 where the kernel has it (creating it if
permitted), and otherwise runs the rig inside ``hil sandbox``: the daemons in the
guest, the recorder on the host over a link into it where one can be made
(``--recorder``), so that it has a CPU of its own.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hil.cli._options import add_config_option
from hil.cli._zenoh import add_zenoh_option
from hil.rig.options import NATIVE_SPEED, SANDBOX_SPEED
from hil.rig.pace import speed_arg


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "up",
        help="run the whole rig (emulator, controller, recorder)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_config_option(p)
    p.add_argument(
        "--scenario",
        default="paper-set2",
        metavar="NAME_OR_PATH",
        help="scenario name (config/scenarios/NAME.toml) or file (default paper-set2)",
    )
    p.add_argument(
        "--speed",
        type=speed_arg,
        default=None,
        metavar="N|auto",
        help=f"simulated seconds per wall second (default {NATIVE_SPEED:g} on native "
        f"vcan, {SANDBOX_SPEED:g} in the sandbox, whose single emulated CPU "
        "sustains less, 1 on a real CAN interface); auto: the highest this machine "
        "is measured to sustain",
    )
    p.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="simulated seconds of control (default: the scenario's duration_s)",
    )
    p.add_argument("--record", type=Path, metavar="FILE.rrd", help="record the run to Rerun")
    p.add_argument("--live", action="store_true", help="also show the recording live")
    p.add_argument(
        "--no-footer",
        dest="footer",
        action="store_false",
        default=None,
        help="record without the footer (the chunk index the recorder keeps in "
        "memory until the end): for long runs; default telemetry.record_footer",
    )
    p.add_argument(
        "--tap",
        action="store_true",
        help="also run the passive bus tap (decoded frames into the recording, "
        "raw trace to <run-dir>/bus.log)",
    )
    p.add_argument(
        "--bus",
        choices=["auto", "native", "sandbox"],
        default="auto",
        help="native (the channel on this kernel: vcan or a real interface), the UML "
        "sandbox, or auto (native where the kernel has the channel or can make a vcan)",
    )
    p.add_argument(
        "--recorder",
        choices=["auto", "guest", "host"],
        default="auto",
        help="in the sandbox, where the recorder runs: on the host, on a CPU "
        "of its own, over a link into the guest (auto: where a link device can "
        "be made and no kill_recorder fault is asked for), or in the guest "
        "beside the loop",
    )
    p.add_argument("--recorder-outside", action="store_true", help=argparse.SUPPRESS)
    p.add_argument(
        "--channel",
        default=None,
        help="CAN channel (default: the rig file's [bus], then python-can's can.conf or "
        "CAN_CHANNEL, then vcan0)",
    )
    add_zenoh_option(p)
    add_controller_options(p)
    p.add_argument("--force", action="store_true", help="run an infeasible design anyway")
    p.add_argument(
        "--run-dir",
        type=Path,
        metavar="DIR",
        help="where logs and summaries go (default out/runs/<time>-<scenario>)",
    )
    p.add_argument("--json", action="store_true", help="print the final report as JSON")
    p.add_argument(
        "--no-review",
        action="store_true",
        help="skip the review of the recording at the end (a long run's recording "
        "takes memory and minutes to review; `hil review` does it later)",
    )
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND:START:DUR[:k=v,...]",
        help="inject a fault (repeatable), in simulated s from the plant's "
        "ControlStart; added to the scenario's [[faults]].  kill_controller / "
        "kill_emulator / kill_recorder / kill_tap (SIGKILL at START, restarted "
        "at START+DUR) and babble "
        "(a `hil babble` process) are done here, the rest by the daemons",
    )
    p.set_defaults(func=run)


def add_controller_options(p: argparse.ArgumentParser) -> None:
    """``--controller`` and ``--controller-cmd`` (also ``hil campaign``'s and ``hil soak``'s)."""
    from hil.rig.options import CONTROLLER_KINDS

    p.add_argument(
        "--controller",
        choices=CONTROLLER_KINDS,
        default="builtin",
        help="who controls the plant: builtin (hil controller, the default), embedded "
        "(the C reference controller), none (no controller is started: the plant holds "
        "until a node sends HeatCmd, e.g. an ECU or a program started by hand)",
    )
    p.add_argument(
        "--controller-cmd",
        default=None,
        metavar='"CMD ARGS..."',
        help="start your own program as the controller, supervised like the built-in "
        "one; it gets KILN_HIL_CHANNEL, _INTERFACE, _SPEED, _SCENARIO, _DBC, _RIG, "
        "_DURATION_S, _READY_FILE in its environment and must speak the DBC "
        "(docs/controllers.md).  Any controller but the built-in one is judged on the "
        "wire: the tap runs",
    )


def controller_args(args: argparse.Namespace, *, what: str) -> tuple[str, ...]:
    """``hil up``'s arguments for the controller of ``args`` (``hil campaign``'s and
    ``hil soak``'s runs), checked now: a ConfigError naming a bad one; ``none`` is
    refused (``what`` needs a controller that ``hil up`` starts)."""
    from hil.errors import ConfigError
    from hil.rig.commands import controller_cmd_argv

    cmd = getattr(args, "controller_cmd", None)
    kind = getattr(args, "controller", "builtin")
    if cmd is not None:
        if kind != "builtin":
            raise ConfigError(
                f"--controller-cmd {cmd!r} with --controller {kind}: give one of them"
            )
        controller_cmd_argv(cmd)
        return ("--controller-cmd", cmd)
    if kind == "none":
        raise ConfigError(
            f"--controller none: {what} needs a controller that hil up starts "
            "(builtin, embedded or --controller-cmd CMD)"
        )
    return () if kind == "builtin" else ("--controller", kind)


def run(args: argparse.Namespace) -> int:
    from hil.rig.options import UpOptions
    from hil.rig.report import render_report
    from hil.rig.up import up

    result = up(UpOptions.from_namespace(args, argv=sys.argv[1:]))
    if result.report is not None:
        print(render_report(result.report, as_json=args.json))
    if result.failure:
        print(f"error: {result.failure}", file=sys.stderr)
    return result.exit_code
