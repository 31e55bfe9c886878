"""``run_campaign``: N fault-free runs, N ``hil up`` runs per fault, the bad input; the
result and its verdict.

Every run is a ``hil up`` subprocess (``--bus native``, recorded, with the passive
tap).  The first fault-free run is the baseline every deviation is measured against;
the N - 1 others give the run-to-run band (:func:`noise_band`: how much two runs
without a fault differ anyway: the controller's phase, overruns), against which each
fault's effect is rated (:func:`aggregate`).  Each run is judged by
:func:`hil.studies.campaign.judge.analyze_run`; the bad input by
:mod:`hil.studies.campaign.fuzz`.  The rig-level faults get what they need around
their run here: ``kill_up`` a check that nothing of the run is left (:func:`kill_up_check`),
``disk_full`` a small tmpfs for its recording (:func:`small_disk`).

The verdict (:func:`verdict`): PASS only with no violation in any run and every run
VALID; FAIL on any violation (a crashed or trace-less run included); otherwise
INVALID (a run did not keep real time: the campaign proves nothing).
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import statistics
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from hil.faults.spec import parse_fault
from hil.studies.campaign.fuzz import fuzz_configs, fuzz_frames, fuzz_zenoh, require_extras
from hil.studies.campaign.judge import analyze_run, deviation
from hil.studies.campaign.plan import (
    CONFIG_EXAMPLES,
    DISK_FULL_MB,
    DURATION_S,
    FUZZ_FRAMES,
    KILL_UP_GRACE_S,
    KILL_UP_QUIET_S,
    RECOVERY_TOL_K,
    REPLICATES,
    SCENARIO,
)
from hil.studies.rundir import load_trace
from hil.studies.up_run import run_up

log = logging.getLogger("hil.studies.campaign")

PASS, FAIL, INVALID = "PASS", "FAIL", "INVALID"
#: Faults the runner sets up or checks around their run itself (never dispatched).
LOCAL_KINDS = ("kill_up", "disk_full")


def replicate_name(base: str, i: int) -> str:
    """The run directory of replicate ``i`` (0-based): ``base``, ``base-2``, ..."""
    return base if i == 0 else f"{base}-{i + 1}"


def noise_band(
    runs: list[dict[str, Any]], baseline: dict[str, Any] | None, t_from: float, duration: float
) -> dict[str, Any]:
    """The run-to-run band: max |ΔT - ΔT of the baseline| of each other fault-free run
    (``runs``: their judged results, ``run_dir`` beside) from ``t_from`` to the end of
    the judged window, and their maximum (``band_K``; None: no other usable run)."""
    devs: list[float] = []
    used: list[str] = []
    left_out: list[str] = []
    for r in runs:
        tr = load_trace(Path(r["run_dir"])) if baseline is not None else None
        if r.get("safety_violations") or r.get("invalid") or tr is None:
            left_out.append(r["run"])
            continue
        dev, span = deviation(tr, baseline, t_from, duration)  # type: ignore[arg-type]
        if span.any():
            devs.append(round(float(dev[span].max()), 3))
            used.append(r["run"])
    out: dict[str, Any] = {
        "from_s": t_from,
        "runs": used,
        "max_dev_K": devs,
        "band_K": max(devs) if devs else None,
    }
    if left_out:
        out["left_out"] = left_out
    if not runs:
        out["note"] = "one fault-free run only (--replicates 1): no band, effects unrated"
    elif not devs:
        out["note"] = "no usable second fault-free run: no band, effects unrated"
    return out


def _stats(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    return {
        "min": round(min(values), 3),
        "median": round(float(statistics.median(values)), 3),
        "max": round(max(values), 3),
    }


def rate_effect(devs: list[float], band: float | None) -> dict[str, Any]:
    """A fault's effect (its replicates' max deviations) against the band: ``within
    band`` or ``above band`` (by the median, with its ratio to the band)."""
    st = _stats(devs)
    out: dict[str, Any] = {"max_dev_K": st, "band_K": band}
    if st is None:
        out["vs_band"] = "no deviation measured"
    elif band is None:
        out["vs_band"] = "unrated (no band)"
    elif st["median"] <= band:
        out["vs_band"] = "within band"
    else:
        out["vs_band"] = "above band"
        out["ratio"] = round(st["median"] / band, 1) if band > 0 else None
    return out


def aggregate(fault: str, runs: list[dict[str, Any]], band: float | None) -> dict[str, Any]:
    """One fault's entry over its replicates: detection (in k of N, times per
    mechanism), effect against the band, every replicate's violations (the safety
    properties hold in each), the INVALID ones (their figures left out)."""
    counted = [r for r in runs if not r.get("invalid") and "error" not in r]
    expected: list[str] = next((r["expected"] for r in runs if "expected" in r), [])
    times: dict[str, list[float]] = {}
    for r in counted:
        for label, d in (r.get("detections") or {}).items():
            if d.get("at_s") is not None:
                times.setdefault(label, []).append(float(d["at_s"]))
    other: dict[str, int] = {}
    for r in runs:
        for o in r.get("other_changes") or []:
            key = o.split(" at ")[0]
            other[key] = other.get(key, 0) + 1
    devs = [float(r["max_dev_K"]) for r in counted if r.get("max_dev_K") is not None]
    violations = [f"{r['run']}: {v}" for r in runs for v in r["safety_violations"]]
    return {
        "fault": fault,
        "kind": fault.split(":")[0],
        "expected": expected,
        "n": len(runs),
        "detected_k": sum(
            1 for r in counted if r.get("detected") is not None and not r.get("missing")
        )
        if expected
        else None,
        "detection_s": {k: _stats(v) for k, v in times.items()},
        "effect": rate_effect(devs, band),
        "other_changes": other,
        "safety": "held" if not violations else "VIOLATED",
        "safety_violations": violations,
        "invalid_runs": [r["run"] for r in runs if r.get("invalid")],
        "replicates": runs,
    }


def verdict(violations: list[str], invalid_runs: list[str]) -> str:
    """PASS, FAIL (a violation anywhere) or INVALID (a run did not keep real time)."""
    if violations:
        return FAIL
    return INVALID if invalid_runs else PASS


def controller_faults(
    faults: list[str], controller_args: tuple[str, ...]
) -> tuple[list[str], list[str]]:
    """(the faults to run, those skipped): with a controller other than the built-in
    one, the bus faults on the controller's own frames (``target=controller``), which
    the built-in controller injects into its own sends, cannot be injected."""
    if not controller_args or controller_args == ("--controller", "builtin"):
        return list(faults), []
    keep: list[str] = []
    skipped: list[str] = []
    for f in faults:
        (skipped if getattr(parse_fault(f), "target", None) == "controller" else keep).append(f)
    if skipped:
        log.warning(
            "campaign: %d fault(s) on the controller's own frames skipped with %s "
            "(the built-in controller injects those itself): %s",
            len(skipped),
            " ".join(controller_args),
            ", ".join(skipped),
        )
    return keep, skipped


def run_bad_input(tmp: Path, *, fuzz_n: int, config_examples: int) -> dict[str, Any]:
    """The three fuzzers' results, their files in ``tmp``."""
    tmp.mkdir(parents=True, exist_ok=True)
    return {
        "frames": fuzz_frames(fuzz_n),
        "configs": fuzz_configs(config_examples, tmp=tmp),
        "zenoh": fuzz_zenoh(tmp=tmp),
    }


