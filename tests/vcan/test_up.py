"""`hil up` and the recorded rig on vcan0, with real processes.

Runs in ``hil sandbox`` (``hil sandbox -- python -m pytest -m vcan tests/vcan/test_up.py``)
at --speed 2, the sandbox's default: one emulated CPU carries the emulator, the
controller, the recorder and the tap.  Nothing here asserts a timing figure; where a
result depends on how loaded the guest was, the failure message says how loaded it was
(the overruns the daemons' summaries count: other sessions running sandboxes at the same
time overload the one guest CPU).

Runs (each `hil up` costs ~10 s of start-up in the guest plus duration/speed):

* paper-set2, 80 s, ``--record --tap --json``: the report, the recording
  (entities, sample counts, ``hil review`` against the emulator's own trace), the tap's
  bus.log through ``python -m cantools decode``, and the closed loop against the offline
  model (paper-set2's; paper-set1's is tests/vcan/test_rig.py's);
* paper-set1-wide: refused (nothing started); with ``--force``, 30 s: unstable (the
  controller counts infeasible cycles), the emulator's heat rating and interlock keep
  the plant safe (the rig's one forced-infeasible run);
* paper-set1, 40 s, recorded, with ``candump -L vcan0`` alongside and set-points sent
  with ``hil send`` mid-run: the references follow in the recording, the candump trace
  through cantools;

The recorder killed and no Zenoh peer (daemons started by the test, not `hil up`):
tests/vcan/test_telemetry_isolation.py.
"""

from __future__ import annotations

import json
import math
import re
import signal
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.analysis import build
from hil.analysis.feasibility import analyze
from hil.analysis.metrics import compute_metrics
from hil.config.schema import dbc_path, load_rig, load_scenario
from hil.errors import EXIT_INFEASIBLE
from hil.protocol.codec import Codec
from hil.recording.review import hold, load_traces, read_scalars
from hil.runtime.events import read_events
from plant_emulator.model.kiln import Plant, PlantState
from plant_emulator.safety import PlantMode
from tests.support import rigproc
from tests.support.closed_loop import closed_loop_check
from tests.support.uprun import (
    ENV,
    RUNNING,
    UpRun,
    hil_up,
    load_report,
    load_trace,
    need_vcan,
    plant_state_check,
    rate_check,
    rrd_verify,
    up_argv,
)

ROOT = rigproc.ROOT
RIG = load_rig()
DBC = dbc_path(RIG)
SPEED = 2.0  # `hil up`'s own default in the sandbox; 4 overruns on its single CPU
RATE_HZ = RIG.telemetry.state_rate_hz  # 50 sim-Hz: plant/state and controller/state
STEP = RIG.emulator.step_s  # the plant's tick
HEAT_MIN, HEAT_MAX = RIG.emulator.heat_min_W, RIG.emulator.heat_max_W
INTERLOCK_K = RIG.emulator.interlock_dT_K
FRAMES = {m.name for m in Codec().database.messages}
CTRL_FRAMES = ("HeatCmd", "CtrlStatus", "CtrlGains", "CtrlSliding")  # sent by the controller
SET2_S = 80.0  # s of control in the recorded paper-set2 run


# ----------------------------------------------------------------------------- helpers


def cantools_decode(lines: list[str]) -> tuple[list[tuple[str, dict[str, Any]]], list[str]]:
    """``python -m cantools decode -s DBC`` of candump-style lines: (name, signals) of each
    decoded frame and the lines it did not decode."""
    out = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "-s", str(DBC)],
        input="\n".join(lines) + "\n",
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr
    decoded, bad = [], []
    for ln in out.stdout.splitlines():
        m = re.search(r" :: (\w+)\((.*)\)$", ln)
        if m is None:
            bad.append(ln)
            continue
        sig: dict[str, Any] = {}
        for part in m.group(2).split(", "):
            k, _, v = part.partition(": ")
            tok = v.split(" ")[0]  # "650.001 K" -> 650.001; choices stay strings
            try:
                sig[k] = float(tok)
            except ValueError:
                sig[k] = tok
        decoded.append((m.group(1), sig))
    return decoded, bad


