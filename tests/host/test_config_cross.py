"""A daemon started on its own (`hil controller`) refuses, before the bus opens, what
``hil up`` refuses: here a command limit beyond the DBC's range (the controller would
die at its first saturated cycle).  Exit 3, the key and the DBC's signal named.  (The
rig file's own cross-checks are in ``load_rig``, which every command uses:
tests/pure/test_cross_checks.py.)"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from hil.config.schema import SCENARIO_DIR
from hil.errors import EXIT_CONFIG

ROOT = Path(__file__).resolve().parents[2]


def edit(text: str, old: str, new: str) -> str:
    out, n = re.subn(old, new, text, count=1, flags=re.MULTILINE)
    assert n == 1, f"{old!r} not found: the shipped configuration changed"
    return out


def daemon(role: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "hil.cli", role, "--interface", "virtual", "--channel", "x",
         "--no-telemetry", "--duration", "1", *args],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def test_the_controller_refuses_a_command_limit_beyond_the_dbc(tmp_path: Path) -> None:
    sc = tmp_path / "sc.toml"
    text = (SCENARIO_DIR / "paper-set2.toml").read_text()
    sc.write_text(edit(text, r"^\[design\]$", "[design]\ncommand_limit_W = 5.0e6"))
    r = daemon("controller", "--scenario", str(sc))
    assert r.returncode == EXIT_CONFIG, r.stderr
    assert f"{sc}: key 'design.command_limit_W'" in r.stderr and "HeatCmd.Tf1_cmd" in r.stderr
    assert "Traceback" not in r.stderr
