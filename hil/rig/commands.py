"""The command lines and files of a ``hil up`` run's children."""

from __future__ import annotations

import logging
import os
import shlex
import shutil
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from hil.rig.options import UpOptions

if TYPE_CHECKING:
    from hil.config.schema import Rig


def without(argv: list[str], *options: str) -> list[str]:
    """``argv`` less each of ``options`` (with its value, as ``--opt V`` or ``--opt=V``)."""
    out: list[str] = []
    skip = False
    for a in argv:
        if skip:
            skip = False
        elif a in options:
            skip = True
        elif not any(a.startswith(f"{o}=") for o in options):
            out.append(a)
    return out


def default_run_dir(scenario: str) -> Path:
    """``./out/runs/TIME-SCENARIO`` under the current directory (absolute)."""
    return Path.cwd() / "out" / "runs" / f"{time.strftime('%Y%m%d-%H%M%S')}-{scenario}"


def python_cli() -> list[str]:
    """This CLI as a child process, at this process's log level."""
    return [
        sys.executable,
        "-m",
        "hil.cli",
        "--log-level",
        logging.getLevelName(logging.root.level) if logging.root.level else "INFO",
    ]


def record_footer(rig: Rig, opts: UpOptions) -> bool:
    """Whether the recording ends with its footer: --no-footer, else the rig file's."""
    return rig.telemetry.record_footer if opts.footer is None else opts.footer


def record_flush_s(rig: Rig, *, live: bool) -> float:
    """The recorder's ``--flush-s``: the rig file's, at most 1 s with a live viewer."""
    from hil.recording.run import LIVE_FLUSH_S

    s = rig.telemetry.record_flush_s
    return min(s, LIVE_FLUSH_S) if live else s


def recorder_argv(py: list[str], rec: Path, rig: Rig, opts: UpOptions, run_dir: Path) -> list[str]:
    """``hil record`` for this run (without ``--zenoh``: the caller's)."""
    return [
        *py,
        "record",
        "--out",
        str(rec),
        "--rig",
        rig.rig.name,
        "--ready-file",
        str(run_dir / "recorder.ready"),
        "--events",
        str(run_dir / "recorder.events.jsonl"),
        "--flush-s",
        str(record_flush_s(rig, live=opts.live)),
        *(["--live"] if opts.live else []),
        *([] if record_footer(rig, opts) else ["--no-footer"]),
    ]


def scenario_path(name_or_path: str) -> Path:
    from hil.config.schema import resolve_scenario

    return resolve_scenario(name_or_path).resolve()


#: The environment every controller process ``hil up`` starts gets (the built-in one
#: too): all a controller of the user's needs besides the DBC (docs/controllers.md).
CONTROLLER_ENV = (
    "KILN_HIL_CHANNEL",
    "KILN_HIL_INTERFACE",
    "KILN_HIL_SPEED",
    "KILN_HIL_SCENARIO",
    "KILN_HIL_DBC",
    "KILN_HIL_RIG",
    "KILN_HIL_DURATION_S",
    "KILN_HIL_READY_FILE",
)


def controller_env(
    *,
    channel: str,
    interface: str,
    speed: float,
    scenario: Path,
    dbc: Path,
    rig_file: Path,
    duration: float | None,
    ready_file: Path,
) -> dict[str, str]:
    """This process's environment plus the ``KILN_HIL_*`` variables of a controller."""
    env = {
        **os.environ,
        "KILN_HIL_CHANNEL": channel,
        "KILN_HIL_INTERFACE": interface,
        "KILN_HIL_SPEED": f"{speed:g}",
        "KILN_HIL_SCENARIO": str(scenario.resolve()),
        "KILN_HIL_DBC": str(dbc.resolve()),
        "KILN_HIL_RIG": str(rig_file.resolve()),
        "KILN_HIL_READY_FILE": str(ready_file.resolve()),
    }
    if duration is not None:
        env["KILN_HIL_DURATION_S"] = f"{duration:g}"
    else:
        env.pop("KILN_HIL_DURATION_S", None)
    return env


def controller_cmd_argv(cmd: str) -> list[str]:
    """``--controller-cmd``'s command line split as a shell would, its program found (a
    path, or a name on PATH); a ConfigError naming the command otherwise."""
    from hil.errors import ConfigError

    try:
        argv = shlex.split(cmd)
    except ValueError as exc:
        raise ConfigError(f"--controller-cmd {cmd!r}: {exc}") from None
    if not argv:
        raise ConfigError("--controller-cmd: empty command")
    prog = argv[0]
    if os.sep in prog:
        p = Path(prog)
        if not p.is_file():
            raise ConfigError(f"--controller-cmd {cmd!r}: no program {prog} (no such file)")
        if not os.access(p, os.X_OK):
            raise ConfigError(f"--controller-cmd {cmd!r}: {prog} is not executable")
        return [os.path.abspath(p), *argv[1:]]  # not resolved: a venv's python is a link
    found = shutil.which(prog)
    if found is None:
        raise ConfigError(f"--controller-cmd {cmd!r}: no program {prog!r} on PATH")
    return [found, *argv[1:]]
