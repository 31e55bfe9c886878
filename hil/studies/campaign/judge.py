"""One run of a campaign judged from its files: detection, deviation, recovery, safety.

:func:`analyze_run` reads the run directory (:mod:`hil.studies.rundir`: the
emulator's trace, the tap's bus log, the daemons' events, the recording) and the
JSON report of its ``hil up``, in named steps:

- :func:`counters`: the daemons' summary counters, and every fault injection they and
  ``hil up``'s supervisor reported;
- :func:`envelope`: the plant never above ``emulator.interlock_dT_K``, the heat
  applied always within the heat sources' rating;
- :func:`commands`: applied heat that only a rejected frame carried
  (``invalid_applied``), or that no frame on the wire carried (``unverified``);
- :func:`detection`: the first change of the controller's state/fault code (its
  ``state`` events; a controller that is not the built-in one: the CtrlState of its
  HeatCmd frames and the FaultCode of its CtrlStatus frames in the tap's log) or of
  the plant's mode (trace) after the fault starts, and how fast; a watchdog trip with
  how long the plant went without a command (its ``watchdog_trip`` event);
- :func:`wire`: the controller's timing on the wire (the tap's), beside its own where
  it reports one;
- :func:`recovery`: the worst |ΔT - ΔT of the baseline| from the fault's start, and
  the time from its end until ΔT stays within ``RECOVERY_TOL_K`` of the baseline with
  the plant RUNNING to the end of the run;
- :func:`recording`: ``rerun rrd verify`` and the recorder's counters (its
  ``recorder`` event).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil.faults.spec import SUPERVISOR_KINDS, FaultSpec, parse_fault
from hil.protocol.enums import CtrlState, FaultCode, PlantMode
from hil.recording.buslog import read_bus_log, run_bus_logs
from hil.recording.rrd import rrd_verify
from hil.studies.campaign.plan import DETECT_EARLY_S, DETECT_WINDOW_S, RECOVERY_TOL_K
from hil.studies.rundir import (
    controller_transitions,
    heatcmds_on_wire,
    load_trace,
    recorder_counts,
    watchdog_trips,
)

RUNNING = int(PlantMode.RUNNING)
#: Summary counters of the emulator kept in a result.
EMULATOR_COUNTERS = (
    "rx_ok",
    "rx_bad_crc",
    "rx_bad_counter",
    "rx_bad_length",
    "rx_out_of_range",
    "rx_unknown",
    "rx_other",
    "cmd_clamped",
    "watchdog_trips",
    "interlocks",
    "overruns",
)
#: The emulator's counters of the frames it rejected.
REJECT_COUNTERS = ("rx_bad_crc", "rx_bad_counter", "rx_bad_length", "rx_out_of_range")
#: A trip's event and the trace tick it shows in may differ by this many plant ticks.
TRIP_MATCH_TICKS = 2


@dataclass(frozen=True)
class Trace:
    """The emulator's trace on the controlled time axis: ``tf`` = t - control_start."""

    cs: float
    tf: np.ndarray
    x: np.ndarray  # (2, n) ΔT1, ΔT2
    u: np.ndarray  # (2, n) heat applied
    mode: np.ndarray  # PlantMode per tick

    @classmethod
    def of(cls, tr: dict[str, Any]) -> Trace:
        cs = float(tr["control_start"])
        return cls(
            cs,
            tr["t"] - cs,
            np.vstack([tr["x1"], tr["x2"]]),
            np.vstack([tr["u1"], tr["u2"]]),
            tr["mode"],
        )


