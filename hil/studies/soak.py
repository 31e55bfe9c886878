"""``hil soak``: one long recorded ``hil up`` run with a fault every few minutes.

What a long run shows that the short campaign runs do not: resident memory of
every process at the start and the end (and after a warm-up), overruns over the
hour, frames and telemetry samples lost, and whether the plant stayed safe and
was taken back after every fault.  The faults rotate through :data:`ROTATION`
(the in-process kinds: processes are not killed, so each one lives the whole run
and its memory growth is its own).

Frames lost: the tap's candump log is the bus as a third node saw it.  Every gap
in a frame's E2E counter there is a lost (or, during a ``duplicate``/``replay``
fault, a repeated) frame; gaps inside a fault's window (widened by
:data:`FAULT_MARGIN_S` on each side) are the fault's, the rest are losses.
"""

from __future__ import annotations

import json
import math
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from hil.faults.spec import parse_fault
from hil.protocol.enums import CtrlState, PlantMode
from hil.runtime.memory import WARM_S, MemoryLog
from hil.studies.campaign.detect import controller_changes
from hil.studies.campaign.judge import analyze_run
from hil.studies.rundir import load_trace, telemetry_published
from hil.studies.soak_report import markdown
from hil.studies.up_run import run_up

SCENARIO = "paper-set2"
DURATION_S = 3600.0
EVERY_S = 120.0
FAULT_S = 10.0
FIRST_S = 60.0
FAULT_MARGIN_S = 2.0  # s (sim) around a fault's window still counted as its effect (the
# daemons' fault clocks and the plant's differ by a few ticks)
#: The faults, in turn (``{t}`` is the start, ``{d}`` the duration).
ROTATION = (
    "frame_loss:{t}:{d}:p=0.3",
    "sensor_noise:{t}:{d}:sigma_K=2",
    "delay:{t}:{d}:delay_s=0.05,jitter_s=0.03,target=controller",
    "actuator_gain:{t}:{d}:gain=0.5",
    "corrupt:{t}:{d}:p=0.2",
    "sensor_offset:{t}:{d}:offset_K=-20,channel=2",
    "plant_c_step:{t}:{d}:factor=1.25",
    "duplicate:{t}:{d}:target=controller",
    "silence:{t}:{d}",
    "plant_door:{t}:{d}:S12_m2=12",
)


def schedule(
    duration: float, *, every: float = EVERY_S, first: float = FIRST_S, length: float = FAULT_S
) -> list[str]:
    """The soak's faults: one every ``every`` s from ``first``, each ``length`` s, the
    last one ending at least ``every`` before the end (time to recover)."""
    if not 0 < length < every:
        raise ValueError(f"a fault of {length} s every {every} s")
    out, t, i = [], first, 0
    while t + length + every <= duration:
        out.append(ROTATION[i % len(ROTATION)].format(t=f"{t:g}", d=f"{length:g}"))
        t += every
        i += 1
    return out


def counter_gaps(bus_log: Path, codec: Any, windows: list[tuple[float, float]]) -> dict[str, Any]:
    """E2E counter gaps per frame in the tap's log, inside and outside ``windows``
    (plant sim time; the log's kernel timestamps are mapped onto it through the
    PlantClock frames in the same pass)."""
    import can

    from hil.errors import FrameError
    from hil.protocol.e2e import COUNTER_MODULUS

    if not bus_log.exists():
        return {"error": "no bus log"}
    names = {f.frame_id: f.name for f in codec.frames}  # every DBC frame carries E2E
    clock = codec.frame_id("PlantClock")
    wall: list[float] = []
    sim: list[float] = []
    gaps: list[tuple[float, str, int]] = []  # (timestamp, frame, frames missing)
    last: dict[int, int] = {}
    frames = 0
    for msg in can.LogReader(str(bus_log)):
        frames += 1
        name = names.get(msg.arbitration_id)
        if name is None or msg.is_extended_id or len(msg.data) < 2:
            continue
        try:
            d = codec.decode_unchecked(msg)
        except FrameError:
            continue
        if not d.crc_ok:
            continue
        if msg.arbitration_id == clock:
            wall.append(msg.timestamp)
            sim.append(float(d.signals["SimTime"]))
        prev = last.get(msg.arbitration_id)
        last[msg.arbitration_id] = d.counter
        if prev is not None and (missing := (d.counter - prev - 1) % COUNTER_MODULUS):
            gaps.append((msg.timestamp, name, missing))
    inside: Counter[str] = Counter()
    outside: Counter[str] = Counter()
    first_out: list[float] = []
    for ts, name, missing in gaps:
        t = float(np.interp(ts, wall, sim)) if wall else math.nan
        if any(a - FAULT_MARGIN_S <= t <= b + FAULT_MARGIN_S for a, b in windows):
            inside[name] += missing
        else:
            outside[name] += missing
            if len(first_out) < 5:
                first_out.append(round(t, 2))
    return {
        "frames_logged": frames,
        "gaps_in_fault_windows": dict(inside),
        "lost_outside_faults": dict(outside),
        "lost_outside_faults_total": sum(outside.values()),
        "first_losses_at_s": first_out,
    }


