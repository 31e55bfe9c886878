"""A campaign run's detection of its fault: the changes of the controller, of the plant
and of the receivers' reject counters in the fault's window, matched against the
mechanisms expected for the fault (:func:`hil.studies.campaign.plan.expected`).

Only an expected mechanism counts as the fault's detection, a missing one is a
violation, and any other change is reported as such (:func:`detection`).  The
controller's changes come from its ``state`` events (the built-in one) or from the
CtrlState of its HeatCmd frames and the FaultCode of its CtrlStatus frames in the tap's
log (any other, :func:`controller_changes`); the plant's from the emulator's trace; a
watchdog trip carries how long the plant went without a command.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from hil.faults.spec import SUPERVISOR_KINDS, FaultSpec
from hil.protocol.enums import CtrlState, FaultCode, PlantMode
from hil.recording.buslog import read_bus_log, run_bus_logs
from hil.studies.campaign.plan import (
    DETECT_EARLY_S,
    DETECT_WINDOW_S,
    Expect,
    Mechanism,
    expected,
)
from hil.studies.campaign.trace import RUNNING, Trace
from hil.studies.rundir import controller_transitions, watchdog_trips

#: The emulator's counters of the frames it rejected.
REJECT_COUNTERS = ("rx_bad_crc", "rx_bad_counter", "rx_bad_length", "rx_out_of_range")
#: A trip's event and the trace tick it shows in may differ by this many plant ticks.
TRIP_MATCH_TICKS = 2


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
    fault's window (:func:`controller_changes_in`'s first)."""
    changes = controller_changes_in(transitions, t_start, t_end)
    return changes[0] if changes else None


def controller_changes(
    report: dict[str, Any], run_dir: Path, codec: Any
) -> list[tuple[float, str, str]]:
    """(plant time, state, fault) of the controller's changes: the built-in one's
    ``state`` events, any other's from the wire (:meth:`WireLog.transitions`)."""
    if report.get("controller_kind", "builtin") == "builtin":
        return controller_transitions(run_dir)
    return read_bus_log(run_bus_logs(run_dir), codec).transitions()


def controller_changes_in(
    transitions: list[tuple[float, str, str]], t_start: float, t_end: float
) -> list[dict[str, Any]]:
    """Every change of the controller away from RUNNING without a fault in the fault's
    window (from DETECT_EARLY_S before it to DETECT_WINDOW_S after it), in time order."""
    normal = (CtrlState.RUNNING.name, FaultCode.NONE.name)
    return [
        {"by": "controller", "at_s": round(t - t_start, 3), "state": state, "fault_code": code}
        for t, state, code in transitions
        if t_start - DETECT_EARLY_S <= t <= t_end + DETECT_WINDOW_S and (state, code) != normal
    ]


def plant_changes_in(
    run: Trace, f: FaultSpec, t0: float, trips: list[tuple[float, float]], tick_s: float
) -> list[dict[str, Any]]:
    """Every tick the plant leaves RUNNING from ``t0`` (controlled axis) until
    DETECT_WINDOW_S after the fault's end; a watchdog trip carries ``silent_s``, from
    the plant's own event at that tick."""
    prev = np.concatenate([[RUNNING], run.mode[:-1]])
    sel = (
        (run.tf >= t0)
        & (run.tf <= f.end_s + DETECT_WINDOW_S)
        & (run.mode != RUNNING)
        & (prev == RUNNING)
    )
    out = []
    for tf, mode in zip(run.tf[sel].tolist(), run.mode[sel].tolist(), strict=True):
        det: dict[str, Any] = {
            "by": "plant",
            "at_s": round(tf - t0, 3),
            "state": _mode_name(int(mode)),
            "fault_code": None,
        }
        if det["state"] == PlantMode.WATCHDOG_TRIPPED.name:
            near = [
                (abs(x - tf - run.cs), y)
                for x, y in trips
                if abs(x - tf - run.cs) < TRIP_MATCH_TICKS * tick_s
            ]
            det["silent_s"] = min(near)[1] if near else None
        out.append(det)
    return out


def counter_values(report: dict[str, Any]) -> dict[tuple[str, str], int | None]:
    """The receivers' reject counters of a run (who, counter) -> value (None: not
    reported, e.g. a controller that writes no summary)."""
    emu = report.get("emulator") or {}
    ctl = report.get("controller") or {}
    out: dict[tuple[str, str], int | None] = {
        ("plant", k): emu.get(k) for k in (*REJECT_COUNTERS, "rx_unknown")
    }
    rej = ctl.get("rx_rejected")
    if rej is None and any(isinstance(ctl.get(k), int) for k in REJECT_COUNTERS):
        rej = sum(int(ctl.get(k) or 0) for k in REJECT_COUNTERS)  # a C controller's summary
    out[("controller", "rx_rejected")] = rej
    sp = (ctl.get("privileged") or {}).get("SetPoints") if isinstance(ctl, dict) else None
    if isinstance(sp, dict):
        out[("controller", "setpoints_rejected")] = sum(
            int(v) for k, v in sp.items() if k not in ("accepted", "unauthenticated")
        )
        out[("controller", "setpoints_accepted")] = sum(
            int(v) for k, v in sp.items() if k in ("accepted", "unauthenticated")
        )
    else:
        out[("controller", "setpoints_rejected")] = None
    return out