def check_can_trace(
    lines: list[str], ctl: dict[str, Any], tr: dict[str, Any], why: str
) -> Counter[str]:
    """A CAN trace of a run, started before the emulator and the controller, decodes per
    the DBC (every line) into frames whose values are what was sent: the PlantTemps
    temperatures are the emulator's own (its trace, to the DBC's 1 mK), in order from
    its first tick; the HeatCmd commands are valid and every frame the controller sent
    is there.  None of this depends on how well the loop did (nor on the machine's load).
    """
    assert len(lines) > 1000, f"only {len(lines)} lines; {why}"
    decoded, bad = cantools_decode(lines)
    assert not bad, f"{len(bad)} lines cantools did not decode, e.g. {bad[:3]}"
    names = Counter(n for n, _ in decoded)
    assert set(names) <= FRAMES and names["PlantTemps"] > 1000 and names["HeatCmd"] > 1000, names
    temps = [s for n, s in decoded if n == "PlantTemps"]
    assert all(s["SensorStatus"] == "ok" for s in temps)
    got = np.array([[s["dT1"], s["dT2"]] for s in temps])
    sent_t = np.column_stack([tr["m1"], tr["m2"]])  # one PlantTemps per tick that ran
    n = len(temps)
    assert n <= len(sent_t), f"{n} PlantTemps decoded, the emulator sent {len(sent_t)}"
    err = np.abs(got - sent_t[:n])
    assert err.max() <= 0.5e-3 + 1e-9, (
        f"decoded temperatures differ from those sent by up to {err.max():.4f} K"
    )
    assert got.min() > 0 and got.max() < INTERLOCK_K, (got.min(), got.max())
    cmds = [s for n, s in decoded if n == "HeatCmd"]
    states = Counter(s["CtrlState"] for s in cmds)
    assert states["running"] > 1000 and set(states) <= {"waiting", "running", "safe"}, states
    limit = load_scenario("paper-set1").design.command_limit_W
    for ch in ("Tf1_cmd", "Tf2_cmd"):
        v = np.array([s[ch] for s in cmds if s["CtrlState"] == "running"])
        assert np.isfinite(v).all() and np.abs(v).max() <= limit, (ch, v.min(), v.max())
    assert all(s["Tf1_cmd"] == 0 and s["Tf2_cmd"] == 0 for s in cmds if s["CtrlState"] != "running")
    sent = sum(names[n] for n in CTRL_FRAMES)
    assert sent == ctl["tx_frames"], (
        f"{sent} controller frames in the trace, it sent {ctl['tx_frames']}; {why}"
    )
    return names


# ------------------------------------------------------------------------------- the recorded run


@pytest.fixture(scope="module")
def set2_run(tmp_path_factory: pytest.TempPathFactory) -> UpRun:
    """`hil up --scenario paper-set2 --duration 80 --record R.rrd --tap --run-dir D --json`
    at 2x: the recorded run of this file, and the paper-set2 closed loop against the
    offline model."""
    need_vcan()
    base = tmp_path_factory.mktemp("set2")

    def attempt(n: int) -> UpRun:
        tmp = base / f"attempt{n}"
        rrd = tmp / "R.rrd"
        return hil_up(
            tmp / "D",
            "--scenario",
            "paper-set2",
            "--record",
            str(rrd),
            "--tap",
            "--json",
            duration=SET2_S,
            speed=SPEED,
            rrd=rrd,
        )

    # The whole rig at once (recorder, tap, emulator, controller) is the heaviest load the
    # single emulated CPU gets.  The daemons run SCHED_FIFO there (config/rig.toml), so the
    # recorder's and the tap's work waits for the control path; at 2x a quiet machine
    # skipped 4-8 % of the cycles, a busy one 13-16 % (stale episodes, a watchdog trip):
    # such a run, INVALID by hil up's own verdict, is made again.
    run, _ = rigproc.unstarved(
        attempt, UpRun.starved, "paper-set2 recorded run", lambda r: load_report(r.run_dir)
    )
    return run  # (a starved attempt before it is printed)


