"""The live processes of one run: what is left of a ``hil up`` that died (a ``kill_up``
fault, a crash), found by its run directory.

Every child of ``hil up`` names a file in the run directory on its command line (its
ready file, log, events) or in its environment (``KILN_HIL_READY_FILE`` for a controller
of the user's), so a process that mentions the directory belongs to the run.
"""

from __future__ import annotations

import os
from pathlib import Path


def _inside(text: str, cwd: Path | None, run_dir: str) -> bool:
    value = text.split("=", 1)[1] if text.startswith("-") and "=" in text else text
    if not value:
        return False
    p = Path(value)
    if not p.is_absolute():
        if cwd is None or os.sep not in value:  # a word, not a path
            return False
        p = cwd / p
    path = os.path.normpath(p)
    return path == run_dir or path.startswith(run_dir + os.sep)


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] not in ("Z", "X")


def run_processes(run_dir: Path, *, proc: Path = Path("/proc")) -> list[str]:
    """The live processes (zombies left out, this one too) whose command line or
    environment names ``run_dir`` or a file in it, relative paths taken from each
    process's working directory, each as ``"PID ARGV..."`` (JSON-ready; the pid is
    its first word), by pid.  Processes of other users are seen by their command line
    only (their environment is not readable)."""
    target = os.path.normpath(run_dir.resolve())
    me = os.getpid()
    out: list[tuple[int, tuple[str, ...]]] = []
    for entry in proc.iterdir():
        if not entry.name.isdigit() or int(entry.name) == me:
            continue
        pid = int(entry.name)
        try:
            argv = tuple(
                a.decode(errors="replace")
                for a in (entry / "cmdline").read_bytes().split(b"\0")
                if a
            )
        except OSError:
            continue
        if not argv:  # a kernel thread
            continue
        try:
            cwd: Path | None = Path(os.readlink(entry / "cwd"))
        except OSError:
            cwd = None
        hit = any(_inside(a, cwd, target) for a in argv)
        if not hit:
            try:
                env = (entry / "environ").read_bytes().split(b"\0")
            except OSError:
                env = []
            hit = any(
                _inside(v.decode(errors="replace").partition("=")[2], cwd, target)
                for v in env
                if v.startswith(b"KILN_HIL_")
            )
        if hit and _alive(pid):
            out.append((pid, argv))
    return [f"{pid} {' '.join(argv)}" for pid, argv in sorted(out)]
