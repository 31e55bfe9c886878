"""What the ``hil up`` vcan tests share: one ``hil up`` run and its files, the rig file,
the rates they check, load reports."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.config.schema import load_rig
from hil.errors import EXIT_INVALID
from hil.protocol.enums import CtrlState
from tests.support import rigproc

ROOT = rigproc.ROOT
RIG = load_rig()
RATE_HZ = RIG.telemetry.state_rate_hz  # 50 sim-Hz: plant/state and controller/state
STEP = RIG.emulator.step_s  # the plant's tick
RUNNING = CtrlState.RUNNING  # controller/state/state while controlling
RERUN = Path(sys.executable).with_name("rerun")
ENV = {**os.environ, "CI": "1"}  # rerun: no analytics
skipped = rigproc.skipped_share
#: `hil up`'s own speed-up in the sandbox: its one emulated CPU carries every process.
SPEED = 2.0


@dataclass
class UpRun:
    """One ``hil up`` run: its command, exit status, output and run directory."""

    argv: list[str]
    rc: int
    stdout: str
    stderr: str
    run_dir: Path
    rrd: Path | None = None

    @property
    def report(self) -> dict[str, Any]:
        """The report ``--json`` printed (with the review), else report.json (without)."""
        if self.stdout.strip().startswith("{"):
            return json.loads(self.stdout)
        f = self.run_dir / "report.json"
        assert f.exists(), f"no report on stdout nor {f}; {self.why()}"
        return json.loads(f.read_text())

    def summary(self, name: str) -> dict[str, Any]:
        f = self.run_dir / f"{name}.json"
        assert f.exists(), f"no {f}; {self.why()}"
        return json.loads(f.read_text())

    def trace(self) -> dict[str, Any]:
        return load_trace(self.run_dir / "emulator-trace.npz")

    def starved(self) -> str | None:
        """Why the run says nothing because the guest was starved (for rigproc.unstarved):
        hil up's own INVALID verdict (exit 6: its pace check or the run's validity), or
        rigproc.starved on its summaries; None when they are missing (the tests then
        fail on that)."""
        if self.rc == EXIT_INVALID:
            f = self.run_dir / "report.json"
            reasons = (
                json.loads(f.read_text()).get("validity", {}).get("reasons") if f.exists() else None
            )
            return f"hil up INVALID: {reasons or self.stderr.strip().splitlines()[-1:]}"
        files = [
            self.run_dir / f
            for f in ("emulator.json", "controller.json", "controller.events.jsonl")
        ]
        if not all(f.exists() for f in files):
            return None
        emu, ctl = (json.loads(f.read_text()) for f in files[:2])
        return rigproc.starved(emu, ctl, files[2])

    def why(self) -> str:
        """The command, its exit, how loaded the rig was, and the logs' tails."""
        tail = "\n".join(self.stderr.splitlines()[-15:])
        logs = []
        for name, n in (("recorder", 12), ("emulator", 8)):
            f = self.run_dir / f"{name}.log"
            if f.exists():
                text = "\n".join(f.read_text(errors="replace").splitlines()[-n:])
                logs.append(f"--- {name}.log tail ---\n{text}")
        return (
            f"`{' '.join(self.argv)}` exit {self.rc}; {load_report(self.run_dir)}\n"
            f"--- stderr tail ---\n{tail}\n" + "\n".join(logs)
        )


def up_argv(run_dir: Path, *args: str, speed: float = SPEED) -> list[str]:
    """``python -m hil.cli up --bus native --speed S --run-dir D ARGS``."""
    return [
        sys.executable,
        "-m",
        "hil.cli",
        "up",
        "--bus",
        "native",
        "--speed",
        str(speed),
        "--run-dir",
        str(run_dir),
        *args,
    ]


def hil_up(
    run_dir: Path,
    *args: str,
    duration: float | None = None,
    speed: float = SPEED,
    rrd: Path | None = None,
    slack_s: float = 240.0,
) -> UpRun:
    """``hil up`` to its end (``--duration`` when given), within duration / speed +
    ``slack_s`` of wall time."""
    more = ["--duration", str(duration)] if duration is not None else []
    argv = up_argv(run_dir, *more, *args, speed=speed)
    timeout = (duration or 0.0) / speed + slack_s
    out = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, env=ENV, timeout=timeout)
    return UpRun(argv, out.returncode, out.stdout, out.stderr, run_dir, rrd)


