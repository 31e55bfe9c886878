"""The rerun command-line tool: where its binary is, and ``rerun rrd verify`` of a file.

Shared by the recorder's live viewer, ``hil review --open`` and the studies that
check a run's recording, so that none of them reaches into another's command module.

A recording is written under a partial name (:func:`partial_path`, ``F.rrd.partial``)
and given its own name by :func:`commit_recording` only once it is complete and
``rerun rrd verify`` passes: a recorder that was killed, or whose disk filled, leaves a
file that says it is partial, never a broken ``F.rrd``.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

#: What a recording is called until it is complete and verified.
PARTIAL_SUFFIX = ".partial"
#: Wall s ``rerun rrd verify`` may take on one file (an hour's recording takes ~1 min).
VERIFY_TIMEOUT_S = 300.0


def rerun_cli() -> str:
    """The rerun binary itself (the venv's ``rerun`` script would only wrap it in a child):
    ``$RERUN_CLI_PATH``, else the ``rerun_cli`` package's, else the one beside this
    Python, else the one on ``PATH``."""
    if os.environ.get("RERUN_CLI_PATH"):
        return os.environ["RERUN_CLI_PATH"]
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.submodule_search_locations:
        exe = Path(next(iter(spec.submodule_search_locations))) / "rerun"
        if exe.exists():
            return str(exe)
    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.exists() else (shutil.which("rerun") or "rerun")


def rrd_verify(rrd: Path, *, footer: bool = True) -> tuple[bool, str]:
    """``rerun rrd verify``: (passed, its last line).  ``footer`` False: a recording made
    without its footer (``hil up --no-footer``), whose chunks are checked all the same."""
    if not rrd.exists():
        return False, "no recording"
    argv = [rerun_cli(), "rrd", "verify", *([] if footer else ["--check-footers=false"]), str(rrd)]
    try:
        res = subprocess.run(
            argv,
            capture_output=True,
            text=True,
            timeout=VERIFY_TIMEOUT_S,
            check=False,
            stdin=subprocess.DEVNULL,
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        return False, str(exc)
    text = (res.stdout + res.stderr).strip().splitlines()
    return res.returncode == 0, text[-1] if text else ""


def partial_path(out: Path) -> Path:
    """Where the recording ``out`` is written until it is complete: ``out.partial``."""
    return out.with_name(out.name + PARTIAL_SUFFIX)


def commit_recording(out: Path, *, footer: bool = True) -> tuple[bool, str]:
    """Verify the complete recording at :func:`partial_path` (``out``) and rename it to
    ``out``, synced: (committed, why not).  A file that fails the check keeps its partial
    name, so that no one takes it for a whole recording."""
    part = partial_path(out)
    ok, line = rrd_verify(part, footer=footer)
    if not ok:
        return False, f"{part} failed `rerun rrd verify` ({line}): left under its partial name"
    fd = os.open(part, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(part, out)
    fsync_dir(out.parent)
    return True, ""


def fsync_dir(directory: Path) -> None:
    """Sync a directory, so that a rename in it survives a crash (best effort)."""
    try:
        fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