@pytest.mark.vcan
def test_up_paper_set2_recorded_and_tapped(set2_run: UpRun) -> None:
    r = set2_run
    assert r.rc == 0, r.why()
    rep = r.report
    assert rep["exit_codes"] == {
        "controller": 0,
        "tap": rigproc.EXIT_SIGTERM,
        "emulator": rigproc.EXIT_SIGTERM,
        "recorder": 0,
    }, r.why()
    v = rrd_verify(r.rrd)
    assert v.returncode == 0, v.stderr
    m = rep["metrics"]
    print(
        f"\npaper-set2 via hil up, 80 s: metrics from the recording {m | {'samples': '…'}}"
        f"\n  {load_report(r.run_dir)}; wall {rep['wall_s']:.1f} s, first control after "
        f"{rep.get('time_to_first_control_s', math.nan):.1f} s"
    )
    # The loop's quality is load-sensitive: a controller stalled for ~1 s (sim) trips the
    # plant's watchdog and costs kelvins for tens of seconds (the 5 s heat lag, and the
    # law then asks for negative heat, clamped); the message says how loaded it was.
    assert not m["diverged"], r.why()
    assert m["dT2_max_dev_K"] < 5.0, r.why()  # in fact millikelvins: offline 2.9 mK
    assert m["dT1_final_error_K"] < 0.5 and m["dT2_final_error_K"] < 0.05, r.why()
    assert m["duration_s"] == pytest.approx(SET2_S, abs=1.0), r.why()


@pytest.mark.vcan
def test_paper_set2_closed_loop_matches_the_offline_model(set2_run: UpRun) -> None:
    """tests/vcan/test_rig.py's closed loop of paper-set2, on this run's emulator trace and
    the daemons' summaries (the same daemons as separate processes, here with the
    recorder and the tap beside them): the clean stop, the plant RUNNING
    throughout, the references reached, the metrics the offline twin's within
    tests/support/closed_loop.py's bounds."""
    r = set2_run
    assert r.rc == 0, r.why()
    msg = closed_loop_check(
        r.trace(),
        r.summary("emulator"),
        r.summary("controller"),
        "paper-set2",
        SET2_S,
        load_report(r.run_dir),
    )
    print(f"\npaper-set2 (hil up, {SET2_S:g} s at {SPEED:g}x): {msg}")


@pytest.mark.vcan
def test_tap_bus_log_decodes_with_cantools(set2_run: UpRun) -> None:
    """python-can writes .log in candump -L form, ``(ts) vcan0 ID#DATA`` plus a direction
    flag (R/T), which cantools' decoder reads."""
    r = set2_run
    log = r.run_dir / "bus.log"
    assert log.exists(), r.why()
    lines = log.read_text().splitlines()
    assert re.fullmatch(r"\(\d+\.\d{6}\) vcan0 [0-9A-F]{3}#[0-9A-F]{16}( [RT])?", lines[0]), lines[
        0
    ]
    names = check_can_trace(lines, r.summary("controller"), r.trace(), load_report(r.run_dir))
    tap = r.summary("tap")
    assert tap["frames"] == len(lines) and tap["verdicts"] == {"ok": len(lines)}, tap
    print(f"\nbus.log: {len(lines)} frames decoded by cantools: {dict(names)}")


@pytest.mark.vcan
def test_up_refuses_the_infeasible_design_before_starting_anything(tmp_path: Path) -> None:
    condition = analyze(load_scenario("paper-set1-wide")).initial["failing"]  # D11 < 1 ...
    rd = tmp_path / "D"
    r = hil_up(
        rd,
        "--scenario",
        "paper-set1-wide",
        "--record",
        str(tmp_path / "R.rrd"),
        "--tap",
        duration=40,
    )
    assert r.rc == EXIT_INFEASIBLE, r.why()
    assert condition.startswith("D11 < 1") and condition in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and "--force" in r.stderr, r.stderr
    started = sorted(p.name for p in rd.glob("*")) if rd.exists() else []
    assert not any(n.endswith((".log", ".ready", ".json", ".npz")) for n in started), started
    assert not (tmp_path / "R.rrd").exists()


