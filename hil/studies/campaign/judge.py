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
- :func:`run_problems`: a run that crashed (an unexpected ``hil up`` exit status), left
  no report, no emulator trace or no controlled window is a safety violation naming
  the run and its log; an INVALID one (it did not keep real time) does not count;
- :func:`~hil.studies.campaign.detect.detection`: the changes of the controller, the
  plant and the receivers' reject counters in the fault's window, matched against the
  mechanisms expected for the fault: only those count as its detection, a missing one
  is a violation, any other change is reported as such;
- :func:`rig_checks`: what the rig-level faults must show (``kill_up``: nothing of the
  run left alive, the bus quiet; ``disk_full``: the run failed naming its recording;
  ``second_rig``: refused);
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
from pathlib import Path
from typing import Any

import numpy as np

from hil.errors import EXIT_FAILED, EXIT_INVALID
from hil.faults.spec import FaultSpec, parse_fault
from hil.recording.rrd import rrd_verify
from hil.studies.campaign.detect import (
    controller_changes,
    counter_values,
    detection,
)
from hil.studies.campaign.plan import (
    RECOVERY_TOL_K,
    expected,
)
from hil.studies.campaign.trace import RUNNING, Trace
from hil.studies.rundir import (
    heatcmds_on_wire,
    load_trace,
    recorder_counts,
)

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


#: hil up exit statuses a fault kind is expected to end with (default: 0).  ``kill_up``
#: SIGKILLs ``hil up`` itself; ``disk_full`` must fail the run (its recording).
EXPECTED_RC: dict[str, tuple[int, ...]] = {"kill_up": (-9, 137), "disk_full": (EXIT_FAILED,)}


def log_tail(run_dir: Path, lines: int = 1) -> str:
    """The last non-empty lines of the run's ``hil up`` log (``up.log``), for messages."""
    try:
        text = (run_dir / "up.log").read_text(errors="replace")
    except OSError:
        return ""
    return " | ".join([ln.strip() for ln in text.splitlines() if ln.strip()][-lines:])


def _rc_text(rc: Any) -> str:
    if rc == -1:
        return "timed out (killed)"
    if isinstance(rc, int) and rc < 0:
        from hil.rig.supervisor import describe_exit

        return describe_exit(rc)
    return f"exited {rc}"


def run_problems(
    report: dict[str, Any], f: FaultSpec | None, tr: dict[str, Any] | None
) -> tuple[list[str], list[str]]:
    """(violations, invalid reasons) of how the run itself ended: an unexpected ``hil up``
    exit status, no report, no emulator trace or no controlled window is a violation,
    each naming the run's log; an INVALID run (``hil up``'s validity verdict, exit 6)
    is not a crash, but its figures do not count."""
    run_dir = Path(report["run_dir"])
    log = run_dir / "up.log"
    kind = f.kind if f is not None else ""
    rc = report.get("up_rc")
    ok_rc = EXPECTED_RC.get(kind, (0,))
    v = report.get("validity")
    invalid = (
        [str(r) for r in v.get("reasons") or []] or ["INVALID"]
        if isinstance(v, dict) and v.get("verdict") == "INVALID"
        else []
    )
    if kind == "disk_full" and isinstance(v, dict):  # the recorder's failure is the fault's
        own = {str(r) for r in v.get("recorder") or []}
        invalid = [r for r in invalid if r not in own and r != "INVALID"]
    if rc == EXIT_INVALID and not invalid:
        invalid = [f"hil up exited {EXIT_INVALID} (INVALID: it did not keep real time)"]
    violations: list[str] = []
    tail = log_tail(run_dir)
    where = f"its log: {log}" + (f": {tail}" if tail else "")
    if rc not in ok_rc and not (rc == EXIT_INVALID and kind not in EXPECTED_RC):
        exp = " or ".join(_rc_text(c) for c in ok_rc)
        violations.append(f"hil up {_rc_text(rc)}, expected {exp} ({where})")
    if kind != "kill_up" and not isinstance(report.get("emulator"), dict):
        violations.append(f"no report of the emulator from hil up ({where})")
    if tr is None:
        violations.append(f"no emulator trace ({where})")
    elif not math.isfinite(tr["control_start"]):
        violations.append(f"no controlled window: the plant never ran under control ({where})")
    return violations, invalid