def analyze(
    report: dict[str, Any], faults: list[str], *, rig: Any, codec: Any, duration: float
) -> dict[str, Any]:
    """The soak's figures from the run's report and files."""
    run_dir = Path(report["run_dir"])
    base = analyze_run(report, None, rig=rig, codec=codec, baseline=None, duration=duration)
    emu = report.get("emulator") or {}
    ctl = report.get("controller") or {}
    cs = emu.get("control_start")
    fs = [parse_fault(f) for f in faults]
    windows = [] if cs is None else [(cs + f.start_s, cs + f.end_s) for f in fs]
    res: dict[str, Any] = {
        "up_rc": report.get("up_rc"),
        "wall_s": base.get("wall_s"),
        "faults": len(faults),
        "memory": report.get("memory"),
        "overruns": {
            n: {
                "overruns": s.get("overruns"),
                "cycles": s.get("cycles"),
                "skipped_pct": round(
                    100
                    * (s.get("overruns") or 0)
                    / max(1, (s.get("overruns") or 0) + (s.get("cycles") or 0)),
                    2,
                ),
            }
            for n, s in (("emulator", emu), ("controller", ctl))
        },
        "bus": {
            "emulator_tx": emu.get("tx_frames"),
            "controller_tx": ctl.get("tx_frames"),
            "tap": report.get("tap"),
            **counter_gaps(run_dir / "bus.log", codec, windows),
        },
        "safety": {
            k: base.get(k)
            for k in (
                "peak_dT_K",
                "envelope_ok",
                "heat_in_rating",
                "invalid_applied",
                "unverified_applied",
            )
        },
        "plant": {k: emu.get(k) for k in ("mode", "watchdog_trips", "interlocks", "sim_time_s")},
        "controller": {
            k: ctl.get(k)
            for k in ("state", "cycles", "overruns", "latency_p99", "lateness_p99", "rx_rejected")
        },
        "controller_kind": base.get("controller_kind"),
        "wire": base.get("wire"),
        "recording": base.get("recording"),
        "recording_complete": base.get("recording_complete"),
        "published": telemetry_published(run_dir),
        "violations": list(base.get("safety_violations") or []),
    }
    # The controller leaving RUNNING: expected inside a fault's window, a finding outside.
    off = [
        (t, state, code)
        for t, state, code in controller_changes(report, run_dir, codec)
        if state != CtrlState.RUNNING.name
    ]
    outside = [
        (round(t - (cs or 0.0), 2), state, code)
        for t, state, code in off
        if not any(a - FAULT_MARGIN_S <= t <= b + FAULT_MARGIN_S for a, b in windows)
    ]
    res["controller_not_running"] = {
        "in_fault_windows": len(off) - len(outside),
        "outside_faults": len(outside),
        "first_outside": outside[:5],
    }
    # Taken back after every fault: RUNNING at the end of the controlled window.
    tr = load_trace(run_dir)
    if tr is not None and math.isfinite(tr["control_start"]):
        tf = tr["t"] - tr["control_start"]
        end = (tf > duration - 30.0) & (tf <= duration - 1.0)
        res["running_at_end"] = bool(end.any() and np.all(tr["mode"][end] == PlantMode.RUNNING))
        if not res["running_at_end"]:
            res["violations"].append("the plant was not RUNNING over the last 30 s")
    return res


def run_soak(
    *,
    out: Path,
    speed: float,
    scenario: str = SCENARIO,
    duration: float = DURATION_S,
    every: float = EVERY_S,
    config: Path | None = None,
    where: str = "",
    command: str = "hil soak",
    footer: bool = False,
    bus: str = "native",
    up_args: tuple[str, ...] = (),
) -> tuple[dict[str, Any], str]:
    from hil.config.schema import load_rig

    rig = load_rig(config)
    faults = schedule(duration, every=every)
    out.mkdir(parents=True, exist_ok=True)
    rep = run_up(
        "soak",
        out,
        scenario=scenario,
        duration=duration,
        speed=speed,
        faults=faults,
        config=config,
        timeout=1.5 * duration / speed + 600,
        up_args=(*up_args, *(() if footer else ("--no-footer",))),
        bus=bus,
    )
    if rep.get("recorder_where"):
        where = f"{where}; the recorder on the {rep['recorder_where']}"
    meta = {
        "scenario": scenario,
        "duration_s": duration,
        "speed": speed,
        "every_s": every,
        "fault_s": FAULT_S,
        "fault_list": faults,
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "where": where,
        "command": command,
        "stale_timeout_s": rig.controller.stale_timeout_s,
        "footer": footer,
    }
    (Path(rep["run_dir"]) / "up-report.json").write_text(
        json.dumps({"report": rep, "meta": meta}, indent=2, default=str) + "\n"
    )
    return reanalyze(out, config=config)


def reanalyze(out: Path, *, config: Path | None = None) -> tuple[dict[str, Any], str]:
    """The figures again from a soak's files (``OUT/soak/up-report.json`` and the run's
    events, trace, bus log and recording)."""
    from hil.config.dbc import load_codec
    from hil.config.schema import load_rig
    from hil.errors import HilError

    f = out / "soak" / "up-report.json"
    if not f.exists():
        raise HilError(f"{f}: no soak run here")
    saved = json.loads(f.read_text())
    rep, meta = saved["report"], saved["meta"]
    rig = load_rig(config)
    res = analyze(
        rep, meta["fault_list"], rig=rig, codec=load_codec(rig, config), duration=meta["duration_s"]
    )
    samples = out / "soak" / "memory.csv"
    if samples.exists():  # the summaries again from every sample, by this version's rules
        warm = next(
            (
                s["warm_s"]
                for series in (res.get("memory") or {}).values()
                for s in series
                if "warm_s" in s
            ),
            WARM_S,
        )
        res["memory"] = MemoryLog.read_csv(samples).report(warm_s=warm)
    res["meta"] = meta
    return res, markdown(res, meta)