def interlock_margin() -> float:
    """How far past the interlock a kiln can still go: tripped at the limit with both heat
    sources delivering their full rating, the heat decays with the 5 s lag (the interlock
    cuts the command, not the heat already flowing).  Worst case from the true plant."""
    sc = load_scenario("paper-set1-wide")
    p0 = build.true_plant(sc)
    p = Plant(
        kiln=p0.kiln,
        c=p0.c,
        act=p0.act,
        state=PlantState(INTERLOCK_K, INTERLOCK_K, HEAT_MAX[0], HEAT_MAX[1]),
    )
    peak = INTERLOCK_K
    for _ in range(3000):  # 30 s
        st = p.step(0.01, 0.0, 0.0)
        peak = max(peak, st.x1, st.x2)
    return peak - INTERLOCK_K


@pytest.mark.vcan
def test_forced_infeasible_design_unstable_but_the_plant_kept_safe(tmp_path: Path) -> None:
    span = 30.0
    r = hil_up(tmp_path / "D", "--scenario", "paper-set1-wide", "--force", "--json", duration=span)
    assert r.rc == 0, r.why()
    tr, es, cs = r.trace(), r.summary("emulator"), r.summary("controller")
    t = tr["t"] - tr["control_start"]
    sel = (t >= 0) & (t <= span)
    x1 = tr["x1"][sel]
    margin = interlock_margin() + 5.0
    tol = 1.0  # W: the lag's output is a convex combination of clamped commands
    interlocked = tr["mode"] == PlantMode.INTERLOCK
    hottest = max(tr["x1"].max(), tr["x2"].max())
    print(
        f"\nforced paper-set1-wide, {span:g} s: dT1 {x1[0]:.1f} -> {x1[-1]:.1f} K (min "
        f"{x1.min():.1f}, max {x1.max():.1f}); max dT over the run {hottest:.1f} K "
        f"(interlock {INTERLOCK_K:g} K + margin {margin:.0f} K); "
        f"commands clamped {es['cmd_clamped']}x; delivered heat [{tr['w1'].min():.0f}, "
        f"{tr['w1'].max():.0f}] / [{tr['w2'].min():.0f}, {tr['w2'].max():.0f}] W; "
        f"interlocks {es['interlocks']} (mode 3 in {interlocked.sum()} ticks); infeasible "
        f"cycles {cs['infeasible_cycles']}; {load_report(r.run_dir)}"
    )
    # The loop is unstable: dT1 ends far from its 650 K reference.
    assert abs(x1[-1] - 650.0) > 150.0, r.why()
    assert cs["infeasible_cycles"] > 0
    # The emulator's limits: commands outside the rating clamped, heat never outside it ...
    assert es["cmd_clamped"] > 0
    for w in ("w1", "w2", "u1", "u2"):
        i = 0 if w.endswith("1") else 1
        assert HEAT_MIN[i] - tol <= tr[w].min() and tr[w].max() <= HEAT_MAX[i] + tol, w
    # ... and no kiln above the interlock (plus the heat still flowing when it trips).
    assert hottest <= INTERLOCK_K + margin
    if es["interlocks"] > 0:  # tripped: PlantMode 3 in the trace, no heat commanded in it
        assert (
            interlocked.any()
            and np.all(tr["u1"][interlocked] == 0)
            and np.all(tr["u2"][interlocked] == 0)
        )
    else:
        assert not interlocked.any() and hottest <= INTERLOCK_K


