"""Any controller on the rig, judged from the bus and the plant: real processes on vcan0.

Runs in ``hil sandbox`` at --speed 2.  Nothing here asserts a timing figure: the
on-wire timing must be there and add up, its values are printed.  Runs (each `hil up`
costs ~8 s of start-up in the guest plus duration/speed):

* a controller that is not ours (``tests/support/pi_controller.py``: two PI loops,
  python-can and cantools only) with ``--controller-cmd``, 24 s, recorded: ``hil
  review`` of the recording gives the metrics and the on-wire timing with no built-in
  controller telemetry in it;
* ``--controller none`` and the same PI started by hand, 4 s: the run ends on its own;
* a ``--controller-cmd`` that exits at once: a clear error naming it, the plant never
  left its local hold;
* the C reference controller (``--controller embedded``): paper-set1 50 s, held to its
  offline twin on the first 36 s with the built-in controller's tolerances
  (tests/support/closed_loop.py), then through a kill (the plant's watchdog cuts the
  heat), a silent plant (the controller goes SAFE and says why) and corrupted plant
  frames (counted and ignored), taking the plant back each time without a heat jump
  beyond the takeover slew.  (Its paper-set2 closed loop against the offline twin, with
  the same bounds: tests/vcan/test_embedded.py.)
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from hil.analysis.metrics import METRIC_KEYS
from hil.config.schema import dbc_path, load_rig
from hil.errors import EXIT_INVALID
from hil.protocol.codec import Codec
from hil.protocol.enums import PlantMode
from hil.recording.buslog import read_bus_log
from hil.runtime.events import read_events
from tests.support import closed_loop, rigproc, uprun
from tests.support.uprun import ENV
from tests.support.uprun import UpRun as Up

ROOT = rigproc.ROOT
RIG = load_rig()
CODEC = Codec(dbc_path(RIG))
SPEED = 2.0
PI = [sys.executable, str(ROOT / "tests" / "support" / "pi_controller.py")]
PI_CMD = " ".join(PI)
SPAN = 36.0  # s compared with the offline twin: the 150 K step's rise is done by ~29 s
SLEW_STEP = RIG.controller.takeover_slew_W_per_s * 0.01  # W per 10 ms cycle
Q_W = 0.5  # the DBC's heat resolution
WATCHDOG_S = RIG.emulator.watchdog_timeout_s


def invalid(up: Up) -> str | None:
    """Why the run says nothing because the guest was starved: hil up's own verdict
    (INVALID, exit 6: its pace check or the run's real-time validity), or None."""
    if up.rc != EXIT_INVALID:
        return None
    try:
        reasons = up.report.get("validity", {}).get("reasons")
    except (AssertionError, OSError, ValueError):  # no report written
        reasons = None
    return f"hil up INVALID: {reasons or up.stderr.strip().splitlines()[-1:]}"


def steady(
    what: str,
    make: Callable[[Path], Up],
    tmp: Path,
    starved: Callable[[Up], str | None] = invalid,
) -> Up:
    """``make(dir)`` again (at most rigproc.RUN_ATTEMPTS times) while ``starved`` says
    another sandbox on the machine starved the guest (by default: hil up's INVALID)."""

    def attempt(n: int) -> Up:
        return make(tmp / f"attempt{n}")

    up, earlier = rigproc.unstarved(attempt, starved, what, lambda u: u.why())
    if earlier:
        print(f"\n{what}: {earlier}")
    return up


def hil_up(run_dir: Path, *args: str, duration: float) -> Up:
    """``hil up --json ARGS --duration D`` at SPEED (tests/support/uprun.py)."""
    return uprun.hil_up(run_dir, "--json", *args, duration=duration, speed=SPEED, slack_s=180)


def wire_line(w: dict[str, Any]) -> str:
    us = {k: (None if v is None else round(1e6 * v)) for k, v in w.items() if k.endswith("_s")}
    return f"on the wire (us): {us}, skipped {w.get('skipped')} of {w.get('commands')}"


# ------------------------------------------------------------------ a controller not ours


@pytest.fixture(scope="module")
def pi_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Up, dict[str, Any]]:
    from tests.support.uprun import need_vcan

    need_vcan()
    d = tmp_path_factory.mktemp("pi")
    up = steady(
        "PI run",
        lambda rd: hil_up(
            rd, "--controller-cmd", PI_CMD, "--record", str(rd / "pi.rrd"), duration=24.0
        ),
        d,
    )
    assert up.rc == 0, up.why()
    rev = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "review",
            str(up.run_dir / "pi.rrd"),
            "--scenario",
            "paper-set2",
            "--json",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=ENV,
        timeout=300,
    )
    assert rev.returncode == 0, rev.stderr
    return up, json.loads(rev.stdout)