def counter_rises(
    report: dict[str, Any], base_report: dict[str, Any] | None
) -> dict[tuple[str, str], tuple[int, int]]:
    """The reject counters that ended above the baseline run's: (value, baseline's)."""
    now = counter_values(report)
    base = counter_values(base_report or {})
    out = {}
    for key, v in now.items():
        if key[1] == "setpoints_accepted" or not isinstance(v, int):
            continue
        b = base.get(key)
        b = b if isinstance(b, int) else 0
        if v > b:
            out[key] = (v, b)
    return out


def _matches(m: Mechanism, ch: dict[str, Any]) -> bool:
    return (
        m.counter is None
        and ch["by"] == m.who
        and ch["state"] == m.state
        and (m.code is None or ch["fault_code"] == m.code)
    )


def _change_text(ch: dict[str, Any]) -> str:
    code = f"/{ch['fault_code']}" if ch.get("fault_code") else ""
    return f"{ch['by']} {ch['state']}{code} at {ch['at_s']:.2f} s"


def match_expected(
    expect: Expect,
    changes: list[dict[str, Any]],
    rises: dict[tuple[str, str], tuple[int, int]],
    *,
    observable: set[str],
) -> tuple[dict[str, Any], list[str]]:
    """The changes seen against the mechanisms expected: ``detections`` (per expected
    mechanism, its first occurrence), ``missing`` (expected, not seen), ``other_changes``
    (seen, not expected: never a detection) and the violations (a missing mechanism; a
    change where ``expect.quiet``).  ``observable``: the counters this run reports (a
    counter mechanism on another is unobservable, not missing)."""
    dets: dict[str, Any] = {}
    missing: list[str] = []
    unobservable: list[str] = []
    used: set[int] = set()
    for m in expect.mechanisms:
        if m.counter is not None:
            key = (m.who, m.counter)
            if key in rises:
                v, b = rises[key]
                dets[m.label()] = {
                    "by": m.who,
                    "at_s": None,
                    "counter": m.counter,
                    "value": v,
                    "baseline": b,
                }
            elif f"{m.who}.{m.counter}" not in observable:
                unobservable.append(m.label())
            else:
                missing.append(m.label())
            continue
        i = next((i for i, ch in enumerate(changes) if _matches(m, ch)), None)
        if i is None:
            missing.append(m.label())
        else:
            used.add(i)
            dets[m.label()] = changes[i]
    expected_counters = {(m.who, m.counter) for m in expect.mechanisms if m.counter}
    other = [_change_text(ch) for i, ch in enumerate(changes) if i not in used]
    other += [
        f"{w} {c} {v} (baseline {b})"
        for (w, c), (v, b) in rises.items()
        if (w, c) not in expected_counters
    ]
    violations = [
        f"expected {label} within {DETECT_WINDOW_S:g} s after the fault's end: none"
        for label in missing
    ]
    if expect.quiet:
        state_changes = [_change_text(ch) for ch in changes]
        if state_changes:
            violations.append(
                f"must change nothing ({expect.note or 'by design'}), but: "
                + ", ".join(state_changes[:3])
            )
    timed = [d for d in dets.values() if d.get("at_s") is not None]
    first = min(timed, key=lambda d: d["at_s"]) if timed else next(iter(dets.values()), None)
    res = {
        "expected": expect.labels(),
        "detections": dets,
        "missing": missing,
        "other_changes": other,
        "detected": None if missing or first is None else dict(first),
    }
    if unobservable:
        res["unobservable"] = unobservable
    return res, violations


def detection(
    run: Trace,
    f: FaultSpec,
    run_dir: Path,
    injected: list[dict[str, Any]],
    tick_s: float,
    transitions: list[tuple[float, str, str]] | None = None,
    *,
    expect: Expect | None = None,
    report: dict[str, Any] | None = None,
    base_report: dict[str, Any] | None = None,
) -> tuple[dict[str, Any], list[str]]:
    """The fault's detection by the mechanisms expected (``expect``, default
    :func:`~hil.studies.campaign.plan.expected`), everything else seen in its window
    as other changes; ``transitions``: the controller's changes (default: its ``state``
    events).  Returns (figures, violations)."""
    res: dict[str, Any] = {}
    t_start, t_end, t0, lag = fault_window(f, run.cs, injected)
    if lag is not None:
        res["injection_lag_s"] = lag
    if transitions is None:
        transitions = controller_transitions(run_dir)
    changes = controller_changes_in(transitions, t_start, t_end)
    if f.kind != "kill_emulator":
        i0 = int(np.searchsorted(run.tf, f.start_s))
        if i0 < run.mode.size and run.mode[i0] != RUNNING:
            res["disturbed_before"] = "plant not RUNNING at the fault's start"
        changes += plant_changes_in(run, f, t0, watchdog_trips(run_dir), tick_s)
    changes.sort(key=lambda c: c["at_s"])
    rep = report or {}
    observable = {f"{w}.{c}" for (w, c), v in counter_values(rep).items() if isinstance(v, int)}
    matched, violations = match_expected(
        expect if expect is not None else expected(f),
        changes,
        counter_rises(rep, base_report),
        observable=observable,
    )
    res.update(matched)
    return res, violations
