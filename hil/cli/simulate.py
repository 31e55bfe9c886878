"""``hil simulate``: the offline closed loop (no bus, no processes) and its metrics.

An infeasible design is refused (exit 4) unless ``--force``; a run that diverges
prints its metrics, then says why last on stderr and exits 5.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hil.errors import EXIT_OK, RunFailed


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "simulate", help="offline closed-loop simulation of a scenario", description=__doc__
    )
    p.add_argument(
        "--scenario",
        required=True,
        metavar="NAME_OR_PATH",
        help="a shipped scenario's name (paper-set1, paper-set2, rig-...) or a TOML file",
    )
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.add_argument(
        "--plot",
        type=Path,
        metavar="FILE.png",
        help="write the run's figure (temperatures, ΔT − ref with ±φ, heat in kW, gains): "
        "the same layout as hil review --plot",
    )
    p.add_argument(
        "--out",
        type=Path,
        metavar="FILE.csv|FILE.mat",
        help="write every trace (units in the names) as CSV or MATLAB .mat",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="run an infeasible design anyway (a run that diverges still exits 5)",
    )
    p.add_argument(
        "--tuning",
        choices=["conventional", "cone"],
        help="override the scenario's tuning (to compare the two)",
    )
    p.add_argument(
        "--delay-samples",
        type=int,
        metavar="N",
        help="delay commands by N samples (1 models the bus of the HIL rig)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.analysis import build
    from hil.analysis.simulation import simulate
    from hil.config.schema import load_scenario

    if args.out:
        from hil.reports.export import check_suffix

        check_suffix(args.out)
    sc = build.with_overrides(
        load_scenario(args.scenario), tuning=args.tuning, delay_samples=args.delay_samples
    )
    plant = None
    if sc.plant.fmu is not None:  # the scenario's plant FMU against the controller
        from plant_emulator.fmu.load import FmuPlant

        plant = FmuPlant(sc)
    try:
        res = simulate(sc, force=args.force, true_plant=plant)
    finally:
        if plant is not None:
            plant.close()
    out: dict[str, object] = dict(res.metrics)
    out["feasible"] = res.feasible
    if res.failing:
        out["failing"] = res.failing[0]
    if res.why:
        out["why"] = res.why
    tr = res.traces
    out["k10_min"] = float(tr["k10"].min())
    out["sigma_max"] = float(tr["sigma"].max())
    if args.out:
        from hil.reports.export import simulation_columns, write_traces

        write_traces(args.out, simulation_columns(tr))
    if args.plot:
        from hil.reports.figures import plot_run

        plot_run(tr, args.plot, phi=sc.design.phi, title=f"{sc.name}: offline closed loop")
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        from hil.reports.tables import metrics_table

        print(metrics_table(out, title=f"{sc.name}: offline closed loop"))
    if res.why:
        raise RunFailed(f"loop unstable: {res.why}")  # printed last, after the metrics
    return EXIT_OK