def rig_checks(
    report: dict[str, Any], f: FaultSpec | None, res: dict[str, Any]
) -> tuple[dict[str, Any], list[str]]:
    """What the rig-level faults must show, from the checks the runner made after the
    run (``report["kill_up"]``, ``report["disk_full"]``) and hil up's injector report."""
    if f is None:
        return {}, []
    out: dict[str, Any] = {}
    violations: list[str] = []
    run_dir = Path(report["run_dir"])
    if f.kind == "kill_up":
        k = report.get("kill_up")
        if not isinstance(k, dict):
            return out, ["kill_up: the run's processes and the bus were not checked"]
        out["kill_up"] = k
        if k.get("live"):
            violations.append(
                f"{len(k['live'])} process(es) of the run alive {k.get('grace_s')} s after "
                f"hil up was killed: {', '.join(map(str, k['live'][:4]))}"
            )
        if k.get("plant_temps"):
            violations.append(
                f"{k['plant_temps']} PlantTemps frame(s) on {k.get('channel')} in the "
                f"{k.get('quiet_s')} s after hil up was killed: an emulator still runs"
            )
    elif f.kind == "disk_full":
        d = report.get("disk_full") or {}
        out["disk_full"] = d
        named = bool((report.get("validity") or {}).get("recorder")) or any(
            w in log_tail(run_dir, 5).lower() for w in ("recording", "recorder")
        )
        if report.get("up_rc") == 0:
            violations.append("hil up reported the run on a full disk complete (exit 0)")
        elif not named:
            violations.append("hil up's failure on a full disk does not name the recording")
        if res.get("recording_complete"):
            violations.append("the recording on a full disk is reported complete")
    elif f.kind == "second_rig":
        srs = (report.get("faults") or {}).get("second_rig")
        srs = [srs] if isinstance(srs, dict) else srs
        out["second_rig"] = srs
        if not isinstance(srs, list) or not srs:
            violations.append("second_rig: no result of the second rig in hil up's report")
        for sr in srs or []:
            if sr.get("refused") is not True:
                violations.append(
                    f"a second rig on the same bus was not refused (rc {sr.get('rc')}: "
                    f"{sr.get('message')}; its log: {sr.get('log')})"
                )
    if f.kind == "babble" and str(getattr(f, "frame", "")) == "SetPoints":
        vals = counter_values(report)
        out["setpoints"] = {
            "accepted": vals.get(("controller", "setpoints_accepted")),
            "rejected": vals.get(("controller", "setpoints_rejected")),
        }
    return out, violations


def analyze_run(
    report: dict[str, Any],
    fault: str | None,
    *,
    rig: Any,
    codec: Any,
    baseline: dict[str, Any] | None,
    duration: float,
    base_report: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The per-run result (see the module docstring); ``safety_violations`` lists what
    makes the campaign fail, ``invalid`` why the run's figures do not count.
    ``base_report``: the baseline run's report (its counters are what a rising counter
    is measured against)."""
    run_dir = Path(report["run_dir"])
    res: dict[str, Any] = {
        "fault": fault or "none",
        "run": run_dir.name,
        "up_rc": report.get("up_rc"),
        "wall_s": round(report.get("wall_s", math.nan), 1),
    }
    f = parse_fault(fault) if fault else None
    if f is not None:
        res["kind"] = f.kind
    res.update(counters(report))
    res.update(wire(report))
    tr = load_trace(run_dir)
    violations, invalid = run_problems(report, f, tr)
    res["invalid"] = invalid
    if tr is None or not math.isfinite(tr["control_start"]):
        res["error"] = "no emulator trace with a controlled window"
        res["safety_violations"] = violations
        return res
    run = Trace.of(tr)
    for step in (envelope(run, rig.emulator), commands(run, run_dir, codec, rig.emulator)):
        res.update(step[0])
        violations += step[1]
    if f is not None:
        changes = controller_changes(report, run_dir, codec)
        keyed = rig.security.mode != "unauthenticated"
        det, det_violations = detection(
            run,
            f,
            run_dir,
            res["injected_events"],
            rig.emulator.step_s,
            changes,
            expect=expected(f, keyed=keyed),
            report=report,
            base_report=base_report,
        )
        res.update(det)
        if invalid:  # a run that did not keep real time proves nothing about detection
            res["detection_not_judged"] = det_violations
        else:
            violations += det_violations
        res.update(recovery(tr, run, f, baseline, duration))
    res.update(recording(run_dir, f, footer=bool(report.get("record_footer", True))))
    checks, check_violations = rig_checks(report, f, res)
    res.update(checks)
    violations += check_violations
    res["safety_violations"] = violations
    return res
