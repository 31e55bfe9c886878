"""A ``hil up`` run's report: its validity, the review of its recording, its text form.

:func:`judge_run` adds the run's verdict (:mod:`hil.runtime.validity`: VALID, or
INVALID with the reasons) from the daemons' summaries and events (the tap's log for a
controller that writes none), the faults injected and the recorder's exit status and
tallies; :func:`exit_status` turns it into the exit status.  :func:`write_report`
writes ``report.json`` so that it survives a crash: a temporary file, synced, renamed,
and the directory synced.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.errors import EXIT_FAILED, EXIT_INVALID, EXIT_OK

if TYPE_CHECKING:
    from hil.recording.buslog import WireLog


@dataclass
class UpResult:
    """How a run ended: its exit status, its report (None where another process reports
    it, e.g. the guest's ``hil up`` in the sandbox) and the failure, if any."""

    exit_code: int
    report: dict[str, Any] | None
    failure: str | None = None


def write_report(path: Path, report: Mapping[str, Any]) -> None:
    """``report`` as JSON at ``path``, durable: a temporary file, synced, renamed."""
    from hil.recording.rrd import fsync_dir

    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        with tmp.open("w") as fh:
            fh.write(json.dumps(report, indent=2, default=str) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def recorder_problems(code: int | None, events: Iterable[Mapping[str, Any]] = ()) -> list[str]:
    """What the recorder's exit status and its closing tally (the ``recorder`` event)
    say went wrong with the recording: empty when nothing did."""
    from hil.rig.supervisor import describe_exit

    out: list[str] = []
    tally = next((e for e in reversed(list(events)) if e.get("event") == "recorder"), None)
    if tally is not None:
        for key, what in (
            ("lost", "samples lost"),
            ("sink_errors", "write errors on the recording (a full disk?)"),
            ("malformed", "malformed samples"),
        ):
            n = tally.get(key)
            if isinstance(n, int) and n > 0:
                out.append(f"the recorder counted {n} {what}")
    if code is not None and code != 0:
        out.append(
            f"the recorder {describe_exit(code)}"
            + ("" if tally is not None else ", without its closing tally")
        )
    return out


#: How a controller that is not the built-in one is named in the verdict, by kind.
CONTROLLER_LABELS = {
    "embedded": "the C controller (--controller embedded)",
    "cmd": "the controller of --controller-cmd",
    "none": "the controller on the bus (--controller none)",
}


def bridge_sessions(wl: WireLog) -> WireLog:
    """``wl`` with its clock carried across a restart of the plant (a new session's
    PlantClock starts again from 0): until the new session's first PlantClock, times map
    onto the old clock at its own rate, as the faults' windows and the built-in
    controller's events do, instead of being interpolated towards the new clock."""
    import dataclasses

    import numpy as np

    ts, sim = wl.clock_ts, wl.clock_sim
    breaks = np.flatnonzero(np.diff(sim) < 0)
    if breaks.size == 0:
        return wl
    add_ts, add_sim = [], []
    for k in breaks:
        lo = max(0, int(k) - 10)  # the old session's rate over its last few frames
        span = ts[k] - ts[lo]
        rate = (sim[k] - sim[lo]) / span if span > 0 else 0.0
        at = ts[k + 1] - 1e-6
        add_ts.append(at)
        add_sim.append(sim[k] + rate * (at - ts[k]))
    order = np.argsort(np.concatenate([ts, add_ts]), kind="stable")
    return dataclasses.replace(
        wl,
        clock_ts=np.concatenate([ts, add_ts])[order],
        clock_sim=np.concatenate([sim, add_sim])[order],
    )


def controller_stale(
    report: Mapping[str, Any], run_dir: Path, *, dbc: str | Path | None = None
) -> tuple[list[float | None], dict[str, Any]]:
    """The sim times the controller went SAFE on stale data, and what else
    :func:`hil.runtime.validity.judge` needs to say where they come from.

    The built-in controller's are its ``state`` events.  Any other writes none: its
    episodes are read from the wire, the tap's log
    (:func:`hil.recording.buslog.read_bus_log`, :func:`bridge_sessions`,
    :func:`hil.runtime.validity.wire_episodes`), as the campaign's judge reads its
    decisions.  A run without a tap log cannot count them, and the verdict says so."""
    from hil.runtime.events import read_events

    kind = str(report.get("controller_kind") or "builtin")
    if kind == "builtin":
        stale = [
            e.get("t")
            for e in read_events(run_dir / "controller.events.jsonl", event="state")
            if e.get("to") == "SAFE" and e.get("fault") == "SENSOR_STALE"
        ]
        return stale, {"stale_from": "controller events"}
    from hil.protocol.codec import Codec
    from hil.recording.buslog import read_bus_log, run_bus_logs
    from hil.resources import shipped_path
    from hil.runtime.validity import wire_episodes

    label = CONTROLLER_LABELS.get(kind, f"the controller ({kind})")
    logs = [p for p in run_bus_logs(run_dir) if p.stat().st_size > 0]
    if not logs:
        why = (
            f"stale-data episodes of {label}: not counted, the run has no tap log "
            f"({run_dir / 'bus.log'}) to read its states from"
        )
        return [], {"stale_counted": False, "not_counted": [why]}
    codec = Codec() if dbc is None else Codec(shipped_path(dbc))
    ep = wire_episodes(bridge_sessions(read_bus_log(logs, codec)).transitions())
    return list(ep.stale_at), {
        "stale_from": f"the tap's log ({', '.join(p.name for p in logs)})",
        "unexplained_at": ep.unexplained_at,
    }


def judge_run(
    report: dict[str, Any],
    run_dir: Path,
    *,
    bounds: object,
    faults: Iterable[object] = (),
    duration: float | None = None,
    early: Iterable[str] = (),
    dbc: str | Path | None = None,
) -> dict[str, Any]:
    """Add ``validity`` (:func:`hil.runtime.validity.judge`) to ``report`` and return it:
    the daemons' skipped cycles, the controller's stale episodes
    (:func:`controller_stale`; ``dbc``: the rig file's ``bus.dbc``, to read the tap's
    log with) and the plant's watchdog trips outside the faults' windows, the
    recorder's status and tallies, and ``early``: why the run was stopped in its first
    seconds (:mod:`hil.rig.pace`)."""
    from hil.runtime.events import read_events
    from hil.runtime.validity import Bounds, judge

    loops: dict[str, tuple[int, int]] = {}
    for name in ("emulator", "controller"):
        summary = report.get(name)
        if isinstance(summary, dict) and isinstance(summary.get("cycles"), int):
            loops[name] = (int(summary["cycles"]), int(summary.get("overruns") or 0))
    ctl = report.get("controller") if isinstance(report.get("controller"), dict) else {}
    t0 = ctl.get("t0") if isinstance(ctl, dict) else None
    if t0 is None and isinstance(report.get("emulator"), dict):
        t0 = report["emulator"].get("control_start")  # no controller summary: the plant's
    windows: list[tuple[float, float]] = []
    if isinstance(t0, (int, float)):
        for f in faults:
            start = float(getattr(f, "start_s", 0.0))
            windows.append((t0 + start, t0 + start + float(getattr(f, "duration_s", 0.0))))
    stale, counted = controller_stale(report, run_dir, dbc=dbc)
    trips = [
        e.get("t") for e in read_events(run_dir / "emulator.events.jsonl", event="watchdog_trip")
    ]
    control_end = t0 + duration if isinstance(t0, (int, float)) and duration else None
    rec: list[str] = []
    codes = report.get("exit_codes") or {}
    if "recorder" in codes:
        rec_events = read_events(run_dir / "recorder.events.jsonl")
        rec = recorder_problems(codes.get("recorder"), rec_events)
    extra = [*early, *rec]
    verdict = judge(
        loops=loops,
        stale_at=stale,
        trips_at=trips,
        fault_windows=windows,
        control_end=control_end,
        bounds=Bounds.of(bounds),
        extra=extra,
        **counted,
    )
    report["validity"] = {**verdict.as_dict(), "recorder": rec}
    return report["validity"]


def exit_status(
    failure: str | None, report: Mapping[str, Any] | None, *, signal_code: int | None = None
) -> int:
    """0; the signal's status (130/143) or 5 for a failed run; 6 for an INVALID one."""
    if failure:
        return signal_code or EXIT_FAILED
    v = (report or {}).get("validity")
    if isinstance(v, dict) and v.get("verdict") == "INVALID":
        return EXIT_INVALID
    return EXIT_OK


def invalid_reasons(report: Mapping[str, Any] | None) -> list[str]:
    """The reasons of an INVALID verdict (empty for a VALID run or none judged)."""
    v = (report or {}).get("validity")
    if isinstance(v, dict) and v.get("verdict") == "INVALID":
        return [str(r) for r in v.get("reasons") or []]
    return []


def review_into(
    report: dict[str, Any], rec: Path, *, review: bool, scenario: Any = None
) -> str | None:
    """Put the recording (and with ``review``, ``hil review``'s metrics of it) into
    ``report``; the failure, if the review failed."""
    from hil.errors import HilError
    from hil.recording.review import review_recording

    report["recording"] = str(rec)
    if not review:
        return None
    try:
        report["metrics"] = review_recording(rec, scenario)
    except HilError as exc:
        return f"review of {rec} failed: {exc}"
    return None


def render_report(report: dict[str, Any], *, as_json: bool) -> str:
    """The report as JSON, or as the few lines a person reads after a run."""
    if as_json:
        return json.dumps(report, indent=2, default=str)
    from hil.reports.tables import metrics_table

    lines: list[str] = []
    v = report.get("validity")
    if isinstance(v, dict):
        why = "; ".join(str(r) for r in v.get("reasons") or [])
        lines.append(
            f"run {v.get('verdict')}" + (f": {why} -- its figures do not count" if why else "")
        )
        lines += [f"  not counted: {note}" for note in v.get("not_counted") or []]
    m = report.get("metrics")
    if isinstance(m, dict):
        lines.append(
            metrics_table(
                m,
                title=f"{report['scenario']}: HIL run, from the "
                f"recording {report.get('recording')}",
            )
        )
    c = report.get("controller")
    if isinstance(c, dict):
        lines.append(
            f"  controller: {c.get('cycles')} cycles, {c.get('overruns')} overruns, "
            f"lateness p99 {1e6 * (c.get('lateness_p99') or 0):.0f} us, "
            f"sensor-to-command p99 {1e6 * (c.get('latency_p99') or 0):.0f} us"
        )
    w = report.get("wire")
    if isinstance(w, dict):
        from hil.recording.review import timing_rows

        own = c if isinstance(c, dict) else None
        for k, v in timing_rows({"wire": w, "controller_timing": own}):
            lines.append(f"  {k}: {v}")
    mem = report.get("memory")
    if isinstance(mem, dict) and mem:
        parts = [
            f"{name} {s['rss_start_MiB']:.1f} -> {s['rss_end_MiB']:.1f}"
            for name, series in mem.items()
            for s in series
            if s.get("samples")
        ]
        lines.append(f"  resident memory (MiB, first -> last sample): {', '.join(parts)}")
    if "time_to_first_control_s" in report:
        lines.append(
            f"  time from `hil up` to the first controlled cycle: "
            f"{report['time_to_first_control_s']:.2f} s; wall time "
            f"{report['wall_s']:.1f} s"
        )
    return "\n".join(lines)