@pytest.mark.vcan
def test_a_controller_that_is_not_ours_is_reviewed_from_the_bus_and_the_plant(
    pi_run: tuple[Up, dict[str, Any]],
) -> None:
    up, rev = pi_run
    rep = up.report
    assert rep["controller_kind"] == "cmd" and rep["controller_argv"][1].endswith(
        "pi_controller.py"
    )
    # No built-in controller telemetry anywhere in the recording ...
    assert not any(e.startswith("/controller/") for e in rev["samples"]), sorted(rev["samples"])
    assert rev["references"] == "scenario" and "controller_timing" not in rev
    # ... and still the metrics.  (A PI per kiln is no match for the coupling: kiln 2
    # gets half of heat source 1, its own heat cannot go below zero, so its ΔT strays by
    # tens of K while kiln 1 steps; that is the plant, and what the metrics show.)
    assert set(METRIC_KEYS) <= set(rev), rev
    assert rev["Tf1_peak_W"] > rev["Tf2_peak_W"] > 0
    assert math.isfinite(rev["dT2_max_dev_K"]) and rev["dT1_final_error_K"] < 150.0, rev
    # hil up's own review of the same recording (the scenario it ran) says the same.
    for k in ("dT1_rise_time_s", "dT2_max_dev_K", "Tf1_final_W"):
        assert rep["metrics"][k] == pytest.approx(rev[k]), k
    # The on-wire timing, measured by the tap from its kernel timestamps.
    w = rev["wire"]
    print(f"\nPI controller: {wire_line(w)}")
    assert w["period_s"] == pytest.approx(0.01 / SPEED)
    # At most one command per PlantTemps frame (fewer where a loaded guest's PI falls
    # behind and acts on the newest only): the count says how it kept up, not asserted.
    assert 0 < w["commands"] <= 1.05 * 24.0 / 0.01, w
    for k in ("jitter", "latency"):
        p50, p99, mx = (w[f"{k}_{q}_s"] for q in ("p50", "p99", "max"))
        assert 0 <= p50 <= p99 <= mx, w
    assert rep["wire"]["commands"] == pytest.approx(w["commands"], rel=0.01)


