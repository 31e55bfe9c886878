"""The whole rig on vcan0: controller and emulator as separate processes.

Closed loop against the offline model, the fail-safes (emulator gone → controller
SAFE; controller killed → plant watchdog; controller restarted → bumpless resume of
the scenario), and the infeasible design refused at start (forced, it runs unstable
with the plant kept safe: tests/vcan/test_up.py).  Runs in ``hil sandbox`` at --speed 2
with short durations; the bus is observed with a python-can listener in the test.  The
refusal needs no bus, but it is here with the rest of the rig's tests, so it runs with
the vcan tests (the folder decides the marker).
"""

from __future__ import annotations

import itertools
import subprocess
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from hil.analysis.feasibility import analyze
from hil.config.schema import load_rig, load_scenario
from hil.errors import EXIT_INFEASIBLE
from hil.protocol.codec import Codec
from hil.protocol.enums import CtrlState, FaultCode, PlantMode
from tests.support import rigproc
from tests.support.closed_loop import DaemonRun, closed_loop_check

CODEC = Codec()
RIG = load_rig()
SPEED = 2.0  # the single-CPU sandbox: at 4x a few % of cycles overrun even on a quiet machine
STEP = RIG.emulator.step_s
WATCHDOG = RIG.emulator.watchdog_timeout_s
STALE = RIG.controller.stale_timeout_s
T_CTRL = 0.01  # the scenarios' control period (100 Hz)
SLEW_STEP = RIG.controller.takeover_slew_W_per_s * T_CTRL  # 500 W per cycle
Q_W = 0.5  # the DBC's heat-flow resolution
SAFE, RUNNING = CtrlState.SAFE, CtrlState.RUNNING

Recorder = rigproc.BusRecorder


# ----------------------------------------------------------------------------- closed loop


@pytest.mark.vcan
def test_closed_loop_matches_the_offline_model(set1_no_peer: DaemonRun) -> None:
    """paper-set1, 80 s at 2x (the paper's runs are 200 s), against its offline twin
    (tests/support/closed_loop.py's bounds).  The run is tests/vcan/conftest.py's: each
    daemon with its telemetry on and no Zenoh peer, which
    tests/vcan/test_telemetry_isolation.py asserts on too.  paper-set2's closed loop is
    asserted on tests/vcan/test_up.py's recorded run."""
    r = set1_no_peer
    assert r.speed == SPEED, r.speed
    msg = closed_loop_check(r.trace, r.emu, r.ctl, "paper-set1", r.duration, r.load)
    print(f"\npaper-set1, {r.duration:g} s at {r.speed:g}x: {msg}")


# ----------------------------------------------------------------------------- faults


@dataclass
class FaultRun:
    rec: Recorder
    speed: float
    kill_wall: float  # time.time() at SIGKILL of the first controller
    c2_start_wall: float  # time.time() when the second controller was started
    emu_stop_wall: float  # time.time() at SIGTERM of the emulator
    emu_summary: dict[str, Any]
    trace: dict[str, Any]
    c2_summary: dict[str, Any]
    c2_states: list[dict[str, Any]]  # the second controller's "state" events
    c1_rc: int


@pytest.fixture(scope="module")
def fault_run(tmp_path_factory: pytest.TempPathFactory) -> FaultRun:
    """One sequence: emulator + controller → SIGKILL the controller (watchdog) → start
    a new one (resume) → SIGTERM the emulator (controller SAFE) → stop the controller."""
    from tests.support.vcan import VCAN, vcan_present

    if not vcan_present():
        pytest.skip("needs vcan0")  # the tests using it carry the vcan marker
    tmp = tmp_path_factory.mktemp("faults")
    common = ("--scenario", "paper-set1", "--speed", str(SPEED))
    rec = Recorder(VCAN, ("PlantTemps", "PlantStatus", "PlantSession", "HeatCmd", "CtrlStatus"))
    try:
        with rigproc.running("emulator", tmp, *common, trace=True, channel=VCAN) as emu:
            with rigproc.running("controller", tmp, *common, channel=VCAN) as c1:
                rec.wait_for("PlantStatus", lambda s: s["PlantMode"] == PlantMode.RUNNING, 0.0, 60)
                time.sleep(1.5)  # 6 s of control
                kill_wall = time.time()
                c1_rc = c1.kill()
            rec.wait_for(
                "PlantStatus", lambda s: s["PlantMode"] == PlantMode.WATCHDOG_TRIPPED, kill_wall, 30
            )
            c2_start = time.time()
            with rigproc.running("controller", tmp, *common, channel=VCAN) as c2:
                rec.wait_for(
                    "PlantStatus", lambda s: s["PlantMode"] == PlantMode.RUNNING, c2_start, 60
                )
                time.sleep(2.0)  # 8 s of control by the new controller
                emu_stop = time.time()
                emu_summary = emu.stop()
                rec.wait_for("CtrlStatus", lambda s: s["State"] == SAFE, emu_stop, 30)
                time.sleep(0.3)
                c2_summary = c2.stop()
                c2_states = c2.events("state")
            trace = emu.trace()
    finally:
        rec.close()
    return FaultRun(
        rec=rec,
        speed=SPEED,
        kill_wall=kill_wall,
        c2_start_wall=c2_start,
        emu_stop_wall=emu_stop,
        emu_summary=emu_summary,
        trace=trace,
        c2_summary=c2_summary,
        c2_states=c2_states,
        c1_rc=c1_rc,
    )