def plant_temps_on_bus(rig: Any, codec: Any, quiet_s: float) -> tuple[str, int]:
    """(channel, PlantTemps frames heard on the rig's bus in ``quiet_s`` wall s)."""
    from hil.runtime.bus import open_bus
    from hil.runtime.canconfig import resolve_config

    cfg = resolve_config(channel=None, options=rig.bus.options())
    fid = codec.frame_id("PlantTemps")
    bus = open_bus(
        interface=cfg.interface,
        channel=str(cfg.channel),
        options=rig.bus.options(),
        extra={"can_filters": [{"can_id": fid, "can_mask": 0x7FF, "extended": False}]},
    )
    n = 0
    try:
        end = time.monotonic() + quiet_s
        while (left := end - time.monotonic()) > 0:
            msg = bus.recv(timeout=left)
            if msg is not None and msg.arbitration_id == fid and not msg.is_extended_id:
                n += 1
    finally:
        bus.shutdown()
    return str(cfg.channel), n


def kill_up_check(report: dict[str, Any], rig: Any, codec: Any) -> None:
    """After ``hil up`` SIGKILLed itself: after KILL_UP_GRACE_S, no live process of its
    run, and no PlantTemps on the bus for KILL_UP_QUIET_S; into ``report["kill_up"]``.
    Leftovers are then killed, so that the next run has the bus to itself."""
    import signal

    from hil.recording.rrd import partial_path
    from hil.rig.ghosts import run_processes

    run_dir = Path(report["run_dir"])
    time.sleep(KILL_UP_GRACE_S)
    live = run_processes(run_dir)
    channel, heard = plant_temps_on_bus(rig, codec, KILL_UP_QUIET_S)
    rec = run_dir / "run.rrd"
    report["kill_up"] = {
        "grace_s": KILL_UP_GRACE_S,
        "live": live,
        "channel": channel,
        "quiet_s": KILL_UP_QUIET_S,
        "plant_temps": heard,
        "recording": "partial"
        if partial_path(rec).exists()
        else ("complete" if rec.exists() else "none"),
    }
    for proc in live:
        with contextlib.suppress(OSError, ValueError):
            os.kill(int(proc.split()[0]), signal.SIGKILL)