@dataclass
class OperatorRun:
    run: UpRun
    candump: list[str]
    new: tuple[float, float]

    def starved(self) -> str | None:
        """rigproc.starved on the run's summaries (None when they are missing: the
        tests then fail on that)."""
        rd = self.run.run_dir
        files = [rd / "emulator.json", rd / "controller.json", rd / "controller.events.jsonl"]
        if not all(f.exists() for f in files):
            return None
        emu, ctl = (json.loads(f.read_text()) for f in files[:2])
        return rigproc.starved(emu, ctl, files[2])


@pytest.fixture(scope="module")
def operator_run(tmp_path_factory: pytest.TempPathFactory) -> OperatorRun:
    """`hil up --scenario paper-set1 --duration 40 --record R.rrd --no-review` with
    `candump -L vcan0` alongside; SetPoints 0x200 sent mid-run by the operator node,
    ``hil send`` (E2E from the DBC, its counter advancing in a state file), Override=1."""
    need_vcan()
    base = tmp_path_factory.mktemp("operator")
    run, _ = rigproc.unstarved(
        lambda n: _operator_run(base / f"attempt{n}"),
        OperatorRun.starved,
        "operator run",
        lambda c: load_report(c.run.run_dir),
    )
    return run  # (a starved attempt before it is printed)


def _operator_run(tmp: Path) -> OperatorRun:
    tmp.mkdir()
    duration, new1, new2 = 40.0, 560.0, 700.0
    rd, rrd = tmp / "D", tmp / "R.rrd"
    argv = up_argv(
        rd,
        "--scenario",
        "paper-set1",
        "--duration",
        str(duration),
        "--record",
        str(rrd),
        "--json",
        # The tests read the recording themselves; hil up's review of one is set2_run's.
        "--no-review",
        speed=SPEED,
    )
    out_f, err_f, dump = tmp / "up.out", tmp / "up.err", tmp / "candump.log"
    with out_f.open("wb") as out, err_f.open("wb") as err, dump.open("wb") as dfh:
        # A receive buffer like the tap's (hil.cli.tap.RX_BUFFER_BYTES): with the default
        # one, candump starved by the host dropped 50 of 3538 PlantTemps in a CI run.
        cd = subprocess.Popen(
            ["candump", "-L", "-r", str(32 * 1024 * 1024), "vcan0"],
            stdout=dfh,
            stderr=subprocess.PIPE,
        )
        proc = None
        try:
            time.sleep(0.5)
            assert cd.poll() is None, cd.stderr.read() if cd.stderr else ""
            proc = subprocess.Popen(argv, cwd=ROOT, stdout=out, stderr=err, env=ENV)
            deadline = time.monotonic() + 180
            while not (rd / "controller.ready").exists():
                assert proc.poll() is None, err_f.read_text()
                assert time.monotonic() < deadline, "controller not ready"
                time.sleep(0.05)
            time.sleep(1.0)
            # The operator node: E2E and the counter from the DBC, five frames 0.3 s apart.
            sent = subprocess.run(
                [sys.executable, "-m", "hil.cli", "send", "SetPoints", f"dT1_ref={new1}",
                 f"dT2_ref={new2}", "Override=override", "--repeat", "5", "--period", "0.3",
                 "--interface", "socketcan", "--channel", "vcan0",
                 "--state", str(tmp / "counters.json")],
                cwd=ROOT, capture_output=True, text=True, timeout=120, env=ENV,
            )  # fmt: skip
            assert sent.returncode == 0, sent.stderr
            rc = proc.wait(duration / SPEED + 120)
        finally:
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
            cd.send_signal(signal.SIGINT)  # candump flushes and exits
            try:
                cd.wait(30)
            except subprocess.TimeoutExpired:
                cd.kill()
                cd.wait()
    r = UpRun(argv, rc, out_f.read_text(), err_f.read_text(), rd, rrd)
    return OperatorRun(r, dump.read_text().splitlines(), (new1, new2))


