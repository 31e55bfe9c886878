"""``hil sweep``: the offline closed loop over N plant variants at once (Monte Carlo).

The design is the scenario's; only the true plant varies: c (the true c_real) and
the other Table-1 parameters and actuator lags, each uniform over its range:

    hil sweep --scenario paper-set2 --samples 10000 --vary c=772:1127,S12=±20% --out out/sweep

Without --vary, c is drawn over the design's own [cmin, cmax]; ``--vary none``
runs N copies of the nominal plant.  Prints the distribution of every metric,
the diverged fraction and the worst variants; --out DIR writes sweep.csv (one
row per variant) and summary.json.

--engine compiled runs the loop compiled with numba; --scheduler ADDRESS (or
local:N) runs the variants as blocks on a Dask cluster, with the same results:

    hil sweep --scenario paper-set2 --samples 100000 --sample sobol \
        --vary c=300:3000 --vary tau_a1=±50% --vary delay=0:0.5 \
        --engine compiled --scheduler local:2
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

SWEEP_CSV = "sweep.csv"
SUMMARY_JSON = "summary.json"


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "sweep",
        help="closed loop over N plant variants (batched Monte Carlo)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--scenario",
        required=True,
        metavar="NAME_OR_PATH",
        help="a shipped scenario's name (paper-set1, paper-set2, rig-...) or a TOML file",
    )
    p.add_argument(
        "--samples",
        type=int,
        default=100,
        metavar="N",
        help="number of plant variants (default 100)",
    )
    p.add_argument(
        "--vary",
        action="append",
        metavar="SPEC",
        help="NAME=LO:HI or NAME=±P%%, comma-separated or repeated, for NAME in c, V1, "
        "V2, S1, S2, S12, Rw, d0, tau_a1, tau_a2, p_max1, p_max2 (W), delay (s), "
        "noise (K) (default: c over the design's [cmin, cmax]; 'none': the nominal "
        "plant only)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--sample",
        choices=["uniform", "lhs", "sobol"],
        default="uniform",
        help="how the variants are drawn: independent uniform draws, a Latin hypercube "
        "or scrambled Sobol points over the varied parameters (default uniform)",
    )
    p.add_argument(
        "--engine",
        choices=["numpy", "compiled"],
        default="numpy",
        help="the batched loop: numpy, or compiled with numba (same results; "
        "needs kiln-hil[compiled])",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run the variants as tasks on a Dask cluster: a scheduler address "
        "(tcp://host:8786) or local:N for N local worker processes "
        "(needs kiln-hil[distributed])",
    )
    p.add_argument(
        "--block",
        type=int,
        metavar="N",
        help="variants per batched block, the unit of a cluster task (default 10000 "
        "in one process, 5000 on a cluster)",
    )
    p.add_argument(
        "--grid",
        action="store_true",
        help="evenly spaced values from LO to HI instead of random draws",
    )
    p.add_argument(
        "--bound",
        choices=["eq29", "structured"],
        help="override the design's majorant D (design.bound)",
    )
    p.add_argument(
        "--tuning", choices=["conventional", "cone"], help="override the scenario's tuning"
    )
    p.add_argument(
        "--delay-samples",
        type=int,
        metavar="N",
        help="delay commands by N samples (1 models the bus of the HIL rig)",
    )
    p.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="simulated seconds of each run (default: the scenario's duration_s)",
    )
    p.add_argument("--force", action="store_true", help="run an infeasible design anyway")
    p.add_argument(
        "--worst",
        type=int,
        default=5,
        metavar="K",
        help="how many worst variants to list (default 5)",
    )
    p.add_argument(
        "--by",
        default="dT2_max_dev_K",
        metavar="METRIC",
        help="rank the worst variants by this metric (default dT2_max_dev_K; "
        "diverged variants always come first)",
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--out", type=Path, metavar="DIR", help="write sweep.csv and summary.json")
    p.add_argument(
        "--plot",
        type=Path,
        metavar="FILE.png",
        help="write the distribution of the metrics over the variants (ECDFs, the Set II "
        "claim marked) as a figure",
    )
    bar = p.add_mutually_exclusive_group()
    bar.add_argument(
        "--progress",
        dest="progress",
        action="store_true",
        default=None,
        help="progress bar on stderr (default: when stderr is a terminal)",
    )
    bar.add_argument(
        "--no-progress", dest="progress", action="store_false", help="no progress bar on stderr"
    )
    p.set_defaults(func=run)


def tune_malloc() -> None:
    """:func:`hil.studies.distributed.tune_malloc` (imported when a sweep runs)."""
    from hil.studies.distributed import tune_malloc as tune

    tune()


def run(args: argparse.Namespace) -> int:
    from hil.analysis import build, sweep
    from hil.config.schema import load_scenario
    from hil.errors import ConfigError
    from hil.reports.progress import ProgressBar
    from hil.reports.sweep import sweep_text, write_csv

    sc = build.with_overrides(
        load_scenario(args.scenario),
        bound=args.bound,
        tuning=args.tuning,
        delay_samples=args.delay_samples,
        duration_s=args.duration,
    )
    if sc.plant.fmu is not None:  # the variants are of the built-in model
        raise ConfigError(
            f"scenario {sc.name!r}: the plant is the FMU {sc.plant.fmu} (key 'plant.fmu'); "
            "hil sweep varies the built-in model only"
        )
    sweep.check_options(args.samples, args.by, args.worst)
    if args.block is not None and args.block < 1:
        raise ConfigError(f"--block: need at least 1 variant per block, got {args.block}")
    todo = sweep.plan(
        sc, args.vary, args.samples, seed=args.seed, grid=args.grid, sample=args.sample
    )
    for w in todo.warnings:
        print(f"warning: {w}", file=sys.stderr)
    show = sys.stderr.isatty() if args.progress is None else args.progress
    tune_malloc()
    t0 = time.perf_counter()
    if args.scheduler:
        from hil.studies import distributed

        with distributed.connect(args.scheduler) as client:
            sw = distributed.run_sweep(
                client,
                sc,
                todo.params,
                force=args.force,
                vary=todo.vary,
                engine=args.engine,
                seed=args.seed,
                block=args.block or distributed.DEFAULT_BLOCK,
                progress=show,
            )
    else:
        bar = ProgressBar(f"{sc.name} x{args.samples}") if show else None
        sw = sweep.run_sweep(
            sc,
            todo.params,
            force=args.force,
            vary=todo.vary,
            progress=bar,
            engine=args.engine,
            seed=args.seed,
            block=args.block or sweep.BLOCK,
        )
    wall = time.perf_counter() - t0
    summ = sweep.summary(sw, by=args.by, count=args.worst)
    summ.update(
        seed=args.seed,
        grid=args.grid,
        sample=args.sample,
        engine=args.engine,
        scheduler=args.scheduler,
        wall_s=wall,
    )
    if args.out:
        try:
            args.out.mkdir(parents=True, exist_ok=True)
            write_csv(args.out / SWEEP_CSV, sw)
            (args.out / SUMMARY_JSON).write_text(json.dumps(_strict(summ), indent=2) + "\n")
        except OSError as exc:
            raise ConfigError(f"--out: cannot write to {args.out}: {exc.strerror}") from None
        summ["files"] = [str(args.out / SWEEP_CSV), str(args.out / SUMMARY_JSON)]
    if args.plot:
        from hil.reports.sweep_figure import plot_sweep

        summ.setdefault("files", []).append(str(plot_sweep(sw, args.plot)))
    if args.json:
        print(json.dumps(_strict(summ), indent=2))
    else:
        print(sweep_text(summ, list(sw.vary)))
        print(f"\n{sw.n} variants in {wall:.2f} s wall")
        for f in summ.get("files", []):
            print(f"wrote {f}")
    if sw.inexact_kept:
        print(
            f"note: {sw.inexact_kept} variant(s) with sensor noise stopped inside a reference "
            "ramp: their time metrics are the batch's (the scalar loop has no noise)",
            file=sys.stderr,
        )
    if sw.rerun:
        print(
            f"note: {len(sw.rerun)} variant(s) stopped inside a reference ramp and were "
            "re-run with the scalar loop",
            file=sys.stderr,
        )
    return 0


def _strict(obj: object) -> object:
    """``obj`` as strict JSON can carry it: a non-finite number (an unlimited heat source's
    ``p_max``) becomes null, which every JSON parser reads."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _strict(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_strict(v) for v in obj]
    return obj
