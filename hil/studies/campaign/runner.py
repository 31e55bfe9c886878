"""``run_campaign``: a baseline run, one ``hil up`` run per fault, the bad input; the result.

One ``hil up`` run per fault (a subprocess: ``--bus native``, recorded, with the
passive tap), after one run without a fault (the baseline every deviation is
measured against), and a second run without a fault when a telemetry process is
killed (how much two runs without a fault differ).  Each run is judged by
:func:`hil.studies.campaign.judge.analyze_run`; the bad input by
:mod:`hil.studies.campaign.fuzz`.  A safety property violated anywhere is in the
result's ``violations``.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hil.faults.spec import parse_fault
from hil.studies.campaign.fuzz import fuzz_configs, fuzz_frames, fuzz_zenoh, require_extras
from hil.studies.campaign.judge import analyze_run, deviation
from hil.studies.campaign.plan import (
    CONFIG_EXAMPLES,
    DURATION_S,
    FUZZ_FRAMES,
    RECOVERY_TOL_K,
    SCENARIO,
)
from hil.studies.rundir import load_trace
from hil.studies.up_run import run_up

log = logging.getLogger("hil.studies.campaign")

#: Faults that kill a process off the control path: a second run without a fault shows
#: how much two runs differ anyway.
TELEMETRY_KILLS = ("kill_recorder", "kill_tap")


def run_to_run(
    out: Path, faults: list[str], baseline: dict[str, Any], **run: Any
) -> dict[str, Any] | None:
    """A second run without a fault against the baseline, from the first telemetry
    kill's start: what "changes no control figure" is measured against, since two
    runs without a fault differ too (the controller's phase, overruns).  None: no
    telemetry process is killed, or the run had no controlled window."""
    kills = [parse_fault(f) for f in faults if f.split(":")[0] in TELEMETRY_KILLS]
    if not kills:
        return None
    rep = run_up("00-repeat", out, faults=(), **run)
    again = load_trace(Path(rep["run_dir"]))
    if again is None or not math.isfinite(again["control_start"]):
        return None
    t_from = min(f.start_s for f in kills)
    dev, span = deviation(again, baseline, t_from, run["duration"])
    return {
        "from_s": t_from,
        "max_dev_K": round(float(dev[span].max()), 3) if span.any() else None,
        "overruns": [
            (rep.get("emulator") or {}).get("overruns"),
            (rep.get("controller") or {}).get("overruns"),
        ],
    }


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
    dispatch: Callable[[list[str], Path, list[str], dict[str, Any]], list[dict[str, Any]]]
    | None = None,
) -> dict[str, Any]:
    """The campaign's result: ``baseline``, ``faults`` (one judged run each),
    ``run_to_run``, ``bad_input``, every ``violations`` and the ``meta``; runs in ``out``.
    ``controller_args``: ``hil up``'s ``--controller KIND`` or ``--controller-cmd CMD``
    for every run (a fault injected by the built-in controller itself is then skipped).
    ``dispatch`` runs the fault runs elsewhere (names, out, faults, run_up's options ->
    their reports in order; :class:`hil.studies.distributed.CampaignDispatch`).
    """
    from hil.config.dbc import load_codec
    from hil.config.schema import load_rig

    if bad_input:
        require_extras()
    rig = load_rig(config)
    codec = load_codec(rig, config)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    faults, skipped = controller_faults(faults, controller_args)
    run: dict[str, Any] = {
        "up_args": controller_args,
        "scenario": scenario,
        "duration": duration,
        "speed": speed,
        "config": config,
        "timeout": 3 * duration / speed + 240,
    }
    base_rep = run_up("00-baseline", out, faults=(), **run)
    baseline = load_trace(Path(base_rep["run_dir"]))
    result: dict[str, Any] = {
        "baseline": analyze_run(
            base_rep, None, rig=rig, codec=codec, baseline=None, duration=duration
        ),
        "faults": [],
    }
    if baseline is not None and (rr_ := run_to_run(out, faults, baseline, **run)) is not None:
        result["run_to_run"] = rr_
    names = [f"{i:02d}-{fault.split(':')[0]}" for i, fault in enumerate(faults, 1)]
    reps = dispatch(names, out, faults, run) if dispatch is not None else None
    for i, fault in enumerate(faults, 1):
        rep = reps[i - 1] if reps is not None else run_up(names[i - 1], out, faults=[fault], **run)
        r = analyze_run(rep, fault, rig=rig, codec=codec, baseline=baseline, duration=duration)
        result["faults"].append(r)
        log.info(
            "campaign: %s -> detected %s, max dev %s K, violations %s",
            fault,
            r.get("detected"),
            r.get("max_dev_K"),
            r["safety_violations"],
        )
    violations = [
        f"{r['fault']}: {v}"
        for r in [result["baseline"], *result["faults"]]
        for v in r["safety_violations"]
    ]
    if bad_input:
        bi = run_bad_input(out / "bad-input", fuzz_n=fuzz_n, config_examples=config_examples)
        result["bad_input"] = bi
        violations += [f"bad input ({k}): {v}" for k, r in bi.items() for v in r["violations"]]
    result["violations"] = violations
    result["meta"] = {
        "scenario": scenario,
        "duration_s": duration,
        "speed": speed,
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "where": where,
        "wall_s": time.monotonic() - t0,
        "faults": faults,
        "controller": " ".join(controller_args) or "--controller builtin",
        "skipped_faults": skipped,
        "recovery_tol_K": RECOVERY_TOL_K,
        "interlock_dT_K": rig.emulator.interlock_dT_K,
        "heat_rating_W": [list(rig.emulator.heat_min_W), list(rig.emulator.heat_max_W)],
    }
    return result