@pytest.mark.vcan
def test_hil_send_setpoints_move_the_references_in_the_recording(operator_run: OperatorRun) -> None:
    """The controller follows the set-points from the bus (and keeps the last one)."""
    r, (new1, new2) = operator_run.run, operator_run.new
    rd, rrd = r.run_dir, r.rrd
    assert r.rc == 0, r.why()
    assert rrd is not None
    overrides = read_events(rd / "controller.events.jsonl", event="override")
    assert overrides and overrides[0]["on"] is True, overrides
    assert (overrides[-1]["dT1_ref"], overrides[-1]["dT2_ref"]) == pytest.approx(
        (new1, new2), abs=1e-3
    ), overrides
    d = read_scalars(
        rrd,
        [
            "/controller/state/ref1",
            "/controller/state/ref2",
            "/controller/state/state",
            "/plant/state/dT1",
        ],
    )
    tc, ref1 = d["/controller/state/ref1"]
    _, ref2 = d["/controller/state/ref2"]
    _, state = d["/controller/state/state"]
    run = state == RUNNING
    moved = np.flatnonzero(run & np.isclose(ref1, new1, atol=1e-6))
    assert moved.size > 0, f"ref1 never {new1}: values {np.unique(ref1)}; {r.why()}"
    t_set = tc[moved[0]]
    before = run & (tc < t_set)  # the scenario's: 500 K, 650 K from t = 10 s
    assert before.any() and set(np.unique(ref1[before])) <= {500.0, 650.0}, np.unique(ref1[before])
    after = run & (tc >= t_set)
    assert np.allclose(ref1[after], new1, atol=1e-6), np.unique(ref1[after])
    assert np.allclose(ref2[run], new2, atol=1e-6)
    tp, x1 = d["/plant/state/dT1"]
    t_end = tc[run][-1]
    x_set = float(hold((tp, x1), np.array([t_set]))[0])
    x_end = float(hold((tp, x1), np.array([t_end]))[0])
    x_max = float(x1[(tp >= t_set) & (tp <= t_end)].max())
    print(
        f"\nhil send: ref1 = {new1:g} K from t = {t_set:.2f} s (sim) to the end ({t_end:.2f} "
        f"s): dT1 {x_set:.2f} -> {x_end:.2f} K (max {x_max:.2f}); {load_report(rd)}"
    )
    assert abs(x_end - new1) < 0.25 * abs(x_set - new1) and abs(x_end - new1) < 5.0
    assert x_max < new1 + 15.0  # it went for 560, not for the scenario's 650
    tr = load_trace(rd / "emulator-trace.npz")
    assert abs(tr["x1"][tr["t"] <= t_end][-1] - new1) < 5.0


@pytest.mark.vcan
def test_candump_trace_decodes_with_cantools(operator_run: OperatorRun) -> None:
    r, lines = operator_run.run, operator_run.candump
    assert r.rc == 0, r.why()
    assert lines and re.fullmatch(r"\(\d+\.\d{6}\) vcan0 [0-9A-F]{3}#[0-9A-F]{16}", lines[0]), (
        lines[:1]
    )
    names = check_can_trace(lines, r.summary("controller"), r.trace(), load_report(r.run_dir))
    assert names["SetPoints"] == 5, names  # the operator's frames, decoded like the rest
    print(f"\ncandump -L: {len(lines)} frames decoded by cantools: {dict(names)}")


# ------------------------------------------------------------------------- the recording's entities