def unavailable(kind: str) -> str | None:
    """Why this machine cannot run a rig-level fault of ``kind`` (None: it can):
    ``disk_full`` needs root to mount its small tmpfs, ``iface_down`` and ``clock_step``
    root (CAP_NET_ADMIN, CAP_SYS_TIME), and ``clock_step`` the sandbox's guest (it
    moves the whole machine's wall clock)."""
    from hil.runtime.host import in_guest

    if kind not in ("disk_full", "iface_down", "clock_step"):
        return None
    if kind == "clock_step" and not in_guest():
        return "moves this machine's wall clock: runs only inside hil sandbox's guest"
    if os.geteuid() != 0:
        what = {"disk_full": "to mount a small tmpfs for the recording"}.get(
            kind, "(CAP_NET_ADMIN, CAP_SYS_TIME)"
        )
        return f"needs root {what}: run the campaign in hil sandbox, whose guest is root"
    if kind == "disk_full" and (shutil.which("mount") is None or shutil.which("umount") is None):
        return "no mount/umount on this machine"
    return None


@contextlib.contextmanager
def small_disk(where: Path, size_mb: int = DISK_FULL_MB) -> Iterator[Path]:
    """A ``size_mb`` tmpfs mounted at ``where`` (root), unmounted on exit."""
    where.mkdir(parents=True, exist_ok=True)
    subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(where)],
        check=True,
        capture_output=True,
    )
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False, capture_output=True)


def run_local(
    name: str, out: Path, fault: str, run: dict[str, Any], rig: Any, codec: Any
) -> dict[str, Any]:
    """One fault run here, with what a rig-level fault needs around it."""
    kind = fault.split(":")[0]
    if kind == "disk_full":
        disk = out / name / "small-disk"
        with small_disk(disk):
            rep = run_up(name, out, faults=[fault], record=disk / "run.rrd", **run)
            files = sorted(disk.glob("run*.rrd*"))
            for f in files:  # the judge reads the recording in the run directory
                shutil.copy2(f, out / name / f.name)
        rep["disk_full"] = {"tmpfs_MB": DISK_FULL_MB, "files": [f.name for f in files]}
        return rep
    rep = run_up(name, out, faults=[fault], **run)
    if kind == "kill_up":
        kill_up_check(rep, rig, codec)
    return rep


