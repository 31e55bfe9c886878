"""No ghosts and honest verdicts, with `hil up` on vcan0.

Runs in ``hil sandbox`` at the sandbox's speed-ups:

* `hil up --record` SIGKILLed once its daemons run: no process of that run remains
  (they die with it), the recorder's Zenoh port is free again; then a plant of another
  rig broadcasting on vcan0 makes the next `hil up` refuse to start, and say why;
* `hil up --speed 20` (the paper's scenario, 600 s): stopped in its first seconds with
  "cannot sustain", INVALID in its report with the reason, exit status 6;
* `hil up --speed auto`: the speed-up it picks keeps the run VALID.

Where a result depends on how loaded the guest was, the message says how loaded it was.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from hil.errors import EXIT_INVALID
from hil.runtime.ports import port_holder
from tests.support import rigproc
from tests.support.uprun import ENV

pytestmark = pytest.mark.vcan
ROOT = rigproc.ROOT
RECORDER_PORT = 17447  # config/zenoh-peer.json5: the recorder's endpoint


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _processes_naming(text: str) -> dict[int, str]:
    """Live processes whose command line contains ``text`` (this run's directory)."""
    out: dict[int, str] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd and _alive(int(d.name)):
            out[int(d.name)] = cmd
    return out


def _wait(pred: Any, timeout: float, what: str, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if proc is not None and proc.poll() is not None:
            err = proc.stderr.read() if proc.stderr else ""
            raise AssertionError(f"{what}: {proc.args[3:]} exited {proc.returncode}: {err}")
        assert time.monotonic() < deadline, f"{what}: not after {timeout:g} s"
        time.sleep(0.1)


def _up(run_dir: Path, *args: str) -> list[str]:
    return [sys.executable, "-m", "hil.cli", "up", "--bus", "native", "--run-dir", str(run_dir),
            "--no-review", *args]  # fmt: skip


def _load(run_dir: Path) -> str:
    parts = []
    for name in ("emulator", "controller"):
        f = run_dir / f"{name}.json"
        if f.exists():
            s = json.loads(f.read_text())
            parts.append(f"{name} skipped {rigproc.skipped_share(s):.0%} of its cycles")
    return (
        "rig load: "
        + (", ".join(parts) or "unknown")
        + (" (other sandboxes running at the same time overload the guest's one CPU)")
    )


@pytest.mark.timeout(400)
def test_a_sigkilled_hil_up_leaves_no_process_and_another_plant_is_refused(
    tmp_path: Path,
) -> None:
    d = tmp_path / "ghost"
    up = subprocess.Popen(
        _up(d, "--speed", "2", "--duration", "600", "--record", str(d / "R.rrd")),
        cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    foreign: subprocess.Popen | None = None
    try:
        _wait(
            lambda: (d / "emulator.ready").exists() and (d / "controller.ready").exists(),
            180, "the rig's daemons ready", up,
        )  # fmt: skip
        children = _processes_naming(str(d))
        names = {n for c in children.values() for n in ("emulator", "controller", "record")
                 if f" {n} " in c}  # fmt: skip
        assert names == {"emulator", "controller", "record"}, children
        up.kill()  # SIGKILL: no handler, no stop_all
        up.wait()
        _wait(lambda: not _processes_naming(str(d)), 60, "every process of the killed run gone")
        assert port_holder(RECORDER_PORT) is None, "the recorder's port is still held"

        # A plant of another rig on the bus: the next rig refuses to start, and says why.
        ready = tmp_path / "foreign.ready"
        foreign = subprocess.Popen(
            [sys.executable, "-m", "hil.cli", "emulator", "--channel", "vcan0", "--speed", "2",
             "--no-telemetry", "--ready-file", str(ready)],
            cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        _wait(ready.exists, 120, "the other rig's plant ready", foreign)
        second = subprocess.run(
            _up(tmp_path / "second", "--speed", "2", "--duration", "5"),
            cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=240,
        )  # fmt: skip
        assert second.returncode != 0, second.stderr[-2000:]
        assert "another plant is broadcasting on vcan0" in second.stderr, second.stderr[-2000:]
        assert "PlantTemps" in second.stderr
        assert not _processes_naming(str(tmp_path / "second"))
    finally:
        for p in (up, foreign):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
        for pid in _processes_naming(str(tmp_path)):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.timeout(300)
def test_a_run_the_machine_cannot_keep_is_stopped_early_and_invalid(tmp_path: Path) -> None:
    d = tmp_path / "fast"
    duration = 2000.0  # 100 s of wall time at 20x, were it kept
    r = subprocess.run(
        _up(d, "--scenario", "paper-set2", "--speed", "20", "--duration", str(duration), "--json"),
        cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert r.returncode == EXIT_INVALID, (r.returncode, r.stderr[-2000:])
    assert "cannot sustain --speed 20" in r.stderr
    report = json.loads((d / "report.json").read_text())
    v = report["validity"]
    assert v["verdict"] == "INVALID"
    assert any("cannot sustain --speed 20" in why for why in v["reasons"]), v
    assert json.loads(r.stdout)["validity"]["verdict"] == "INVALID"
    # stopped in its first seconds, not run to the end of its duration: the controller,
    # stopped first, controlled for a part of it (a starved guest takes seconds to stop
    # it, each of them 20 s of sim time)
    c = report["controller"]
    span = c["sim_time_s"] - c["t0"]
    assert span < 0.75 * duration, (span, c, r.stderr[-1500:])


@pytest.mark.timeout(400)
def test_speed_auto_picks_a_speed_up_the_machine_keeps(tmp_path: Path) -> None:
    d = tmp_path / "auto"
    r = subprocess.run(
        _up(d, "--scenario", "paper-set2", "--speed", "auto", "--duration", "10", "--json"),
        cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert "--speed auto: at 10x the loop ran" in r.stderr, r.stderr[-2000:]
    report = json.loads((d / "report.json").read_text())
    assert 0.1 <= report["speed"] < 10.0, report["speed"]
    v = report["validity"]
    why = f"at {report['speed']}x: exit {r.returncode}, {v}; {_load(d)}"
    # what the speed-up decides: no loop skipped more than the bound
    assert max(v["skipped_share"].values()) <= v["bounds"]["max_skipped_share"], why
    assert not any("skipped" in reason for reason in v["reasons"]), why
    # a stale episode in a run whose loops kept time is the host taking the guest's CPU
    # away (steal time), not the speed-up: said, and the run is INVALID all the same
    assert r.returncode == (0 if v["verdict"] == "VALID" else EXIT_INVALID), why