PLANT_STATE = (
    "dT1",
    "dT2",
    "dT1_meas",
    "dT2_meas",
    "Tf1",
    "Tf2",
    "Tf1_cmd",
    "Tf2_cmd",
    "mode",
    "watchdog",
)
CTRL_STATE = (
    "ref1",
    "ref2",
    "s1",
    "s2",
    "k1",
    "k2",
    "k10",
    "k20",
    "k1_min",
    "k1_max",
    "sigma",
    "eps",
    "lambda_max",
    "D/0",
    "D/1",
    "D/2",
    "D/3",
    "F1",
    "F2",
    "feasible",
    "Tf1_cmd",
    "Tf2_cmd",
    "state",
    "fault",
)
CTRL_TIMING = (
    *(f"{q}_{s}" for q in ("lateness", "compute", "latency") for s in ("p50", "p99", "max")),
    "overruns",
    "cycles",
)
PLANT_BUS = (
    "rx_ok",
    "rx_bad_crc",
    "rx_bad_counter",
    "rx_bad_length",
    "rx_out_of_range",
    "rx_unknown",
    "tx_frames",
    "tx_errors",
)
ENTITIES = (
    [f"/plant/state/{f}" for f in PLANT_STATE]
    + [f"/controller/state/{f}" for f in CTRL_STATE]
    + [f"/controller/timing/{f}" for f in CTRL_TIMING]
    + [f"/plant/bus/{f}" for f in PLANT_BUS]
)


#: Samples per simulated second, against the documented rate: plant/state and
#: controller/state go out on every 2nd cycle *that runs* (a cycle skipped by an overrun
#: publishes nothing: on the loaded single-CPU guest 15-50 % are skipped), so the count
#: is never above rate x span and equals the publishing cycles that ran: exactly for the
#: plant (its trace has every tick), within 20 % for the controller (see
#: controller_state_check).  timing/bus: once a simulated second, checked on the cycles
#: that run, so every 1.00-1.15 s.
def controller_state_check(
    tc: np.ndarray, st: np.ndarray, timing_t: np.ndarray, cycles: np.ndarray, why: str
) -> str:
    """controller/state while RUNNING: every 2nd cycle index that ran.  Between two of its
    1 Hz timing samples (cumulative ``cycles``), half the cycles that ran, within 20 %:
    which cycles an overrun skips, even (publishing) or odd ones, is not independent of
    the parity, and a phase realignment can shift the index grid (measured: within 3 %
    with 35 % of the cycles skipped, 14 % under when 41 % were and the controller went
    SAFE 27 times)."""
    run_t = tc[st == RUNNING]
    inside = (timing_t >= run_t[0]) & (timing_t <= run_t[-1])
    ta, tb = timing_t[inside][0], timing_t[inside][-1]
    ran = cycles[inside][-1] - cycles[inside][0]
    n = int(np.count_nonzero((run_t > ta) & (run_t <= tb)))
    every = round(1.0 / (RATE_HZ * 0.01))
    return rate_check(
        "controller/state (RUNNING)",
        n,
        tb - ta,
        RATE_HZ,
        ran / every,
        f"{ran:.0f} cycles ran of {100 * (tb - ta):.0f}; {why}",
        tol=0.2,
    )


@pytest.mark.vcan
def test_recording_holds_the_documented_entities_at_their_rates(set2_run: UpRun) -> None:
    r = set2_run
    assert r.rc == 0 and r.rrd is not None, r.why()
    d = read_scalars(r.rrd, ENTITIES)
    missing = [e for e in ENTITIES if e not in d or d[e][0].size == 0]
    assert not missing, f"not in the recording: {missing}"
    why = load_report(r.run_dir)
    # plant/state: every field on every published tick.
    tp = d["/plant/state/dT1"][0]
    assert all(d[f"/plant/state/{f}"][0].size == tp.size for f in PLANT_STATE)
    msgs = [plant_state_check("plant/state", tp, r.trace(), why)]
    # controller/state while RUNNING (outside it, it goes out every cycle).
    tc, st = d["/controller/state/state"]
    run = tc[st == RUNNING]
    assert d["/controller/state/k1"][0].size >= run.size
    tt, cyc = d["/controller/timing/cycles"]
    msgs.append(controller_state_check(tc, st, tt, cyc, why))
    assert run[-1] - run[0] == pytest.approx(SET2_S, abs=0.5)
    # 1 Hz streams.
    for name, ts, span in (
        ("controller/timing", d["/controller/timing/cycles"][0], tc[-1] - tc[0]),
        ("plant/bus", d["/plant/bus/rx_ok"][0], tp[-1] - tp[0]),
    ):
        assert all(d[e][0].size == ts.size for e in ENTITIES if e.startswith(f"/{name}/"))
        gaps = np.diff(ts)
        msg = (
            f"{name}: {ts.size} samples over {span:.2f} s, intervals {gaps.min():.3f}.."
            f"{gaps.max():.3f} s"
        )
        msgs.append(msg)
        assert span / 1.1 <= ts.size <= span + 2, f"{msg}; {why}"
        assert gaps.min() >= 1.0 - 1e-6, msg
    print("\n" + "\n".join(msgs) + f"\n{why}")


