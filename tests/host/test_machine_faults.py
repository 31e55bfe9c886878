"""The machine's faults on this host: a run's live processes found by its run directory
(what a ``kill_up`` must leave none of), and a ``disk_full`` that refuses a real disk."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from hil.errors import HilError
from hil.rig.ghosts import run_processes
from hil.rig.machine_faults import Filler, error_line

SLEEPER = "import sys, time; time.sleep(60)"


def _spawn(argv_tail: list[str], *, cwd: Path, env: dict[str, str] | None = None):
    return subprocess.Popen(
        [sys.executable, "-c", SLEEPER, *argv_tail], cwd=cwd, env=env, stdin=subprocess.DEVNULL
    )


def test_run_processes_finds_the_runs_own_and_only_them(tmp_path: Path) -> None:
    run = tmp_path / "run"
    other = tmp_path / "run-other"  # a sibling whose name starts the same
    run.mkdir()
    other.mkdir()
    env = {**os.environ, "KILN_HIL_READY_FILE": str(run / "controller.ready")}
    procs = {
        "absolute": _spawn(["--ready-file", str(run / "emulator.ready")], cwd=tmp_path),
        "relative": _spawn(["--log=run/bus.log"], cwd=tmp_path),
        "environ": _spawn([], cwd=tmp_path, env=env),
        "sibling": _spawn(["--log", str(other / "bus.log")], cwd=tmp_path),
        "word": _spawn(["run"], cwd=tmp_path),
    }
    try:
        found = {int(p.split()[0]) for p in run_processes(run)}
        mine = {procs[k].pid for k in ("absolute", "relative", "environ")}
        assert mine <= found
        assert procs["sibling"].pid not in found and procs["word"].pid not in found
        assert os.getpid() not in found
        for k in ("absolute", "relative", "environ"):
            procs[k].kill()
            procs[k].wait()
        assert not {int(p.split()[0]) for p in run_processes(run)} & mine  # reaped: gone
    finally:
        for p in procs.values():
            p.kill()
            p.wait()


def test_disk_full_refuses_a_filesystem_with_room_and_writes_nothing(tmp_path: Path) -> None:
    f = Filler(tmp_path / "rec.rrd", max_free_mb=0.001)
    with pytest.raises(HilError, match=r"MB free, more than max_free_MB=0\.001: not filled"):
        f.fill()
    assert not f.path.exists() and f.written == 0


def test_error_line_is_the_last_error_of_a_log(tmp_path: Path) -> None:
    log = tmp_path / "x.log"
    log.write_text("INFO start\nerror: first\nerror: another plant is broadcasting\nbye\n")
    assert error_line(log) == "error: another plant is broadcasting"
    log.write_text("only a line\n")
    assert error_line(log) == "only a line"
    assert error_line(tmp_path / "none.log") == ""