def run_campaign(
    *,
    out: Path,
    faults: list[str],
    speed: float,
    scenario: str = SCENARIO,
    duration: float = DURATION_S,
    config: Path | None = None,
    bad_input: bool = True,
    fuzz_n: int = FUZZ_FRAMES,
    config_examples: int = CONFIG_EXAMPLES,
    where: str = "",
    controller_args: tuple[str, ...] = (),
    replicates: int = REPLICATES,
    dispatch: Callable[[list[str], Path, list[str], dict[str, Any]], list[dict[str, Any]]]
    | None = None,
) -> dict[str, Any]:
    """The campaign's result: ``verdict``, ``counts``, ``baseline`` and ``baselines``
    (the fault-free runs), ``noise_band``, ``faults`` (one entry each, its
    ``replicates`` judged runs inside), ``bad_input``, every ``violations``, the
    ``invalid_runs`` and the ``meta``; runs in ``out``.  ``controller_args``: ``hil
    up``'s ``--controller KIND`` or ``--controller-cmd CMD`` for every run (a fault
    injected by the built-in controller itself is then skipped).  ``dispatch`` runs the
    fault runs elsewhere (names, out, faults, run_up's options -> their reports in
    order; :class:`hil.studies.distributed.CampaignDispatch`); the rig-level faults
    that need this machine (LOCAL_KINDS) run here.
    """
    from hil.config.dbc import load_codec
    from hil.config.schema import load_rig

    if replicates < 1:
        raise ValueError(f"replicates: {replicates}, need at least 1")
    if bad_input:
        require_extras()
    rig = load_rig(config)
    codec = load_codec(rig, config)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    faults, skipped = controller_faults(faults, controller_args)
    reasons = dict.fromkeys(
        skipped, "on the controller's own frames: injected by the built-in controller only"
    )
    for f in list(faults):
        why = unavailable(f.split(":")[0])
        if why is not None:
            faults.remove(f)
            skipped.append(f)
            reasons[f] = why
            log.warning("campaign: %s skipped: %s", f, why)
    run: dict[str, Any] = {
        "up_args": controller_args,
        "scenario": scenario,
        "duration": duration,
        "speed": speed,
        "config": config,
        "timeout": 3 * duration / speed + 240,
    }
    base_reps = [
        run_up(replicate_name("00-baseline", i), out, faults=(), **run) for i in range(replicates)
    ]
    baseline = load_trace(Path(base_reps[0]["run_dir"]))
    judged = [
        analyze_run(rep, None, rig=rig, codec=codec, baseline=None, duration=duration)
        for rep in base_reps
    ]
    for r, rep in zip(judged, base_reps, strict=True):
        r["run_dir"] = rep["run_dir"]
    t_from = min((parse_fault(f).start_s for f in faults), default=0.0)
    band = noise_band(judged[1:], baseline, t_from, duration)
    result: dict[str, Any] = {"baseline": judged[0], "baselines": judged, "noise_band": band}
    jobs = [
        (replicate_name(f"{i:02d}-{fault.split(':')[0]}", k), fault)
        for i, fault in enumerate(faults, 1)
        for k in range(replicates)
    ]
    remote = [j for j in jobs if j[1].split(":")[0] not in LOCAL_KINDS]
    reps: dict[str, dict[str, Any]] = {}
    if dispatch is not None and remote:
        got = dispatch([n for n, _ in remote], out, [f for _, f in remote], run)
        reps.update(zip([n for n, _ in remote], got, strict=True))
    per_fault: dict[str, list[dict[str, Any]]] = {f: [] for f in faults}
    for name, fault in jobs:
        rep = reps[name] if name in reps else run_local(name, out, fault, run, rig, codec)
        r = analyze_run(
            rep,
            fault,
            rig=rig,
            codec=codec,
            baseline=baseline,
            duration=duration,
            base_report=base_reps[0],
        )
        per_fault[fault].append(r)
        log.info(
            "campaign: %s (%s) -> detected %s, max dev %s K, violations %s",
            fault,
            name,
            r.get("detected"),
            r.get("max_dev_K"),
            r["safety_violations"],
        )
    result["faults"] = [aggregate(f, rs, band["band_K"]) for f, rs in per_fault.items()]
    violations = [f"baseline [{r['run']}]: {v}" for r in judged for v in r["safety_violations"]]
    violations += [
        f"{e['fault']} [{r['run']}]: {v}"
        for e in result["faults"]
        for r in e["replicates"]
        for v in r["safety_violations"]
    ]
    invalid_runs = [r["run"] for r in judged if r.get("invalid")]
    invalid_runs += [n for e in result["faults"] for n in e["invalid_runs"]]
    if bad_input:
        bi = run_bad_input(out / "bad-input", fuzz_n=fuzz_n, config_examples=config_examples)
        result["bad_input"] = bi
        violations += [f"bad input ({k}): {v}" for k, r in bi.items() for v in r["violations"]]
    result["violations"] = violations
    result["invalid_runs"] = invalid_runs
    result["verdict"] = verdict(violations, invalid_runs)
    result["counts"] = {
        "faults": len(faults),
        "replicates": replicates,
        "runs": len(judged) + len(jobs),
        "violations": len(violations),
        "invalid_runs": len(invalid_runs),
        "faults_held": sum(1 for e in result["faults"] if e["safety"] == "held"),
    }
    result["meta"] = {
        "scenario": scenario,
        "duration_s": duration,
        "speed": speed,
        "replicates": replicates,
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "where": where,
        "wall_s": time.monotonic() - t0,
        "faults": faults,
        "controller": " ".join(controller_args) or "--controller builtin",
        "skipped_faults": skipped,
        "skipped_reasons": reasons,
        "security": rig.security.mode,
        "recovery_tol_K": RECOVERY_TOL_K,
        "interlock_dT_K": rig.emulator.interlock_dT_K,
        "heat_rating_W": [list(rig.emulator.heat_min_W), list(rig.emulator.heat_max_W)],
    }
    return result