@pytest.mark.vcan
def test_hil_review_agrees_with_the_emulator_trace(set2_run: UpRun) -> None:
    """``hil review R.rrd --json`` against compute_metrics on the emulator's trace over the
    same window (the review's: first RUNNING controller sample .. last plant sample
    before the controller's last).  The same plant, the same instants at both ends: the
    recording has every 2nd tick that ran (50 Hz), the trace every tick (100 Hz), and
    the references are the recorded ones held onto the trace.  So the finals agree to
    float precision (rounded: 1 %, 10 mK), and what sampling changes is the interpolated
    10/90 % crossings (ΔT1 moves ~10 K/s: well inside 0.1 s) and the maximum |ΔT2 - ref2|
    (a 20 ms sample gap misses a fraction of a mK of it: inside 10 mK)."""
    r = set2_run
    assert r.rc == 0 and r.rrd is not None, r.why()
    out = subprocess.run(
        [sys.executable, "-m", "hil.cli", "review", str(r.rrd), "--json"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=ENV,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    rev = json.loads(out.stdout)
    rep = r.report["metrics"]
    assert {k: rev[k] for k in rep if k != "samples"} == {
        k: rep[k] for k in rep if k != "samples"
    }, "hil review and hil up's report differ"
    traces = load_traces(r.rrd)
    t_lo, t_hi = float(traces.t[0]), float(traces.t[-1])
    tr = r.trace()
    sel = (tr["t"] >= t_lo - 1e-6) & (tr["t"] <= t_hi + 1e-6)
    t = tr["t"][sel]
    assert abs(t[0] - t_lo) < 1e-6 and abs(t[-1] - t_hi) < 1e-6, (t[0], t_lo, t[-1], t_hi)
    data = read_scalars(r.rrd, ["/controller/state/ref1", "/controller/state/ref2"])
    ref1, ref2 = hold(data["/controller/state/ref1"], t), hold(data["/controller/state/ref2"], t)
    mt = compute_metrics(t, tr["x1"][sel], tr["x2"][sel], ref1, ref2, tr["w1"][sel], tr["w2"][sel])
    diff = {
        k: (rev[k] - mt[k]) if isinstance(mt[k], float) and rev[k] is not None else None
        for k in mt
        if k != "diverged"
    }
    print(
        f"\nreview { ({k: rev[k] for k in mt}) }\n trace {mt}\n review - trace {diff}\n "
        f"window {t_lo:.2f}..{t_hi:.2f} s: {traces.t.size} recorded samples, {t.size} "
        f"trace ticks"
    )
    assert rev["diverged"] is mt["diverged"] is False
    assert abs(rev["dT1_rise_time_s"] - mt["dT1_rise_time_s"]) <= 0.1, diff
    assert abs(rev["dT2_max_dev_K"] - mt["dT2_max_dev_K"]) <= 0.010, diff
    assert abs(rev["dT1_overshoot_K"] - mt["dT1_overshoot_K"]) <= 0.010, diff
    for k in ("dT1_final_error_K", "dT2_final_error_K"):
        assert abs(rev[k] - mt[k]) <= 0.010, (k, diff)
    for k in ("Tf1_final_W", "Tf2_final_W", "Tf1_peak_W", "Tf2_peak_W"):
        assert abs(rev[k] - mt[k]) <= 0.01 * abs(mt[k]), (k, diff)