@pytest.mark.vcan
def test_controller_none_and_a_node_started_by_hand(tmp_path: Path) -> None:
    env = {
        **ENV,
        "KILN_HIL_CHANNEL": "vcan0",
        "KILN_HIL_INTERFACE": "socketcan",
        "KILN_HIL_SCENARIO": str(ROOT / "config" / "scenarios" / "paper-set2.toml"),
        "KILN_HIL_DBC": str(dbc_path(RIG).resolve()),
    }
    err: list[bytes] = []

    def with_node(run_dir: Path) -> Up:
        node = subprocess.Popen(PI, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            return hil_up(run_dir, "--controller", "none", duration=4.0)
        finally:
            node.terminate()
            err.append(node.communicate(timeout=10)[1])

    up = steady("--controller none", with_node, tmp_path)
    assert up.rc == 0, up.why() + err[-1].decode(errors="replace")
    assert "--controller none: the plant holds" in up.stderr
    rep = up.report
    assert rep["controller_kind"] == "none" and "controller" not in rep["exit_codes"]
    modes = read_events(up.run_dir / "emulator.events.jsonl", event="mode")
    assert any(e["to"] == "RUNNING" for e in modes), modes
    # The run ended by itself, 4 s (sim) after the node took over.
    assert rep["emulator"]["sim_time_s"] >= rep["emulator"]["control_start"] + 4.0
    print(f"\nnode started by hand: {wire_line(rep['wire'])}")
    w = rep["wire"]
    assert 0 < w["commands"] <= 1.05 * 4.0 / 0.01 and w["latency_p50_s"] <= w["latency_max_s"], w


@pytest.mark.vcan
def test_a_controller_cmd_that_exits_at_once_is_named_and_the_plant_keeps_its_hold(
    tmp_path: Path,
) -> None:
    cmd = f"{sys.executable} -c \"print('cannot open the bus'); raise SystemExit(3)\""
    up = hil_up(tmp_path / "run", "--controller-cmd", cmd, duration=10.0)
    assert up.rc == 5, up.why()
    last = up.stderr.strip().splitlines()
    msg = next(ln for ln in last if ln.startswith("error: "))
    assert "--controller-cmd" in msg and "exited with status 3 as it started" in msg, up.stderr
    assert "cannot open the bus" in up.stderr  # its log's tail
    # The plant never left its local hold: no controller took it, no watchdog armed.
    # (Stopped while starting, the emulator may leave no summary: its events say it.)
    evs = read_events(up.run_dir / "emulator.events.jsonl")
    assert not any(e.get("event") == "mode" and e.get("to") == "RUNNING" for e in evs), evs
    assert not any(e.get("event") == "watchdog_trip" for e in evs), evs
    if (up.run_dir / "emulator.json").exists():
        es = up.summary("emulator")
        assert es["mode"] == PlantMode.HOLDING.name and es["control_start"] is None, es


# ------------------------------------------------------------- the C reference controller


def c_starved(up: Up) -> str | None:
    """hil up's INVALID, or what it cannot see of a controller that writes no events: a
    stale (SAFE) episode on the wire before the first fault, or the plant's trace
    skipping more than half a second (the guest frozen) in the window compared."""
    why = invalid(up)
    if why is not None or up.rc != 0:
        return why
    tr = up.trace()
    cs = tr["control_start"]
    wl = read_bus_log([up.run_dir / "bus.log"], CODEC)
    stale = [t - cs for t, s, f in wl.transitions() if s == "SAFE" and t - cs < SPAN]
    if stale:
        return f"stale (SAFE) episode(s) at {[round(t, 2) for t in stale]} s"
    t = tr["t"][(tr["t"] >= cs) & (tr["t"] <= cs + SPAN)]
    gap = float(np.diff(t).max()) if t.size > 1 else 0.0
    return f"the plant's trace skips {gap:.2f} s" if gap > 0.5 else None


def embedded(tmp: Path, scenario: str, duration: float, *faults: str) -> Up:
    fl = [a for f in faults for a in ("--fault", f)]
    return steady(
        f"{scenario} with the C controller",
        lambda rd: hil_up(
            rd, "--controller", "embedded", "--scenario", scenario, *fl, duration=duration
        ),
        tmp,
        c_starved,
    )


def held_to_offline(up: Up, scenario: str) -> None:
    """The run's first SPAN s against the offline twin, with the built-in controller's
    bounds (tests/support/closed_loop.py), and on its way to the reference alike."""
    tr, cs, es = up.trace(), up.summary("controller"), up.summary("emulator")
    why = (
        f"emulator skipped {rigproc.skipped_share(es):.0%}, controller "
        f"{rigproc.skipped_share(cs):.0%}"
    )
    hil, off, msg = closed_loop.held_to_offline(tr, cs, scenario, SPAN, why)
    print(f"\n{msg}\n  {wire_line(up.report['wire'])}")
    assert abs(hil["dT1_final_error_K"] - off["dT1_final_error_K"]) <= 0.5, msg


def resumptions(up: Up) -> list[tuple[float, float, float]]:
    """(wall, largest heat step over its next 20 commands, its first command's distance
    from where it should start) at each return of the controller to RUNNING after a
    non-RUNNING command, from the tap's log.  Where it should start: the heat delivered
    (one of the newest PlantStatus frames with a right CRC: a takeover), or its last
    RUNNING command (a short blip, across which the slew carries on)."""
    wl = read_bus_log([up.run_dir / "bus.log"], CODEC)
    status = []
    for m in can.LogReader(str(up.run_dir / "bus.log")):
        if m.arbitration_id == CODEC.frame_id("PlantStatus"):
            d = CODEC.decode_unchecked(m)
            if d.crc_ok:
                status.append((m.timestamp, (d.signals["Tf1_act"], d.signals["Tf2_act"])))
    out = []
    run = wl.cmd_state == 1
    for i in np.flatnonzero(run[1:] & ~run[:-1]) + 1:
        u = wl.cmd_u[:, i : i + 21]
        steps = float(np.abs(np.diff(u, axis=1)).max())
        starts = [w for ts, w in status if ts <= wl.cmd_ts[i]][-3:]
        prev = np.flatnonzero(run[:i])
        if prev.size:
            starts.append(tuple(wl.cmd_u[:, prev[-1]]))
        start = min(max(abs(u[0, 0] - a), abs(u[1, 0] - b)) for a, b in starts)
        out.append((float(wl.cmd_ts[i]), steps, start))
    return out


@pytest.mark.vcan
def test_the_c_controller_on_paper_set1_and_its_faults(tmp_path: Path) -> None:
    faults = ("kill_controller:37:2", "silence:41:2", "corrupt:45:2:p=0.5")
    up = embedded(tmp_path, "paper-set1", 50.0, *faults)
    assert up.rc == 0, up.why()
    assert up.report["controller_kind"] == "embedded"
    held_to_offline(up, "paper-set1")  # the first 36 s, before any fault
    tr, es = up.trace(), up.summary("emulator")
    tf = tr["t"] - tr["control_start"]
    # Killed: the plant's watchdog cut the heat, and the C controller started again.
    assert up.report["faults"]["restarts"] == {"controller": 1}
    tripped = tr["mode"] == int(PlantMode.WATCHDOG_TRIPPED)
    assert tripped.any() and 37.0 <= float(tf[tripped][0]) <= 39.0 + WATCHDOG_S
    assert np.all(tr["u1"][tripped] == 0) and np.all(tr["u2"][tripped] == 0)
    # The plant silent: the controller went SAFE with zero heat and said why (CtrlStatus).
    wl = read_bus_log([up.run_dir / "bus.log"], CODEC)
    cs = tr["control_start"]
    safe = [(t - cs, f) for t, s, f in wl.transitions() if s == "SAFE"]
    assert any(41.0 <= t <= 43.5 and f == "SENSOR_STALE" for t, f in safe), safe
    safe_u = wl.cmd_u[:, wl.cmd_state == 2]
    assert safe_u.size and np.all(safe_u == 0)
    # Corrupted plant frames: counted by the controller and never taken (no SAFE for them).
    cs_sum = up.summary("controller")
    print(f"\nC controller after the faults: {json.dumps(cs_sum)[:400]}")
    assert cs_sum["rx_bad_crc"] > 0, cs_sum
    # Each return to RUNNING (after the restart, after the silence) is bumpless: the first
    # command from the heat delivered, then at most the takeover slew per cycle.
    res = resumptions(up)
    print(f"resumptions (wall, max step W, first vs delivered W): {res}")
    assert len(res) >= 2, res
    for _, step, start in res:
        assert start <= SLEW_STEP + Q_W + 200.0, res  # + the delivered heat's drift in 0.1 s
        assert step <= SLEW_STEP + Q_W, res
    assert es["interlocks"] == 0 and float(np.max(tr["x1"])) < RIG.emulator.interlock_dT_K
    # The campaign's judge on the same run: detection from the wire, no safety violation.
    from hil.studies.campaign.judge import analyze_run

    def only(f: str) -> dict[str, Any]:
        """The report as a campaign run of ``f`` alone would have it (the judge takes one
        fault per run): the other faults' injection records left out."""
        kind = f.split(":")[0]
        rep = json.loads(json.dumps(up.report))
        for src in (rep.get("faults"), (rep.get("emulator") or {}).get("faults")):
            if isinstance(src, dict):
                src["injected"] = [e for e in src.get("injected", []) if e.get("kind") == kind]
        return {**rep, "run_dir": str(up.run_dir), "up_rc": up.rc, "wall_s": 0.0}

    judged = {
        f: analyze_run(only(f), f, rig=RIG, codec=CODEC, baseline=None, duration=50.0)
        for f in faults
    }
    print(f"judged: { {f: r.get('detected') for f, r in judged.items()} }")
    for f, r in judged.items():
        assert r["safety_violations"] == [], (f, r)
    assert judged[faults[0]]["detected"]["state"] == PlantMode.WATCHDOG_TRIPPED.name
    assert judged[faults[1]]["detected"] == {
        **judged[faults[1]]["detected"],
        "by": "controller",
        "state": "SAFE",
        "fault_code": "SENSOR_STALE",
    }
    assert os.path.getsize(up.run_dir / "bus.log") > 0