def load_trace(path: Path) -> dict[str, Any]:
    """The emulator's trace file as numpy arrays (``control_start`` a float)."""
    assert path.exists(), f"no emulator trace {path}"
    with np.load(path) as z:
        tr = {k: z[k] for k in z.files}
    tr["control_start"] = float(tr["control_start"])
    return tr


def load_report(run_dir: Path) -> str:
    """How loaded a run was, from the summaries in its directory (for failure messages)."""
    parts = []
    for name in ("emulator", "controller"):
        f = run_dir / f"{name}.json"
        if f.exists():
            s = json.loads(f.read_text())
            parts.append(f"{name} skipped {skipped(s):.0%} of {s['cycles'] + s['overruns']} cycles")
            if name == "emulator":
                parts.append(
                    f"plant watchdog tripped {s['watchdog_trips']}x (once at the "
                    "end is the stopped controller; more: it stalled > 1 s sim)"
                )
    events = run_dir / "controller.events.jsonl"
    if events.exists():
        parts.append(f"{rigproc.safe_episodes(events)} stale (SAFE) episodes")
    if not parts:
        return "rig load: unknown (no summaries)"
    return (
        "rig load: " + ", ".join(parts) + " (other sandboxes running at the same time "
        "overload the single guest CPU)"
    )


def need_vcan() -> None:
    """For module-scoped fixtures (the tests using them carry the vcan marker)."""
    from tests.support.vcan import vcan_present

    if not vcan_present():
        pytest.skip("needs vcan0")


def daemons_load(
    es: dict[str, Any], cs: dict[str, Any], ctl_events: rigproc.ControllerEvents
) -> str:
    return (
        f"rig load: emulator skipped {skipped(es):.0%}, controller {skipped(cs):.0%} of "
        f"their cycles, {rigproc.safe_episodes(ctl_events)} stale (SAFE) episodes, plant "
        f"watchdog tripped {es['watchdog_trips']}x (once at the end is the stopped "
        "controller); other sandboxes running at the same time overload the guest CPU"
    )


def rrd_verify(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(RERUN), "rrd", "verify", str(path)],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=300,
    )


#: How far a stream's sample count may be from the publishing cycles that ran.
STATE_TOL = 0.10


def rate_check(
    name: str, n: int, span: float, rate: float, expected: float, why: str, tol: float = STATE_TOL
) -> str:
    """``n`` samples over ``span`` s: never above the documented rate, and ``expected``
    (the publishing cycles that ran) within ``tol``."""
    msg = (
        f"{name}: {n} samples over {span:.2f} s (sim) = {n / span:.2f}/s; documented "
        f"{rate:g}/s on the cycles that run: expected {expected:.0f}"
    )
    assert n <= rate * span * 1.01 + 2, f"{msg}; {why}"
    assert abs(n - expected) <= tol * expected + 2, f"{msg}; {why}"
    return msg


def publishing_ticks(tr: dict[str, Any]) -> np.ndarray:
    """The trace's ticks that published plant/state (every ``1 / (state_rate_hz x step)``-th
    tick index; a tick skipped by an overrun publishes nothing)."""
    every = round(1.0 / (RATE_HZ * STEP))
    idx = np.rint(tr["t"] / STEP).astype(int)
    return tr["t"][idx % every == 0]


def plant_state_check(name: str, tp: np.ndarray, tr: dict[str, Any], why: str) -> str:
    """plant/state samples against the emulator's trace, which has every tick that ran:
    the plant publishes on every ``1 / (state_rate_hz x step)``-th tick index, so over the
    samples' span the recording has exactly those ticks of the trace (a tick skipped by
    an overrun publishes nothing), within 2 samples at the ends (0 lost)."""
    pub = publishing_ticks(tr)
    pub = pub[(pub >= tp[0] - 1e-6) & (pub <= tp[-1] + 1e-6)]
    share = pub.size / (RATE_HZ * (tp[-1] - tp[0]))
    msg = rate_check(
        name,
        tp.size,
        tp[-1] - tp[0],
        RATE_HZ,
        pub.size,
        f"{share:.0%} of the publishing ticks ran; {why}",
        tol=0.0,
    )
    return f"{msg} ({share:.0%} of the publishing ticks ran)"