@pytest.mark.vcan
def test_controller_killed_the_plant_watchdog_cuts_the_heat(fault_run: FaultRun) -> None:
    f = fault_run
    assert f.c1_rc == -9
    cmds = f.rec.decoded("HeatCmd")
    last_cmd = max(ts for ts, s in cmds if ts < f.kill_wall)
    status = f.rec.decoded("PlantStatus", last_cmd)
    trip = next(ts for ts, s in status if s["PlantMode"] == PlantMode.WATCHDOG_TRIPPED)
    seen = (trip - last_cmd) * f.speed
    # PlantStatus goes out every 0.1 s: the trip is seen within that after it happens.
    print(
        f"\nwatchdog seen on the bus {seen:.3f} s (sim) after the last HeatCmd "
        f"(timeout {WATCHDOG} s)"
    )
    assert WATCHDOG - 0.05 <= seen <= WATCHDOG + 0.1 + 0.35
    # Until the second controller commands: heat off (PlantMode 2), delivered heat decaying
    # (on the bus), as the heat sources' first-order lags do (in the trace), for however
    # long the new controller took to start.
    resumed = next(ts for ts, s in status if ts > trip and s["PlantMode"] == PlantMode.RUNNING)
    off = [s for ts, s in status if trip <= ts < resumed]
    assert len(off) >= 10 and all(s["PlantMode"] == PlantMode.WATCHDOG_TRIPPED for s in off)
    for ch in ("Tf1_act", "Tf2_act"):
        v = [s[ch] for s in off]
        assert all(b <= a for a, b in itertools.pairwise(v)) and v[-1] < v[0], ch
    tr = f.trace
    tripped = tr["mode"] == PlantMode.WATCHDOG_TRIPPED
    assert tripped.any() and np.all(tr["u1"][tripped] == 0) and np.all(tr["u2"][tripped] == 0)
    t = tr["t"][tripped]
    for w, tau in zip(("w1", "w2"), load_scenario("paper-set1").plant.tau_a, strict=True):
        got, want = tr[w][tripped], tr[w][tripped][0] * np.exp(-(t - t[0]) / tau)
        assert np.allclose(got, want, rtol=1e-3), (w, t[-1] - t[0], got[-1], want[-1])
    assert f.emu_summary["watchdog_trips"] == 1


