"""``hil embedded``: the embedded reference controller in C (docs/embedded.md).

``build`` compiles it (cached by a hash of its sources, the DBC and the compiler
flags) and prints the program's path; ``params`` writes the parameter file it reads,
from the validated scenario and rig configuration.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hil.cli._options import add_config_option


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "embedded",
        help="build the C reference controller, write its parameters",
        description=__doc__,
    )
    cmds = p.add_subparsers(dest="embedded_command", metavar="ACTION", required=True)
    b = cmds.add_parser("build", help="build kiln-ctrl (if not cached) and print its path")
    add_config_option(b)
    b.set_defaults(func=run_build)
    q = cmds.add_parser("params", help="write the parameter file of a scenario")
    add_config_option(q)
    q.add_argument(
        "--scenario", required=True, metavar="NAME_OR_PATH", help="a shipped scenario or a TOML"
    )
    q.add_argument("-o", "--out", type=Path, required=True, metavar="FILE", help="where to write")
    q.set_defaults(func=run_params)


def run_build(args: argparse.Namespace) -> int:
    from hil.config.schema import dbc_path, load_rig
    from hil.rig.embedded import build

    built = build(dbc_path(load_rig(args.config)))
    print(built.program)
    return 0


def run_params(args: argparse.Namespace) -> int:
    from hil.config.schema import load_rig, load_scenario
    from hil.rig.embedded import write_params

    path = write_params(load_scenario(args.scenario), load_rig(args.config), args.out)
    print(path)
    return 0