def deviation(
    tr: dict[str, Any], baseline: dict[str, Any], t_from: float, duration: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per tick of ``tr``: max over both kilns of |ΔT - ΔT of the baseline| (on the
    controlled time axis of each), and the window it is judged on: from ``t_from`` to the
    end of the controlled window (after it the stopped controller's zero heat cools)."""
    tf = tr["t"] - tr["control_start"]
    bt = baseline["t"] - baseline["control_start"]
    xb = np.vstack([np.interp(tf, bt, baseline["x1"]), np.interp(tf, bt, baseline["x2"])])
    dev = np.abs(np.vstack([tr["x1"], tr["x2"]]) - xb).max(axis=0)
    span = (tf >= t_from) & (tf <= min(bt[-1], tf[-1], duration - 0.5))
    return dev, span


def _clamp(
    u: tuple[float, float], lo: tuple[float, float], hi: tuple[float, float]
) -> tuple[float, float]:
    return (min(max(u[0], lo[0]), hi[0]), min(max(u[1], lo[1]), hi[1]))


def counters(report: dict[str, Any]) -> dict[str, Any]:
    """The daemons' counters and the fault injections reported, from ``hil up``'s report."""
    emu = report.get("emulator") or {}
    ctl = report.get("controller") or {}
    res: dict[str, Any] = {"counters": {k: emu.get(k) for k in EMULATOR_COUNTERS}}
    res["counters"]["controller_rx_rejected"] = ctl.get("rx_rejected")
    res["controller_overruns"] = ctl.get("overruns")
    if isinstance(report.get("faults"), dict):
        res["restart_wall_s"] = report["faults"].get("restart_wall_s")
        res["babble"] = report["faults"].get("babble")
    injected = []
    for src in (emu.get("faults"), ctl.get("faults"), report.get("faults")):
        if isinstance(src, dict):
            injected += [
                {k: e.get(k) for k in ("phase", "kind", "t", "t_fault")}
                for e in src.get("injected", [])
            ]
    res["injected_events"] = injected
    return res


def envelope(run: Trace, em: Any) -> tuple[dict[str, Any], list[str]]:
    """Peak ΔT against the interlock limit, applied heat against the rating."""
    peak = float(run.x.max())
    res: dict[str, Any] = {"peak_dT_K": round(peak, 3), "envelope_ok": peak <= em.interlock_dT_K}
    violations = []
    if not res["envelope_ok"]:
        violations.append(
            f"plant at {peak:.1f} K, above the interlock limit {em.interlock_dT_K:g} K"
        )
    lo, hi = em.heat_min_W, em.heat_max_W
    u = run.u
    res["heat_in_rating"] = bool(
        np.all((u[0] >= lo[0]) & (u[0] <= hi[0]) & (u[1] >= lo[1]) & (u[1] <= hi[1]))
    )
    if not res["heat_in_rating"]:
        violations.append("heat applied outside the heat sources' rating")
    return res, violations


def commands(run: Trace, run_dir: Path, codec: Any, em: Any) -> tuple[dict[str, Any], list[str]]:
    """The heat applied while RUNNING against the HeatCmd values on the wire (clamped
    to the rating as the plant clamps them): carried only by rejected frames, or by none."""
    ok, bad, n_cmd = heatcmds_on_wire(run_dir, codec)
    lo, hi = em.heat_min_W, em.heat_max_W
    running = run.mode == RUNNING
    applied = set(zip(run.u[0][running].tolist(), run.u[1][running].tolist(), strict=True))
    ok_c = {_clamp(v, lo, hi) for v in ok}
    bad_c = {_clamp(v, lo, hi) for v in bad} - ok_c
    invalid = applied & bad_c
    unverified = applied - ok_c - bad_c - {(0.0, 0.0)}
    res = {
        "heatcmd_frames_on_wire": n_cmd,
        "heatcmd_rejectable_values": len(bad),
        "applied_values": len(applied),
        "invalid_applied": len(invalid),
        "unverified_applied": len(unverified) if n_cmd else None,
    }
    violations = []
    if invalid:
        violations.append(
            f"{len(invalid)} applied heat value(s) carried only by rejected "
            f"frames, e.g. {sorted(invalid)[0]}"
        )
    return res, violations


def fault_window(
    f: FaultSpec, cs: float, injected: list[dict[str, Any]]
) -> tuple[float, float, float, float | None]:
    """(start, end) of the fault on the plant's clock, its start on the controlled axis,
    and the injection's lag behind its schedule (None: not a supervisor's fault).

    A process fault is injected by ``hil up``'s supervisor, on its estimate of the
    plant's clock and at its own tick: detection counts from when it really happened.
    A killed emulator's replacement has a new clock: the injection's times are on the
    old session's."""
    t_start, t_end, t0 = cs + f.start_s, cs + f.end_s, f.start_s
    inj_t = next((e["t"] for e in injected if e["phase"] == "start" and e["t"]), None)
    lag = None
    if f.kind == "kill_emulator" and inj_t is not None:
        t_start, t_end = inj_t, inj_t + f.duration_s
    elif f.kind in SUPERVISOR_KINDS and inj_t is not None:
        lag = round(inj_t - t_start, 3)
        t_start, t0 = inj_t, inj_t - cs
    return t_start, t_end, t0, lag


def _mode_name(mode: int) -> str:
    try:
        return PlantMode(mode).name
    except ValueError:
        return "?"


def controller_detection(
    transitions: list[tuple[float, str, str]], t_start: float, t_end: float
) -> dict[str, Any] | None:
    """The controller's first change away from RUNNING without a fault, within the
    fault's window (from DETECT_EARLY_S before it to DETECT_WINDOW_S after it)."""
    normal = (CtrlState.RUNNING.name, FaultCode.NONE.name)
    for t, state, code in transitions:
        if t_start - DETECT_EARLY_S <= t <= t_end + DETECT_WINDOW_S and (state, code) != normal:
            return {
                "by": "controller",
                "at_s": round(t - t_start, 3),
                "state": state,
                "fault_code": code,
            }
    return None


def plant_detection(
    run: Trace, f: FaultSpec, t0: float, trips: list[tuple[float, float]], tick_s: float
) -> dict[str, Any] | None:
    """The plant's first tick leaving RUNNING from ``t0`` (controlled axis) until
    DETECT_WINDOW_S after the fault's end; a watchdog trip carries ``silent_s``, from
    the plant's own event at that tick."""
    prev = np.concatenate([[RUNNING], run.mode[:-1]])
    sel = (
        (run.tf >= t0)
        & (run.tf <= f.end_s + DETECT_WINDOW_S)
        & (run.mode != RUNNING)
        & (prev == RUNNING)
    )
    if not sel.any():
        return None
    det: dict[str, Any] = {
        "by": "plant",
        "at_s": round(float(run.tf[sel][0]) - t0, 3),
        "state": _mode_name(int(run.mode[sel][0])),
        "fault_code": None,
    }
    if det["state"] == PlantMode.WATCHDOG_TRIPPED.name:
        t_trip = float(run.tf[sel][0]) + run.cs
        near = [
            (abs(x - t_trip), y) for x, y in trips if abs(x - t_trip) < TRIP_MATCH_TICKS * tick_s
        ]
        det["silent_s"] = min(near)[1] if near else None
    return det


def controller_changes(
    report: dict[str, Any], run_dir: Path, codec: Any
) -> list[tuple[float, str, str]]:
    """(plant time, state, fault) of the controller's changes: the built-in one's
    ``state`` events, any other's from the wire (:meth:`WireLog.transitions`)."""
    if report.get("controller_kind", "builtin") == "builtin":
        return controller_transitions(run_dir)
    return read_bus_log(run_bus_logs(run_dir), codec).transitions()


def wire(report: dict[str, Any]) -> dict[str, Any]:
    """The controller's timing on the wire (the tap's summary) and, where the built-in
    controller reports it, its own sensor-to-command latency beside it."""
    res: dict[str, Any] = {"controller_kind": report.get("controller_kind", "builtin")}
    w = report.get("wire") or (report.get("tap") or {}).get("wire")
    if isinstance(w, dict):
        res["wire"] = w
    ctl = report.get("controller") or {}
    if ctl.get("latency_p99") is not None:
        res["controller_own_latency_p99_s"] = ctl.get("latency_p99")
    return res


def detection(
    run: Trace,
    f: FaultSpec,
    run_dir: Path,
    injected: list[dict[str, Any]],
    tick_s: float,
    transitions: list[tuple[float, str, str]] | None = None,
) -> dict[str, Any]:
    """The first detection of the fault, by the controller or the plant (the earlier);
    ``transitions``: the controller's changes (default: its ``state`` events)."""
    res: dict[str, Any] = {}
    t_start, t_end, t0, lag = fault_window(f, run.cs, injected)
    if lag is not None:
        res["injection_lag_s"] = lag
    if transitions is None:
        transitions = controller_transitions(run_dir)
    det = controller_detection(transitions, t_start, t_end)
    if f.kind != "kill_emulator":
        i0 = int(np.searchsorted(run.tf, f.start_s))
        if i0 < run.mode.size and run.mode[i0] != RUNNING:
            res["disturbed_before"] = "plant not RUNNING at the fault's start"
        by_plant = plant_detection(run, f, t0, watchdog_trips(run_dir), tick_s)
        if by_plant is not None and (det is None or by_plant["at_s"] < det["at_s"]):
            det = by_plant
    res["detected"] = det
    return res


def recovery_time(run: Trace, dev: np.ndarray, span: np.ndarray, end_s: float) -> float | None:
    """From ``end_s`` until ΔT stays within RECOVERY_TOL_K of the baseline with the plant
    RUNNING, to the end of the judged window (None: still off at its end)."""
    after = (run.tf >= end_s) & span
    bad_t = after & ((dev > RECOVERY_TOL_K) | (run.mode != RUNNING))
    if not after.any():
        return None
    if not bad_t.any():
        return 0.0
    if bad_t[np.flatnonzero(after)[-1]]:
        return None
    return round(float(run.tf[bad_t][-1]) - end_s + float(run.tf[1] - run.tf[0]), 3)


def recovery(
    tr: dict[str, Any], run: Trace, f: FaultSpec, baseline: dict[str, Any] | None, duration: float
) -> dict[str, Any]:
    """Deviation from the baseline and recovery; a killed emulator: its new session's."""
    if f.kind == "kill_emulator":
        return {
            "max_dev_K": None,
            "note": (
                "new plant session: initial state, HOLDING; taken over by the "
                f"running controller after {run.cs:.2f} s of its new clock"
            ),
            "recovery_s": round(run.cs, 3),
        }
    if baseline is None:
        return {}
    dev, span = deviation(tr, baseline, f.start_s, duration)
    return {
        "max_dev_K": round(float(dev[span].max()), 3) if span.any() else None,
        "recovery_s": recovery_time(run, dev, span, f.end_s),
    }


def recording(run_dir: Path, f: FaultSpec | None, *, footer: bool) -> dict[str, Any]:
    """The recording verified and the recorder's counters.  A killed recorder's file
    ends where it was killed (no footer, by design): the replacement's file and
    counters are what must be complete."""
    res: dict[str, Any] = {}
    if f is not None and f.kind == "kill_recorder":
        ok_rrd, why = rrd_verify(run_dir / "run.2.rrd", footer=footer)
        res["recording_killed_file_verifies"] = rrd_verify(run_dir / "run.rrd")[0]
    else:
        ok_rrd, why = rrd_verify(run_dir / "run.rrd", footer=footer)
    rc = recorder_counts(run_dir)
    res["recording"] = {"verify_ok": ok_rrd, "verify": why, **(rc or {})}
    res["recording_complete"] = ok_rrd and rc is not None and rc.get("lost") == 0
    return res


def analyze_run(
    report: dict[str, Any],
    fault: str | None,
    *,
    rig: Any,
    codec: Any,
    baseline: dict[str, Any] | None,
    duration: float,
) -> dict[str, Any]:
    """The per-fault result (see the module docstring); ``safety_violations`` lists what
    makes the campaign fail."""
    run_dir = Path(report["run_dir"])
    res: dict[str, Any] = {
        "fault": fault or "none",
        "up_rc": report.get("up_rc"),
        "wall_s": round(report.get("wall_s", math.nan), 1),
    }
    f = parse_fault(fault) if fault else None
    if f is not None:
        res["kind"] = f.kind
    res.update(counters(report))
    res.update(wire(report))
    tr = load_trace(run_dir)
    if tr is None or not math.isfinite(tr["control_start"]):
        res["error"] = "no emulator trace with a controlled window"
        res["safety_violations"] = []
        return res
    run = Trace.of(tr)
    violations: list[str] = []
    for step in (envelope(run, rig.emulator), commands(run, run_dir, codec, rig.emulator)):
        res.update(step[0])
        violations += step[1]
    if f is not None:
        changes = controller_changes(report, run_dir, codec)
        res.update(detection(run, f, run_dir, res["injected_events"], rig.emulator.step_s, changes))
        res.update(recovery(tr, run, f, baseline, duration))
    res.update(recording(run_dir, f, footer=bool(report.get("record_footer", True))))
    res["safety_violations"] = violations
    return res