@pytest.mark.vcan
def test_restarted_controller_resumes_the_scenario_bumplessly(fault_run: FaultRun) -> None:
    f = fault_run
    # Control resumes: PlantMode back to running.
    back = [
        ts
        for ts, s in f.rec.decoded("PlantStatus", f.c2_start_wall)
        if s["PlantMode"] == PlantMode.RUNNING
    ]
    assert back, "the plant never went back to running"
    # The new controller took the scenario origin from PlantSession: the plant's
    # control start (sim time of the first controller's first command), not its own.
    cs = f.trace["control_start"]
    assert f.c2_summary["t0"] == pytest.approx(cs, abs=1e-3)
    # Its first RUNNING came well into the scenario (resumed), on the plant's clock: after
    # the first controller's 1.5 s of wall time and the plant's watchdog at least.
    first_run = next(e for e in f.c2_states if e["to"] == "RUNNING")
    assert first_run["source"] == "controller" and first_run["t"] is not None
    resumed_at = first_run["t"] - cs
    assert resumed_at > 1.5 * SPEED + WATCHDOG, f"resumed at scenario time {resumed_at:.3f} s"
    assert f.emu_summary["control_start"] == cs
    # Bumpless: its first running command starts from the heat being delivered and
    # every next one moves by at most takeover_slew x T = 500 W per cycle.
    c2 = [(ts, s) for ts, s in f.rec.decoded("HeatCmd", f.c2_start_wall) if ts < f.emu_stop_wall]
    # Its running commands, across any short stale (SAFE) blip, which does not restart
    # the takeover: the slew carries on from where it was.
    run = [(ts, s) for ts, s in c2 if s["CtrlState"] == RUNNING]
    assert len(run) > 20
    # The takeover starts from the newest PlantStatus the controller had read: one of
    # the last few on the bus (its listener thread may lag one frame on a busy CPU).
    status = f.rec.decoded("PlantStatus", f.c2_start_wall)
    before = [s for ts, s in status if ts <= run[0][0]][-3:]
    assert before
    assert any(
        all(
            abs(run[0][1][sig] - b[act]) <= SLEW_STEP + Q_W
            for sig, act in (("Tf1_cmd", "Tf1_act"), ("Tf2_cmd", "Tf2_act"))
        )
        for b in before
    ), (run[0][1], before)
    steps = np.array(
        [
            [abs(b[sig] - a[sig]) for sig in ("Tf1_cmd", "Tf2_cmd")]
            for (_, a), (_, b) in itertools.pairwise(run)
        ]
    )
    # The takeover: while it lasts the slew is saturated on at least one channel.
    saturated = np.isclose(steps, SLEW_STEP, atol=Q_W).any(axis=1)
    n_takeover = int(np.argmin(saturated)) if not saturated.all() else len(saturated)
    print(
        f"\nrestart: first command {run[0][1]['Tf1_cmd']:.1f} / {run[0][1]['Tf2_cmd']:.1f} W "
        f"vs delivered {before[-1]['Tf1_act']:.1f} / {before[-1]['Tf2_act']:.1f} W "
        f"(newest PlantStatus before it); "
        f"max step {steps.max():.1f} W over {len(steps)} cycles; slew saturated for the "
        f"first {n_takeover} cycles; resumed at scenario time "
        f"{resumed_at:.3f} s"
    )
    assert n_takeover >= 20, "expected a takeover long enough to check"
    assert steps[:n_takeover].max() <= SLEW_STEP + Q_W


@pytest.mark.vcan
def test_emulator_stopped_the_controller_goes_safe(fault_run: FaultRun) -> None:
    f = fault_run
    temps = [ts for ts, _ in f.rec.decoded("PlantTemps", f.c2_start_wall)]
    last_temps = temps[-1]
    assert last_temps >= f.emu_stop_wall - 1.0
    cmds = f.rec.decoded("HeatCmd", last_temps)
    safe = [(ts, s) for ts, s in cmds if s["CtrlState"] == SAFE]
    assert safe, "no SAFE HeatCmd after the temperatures stopped"
    detect = (safe[0][0] - last_temps) * f.speed
    print(
        f"\nstale: SAFE on the bus {detect:.3f} s (sim) after the last PlantTemps "
        f"(stale timeout {STALE} s)"
    )
    # Checked once per 10 ms cycle; 0.3 s of margin for the shared single CPU.
    assert STALE - 0.02 <= detect <= STALE + 0.3
    # From then on: zero heat, state SAFE, fault sensor_stale.
    after = [s for ts, s in cmds if ts >= safe[0][0]]
    assert all(s["CtrlState"] == SAFE and s["Tf1_cmd"] == 0 and s["Tf2_cmd"] == 0 for s in after)
    st = [s for ts, s in f.rec.decoded("CtrlStatus", safe[0][0])]
    assert st and st[0]["State"] == SAFE and st[0]["FaultCode"] == FaultCode.SENSOR_STALE
    assert f.c2_summary["state"] == "SAFE"


# ----------------------------------------------------------------------------- infeasible


def test_infeasible_design_refused_at_start() -> None:
    """No vcan needed: the design is checked before the bus is opened."""
    res = analyze(load_scenario("paper-set1-wide"))
    assert not res.feasible
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "controller",
            "--scenario",
            "paper-set1-wide",
            "--no-telemetry",
        ],
        cwd=rigproc.ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == EXIT_INFEASIBLE, out.stderr
    condition = res.initial["failing"]  # "D11 < 1 (eq. 25)"
    assert "not feasible" in out.stderr and condition in out.stderr, out.stderr
