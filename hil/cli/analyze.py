"""``hil analyze``: is the scenario's design feasible (eq. 25), and is its sampled loop stable?

Exits 4 when the design is not feasible and 5 when it is but the sampled loop is
unstable at an operating point (a limit cycle on the rig); either is said last on
stderr.

``--map --map-sweep N`` also runs the closed loop at each point of a (cmin, cmax) grid
(N true c over each point's range, that point's design) and draws where the Set II
claim holds, next to eq. 72; ``--scheduler`` runs it on a Dask cluster:

    hil analyze --scenario paper-set2 --map --map-sweep 64 --map-grid 9 \
        --engine compiled --scheduler local:2 --out out/map.png
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from hil.errors import EXIT_INFEASIBLE, EXIT_OK, RunFailed


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "analyze", help="feasibility and sampled-loop stability of a design", description=__doc__
    )
    p.add_argument(
        "--scenario",
        required=True,
        metavar="NAME_OR_PATH",
        help="a shipped scenario's name (paper-set1, paper-set2, rig-...) or a TOML file",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--map",
        action="store_true",
        help="also draw the feasibility maps and the cone (one PNG, see --out)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("analyze-map.png"),
        metavar="FILE.png",
        help="where --map writes (default analyze-map.png)",
    )
    p.add_argument(
        "--map-sweep",
        type=int,
        metavar="N",
        help="with --map: a closed-loop sweep of N variants at each (cmin, cmax) grid "
        "point, drawn to OUT-closed-loop.png",
    )
    p.add_argument(
        "--map-grid",
        type=int,
        default=7,
        metavar="K",
        help="points per axis of the --map-sweep grid (default 7)",
    )
    p.add_argument(
        "--engine", choices=["numpy", "compiled"], default="numpy", help="--map-sweep's loop"
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run --map-sweep on a Dask cluster (an address, or local:N)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.analysis.feasibility import analyze
    from hil.config.schema import load_scenario

    sc = load_scenario(args.scenario)
    res = analyze(sc)
    written = None
    if args.map:
        from hil.analysis.feasibility import feasibility_maps
        from hil.errors import ConfigError
        from hil.reports.map_figure import plot_feasibility_map

        try:
            written = plot_feasibility_map(
                feasibility_maps(sc), args.out, title=f"{sc.name}: feasibility (eq. 25) and cone"
            )
        except OSError as exc:
            raise ConfigError(f"--out: cannot write {args.out}: {exc.strerror}") from None
    closed = _closed_loop_map(args, sc) if args.map and args.map_sweep else None
    if args.json:
        out = res.as_dict()
        if written is not None:
            out["map"] = str(written)
        if closed is not None:
            out["closed_loop_map"] = closed
        print(json.dumps(out, indent=2, allow_nan=True))
    else:
        i, w = res.initial, res.worst
        print(
            f"scenario {sc.name}: c in [{sc.design.cmin:g}, {sc.design.cmax:g}], "
            f"c_hat = {i['c_hat']:g}"
        )
        print(
            f"at dT = ({i['dT1']:g}, {i['dT2']:g}): D11 = {i['d11']:.5f}  D22 = {i['d22']:.5f}"
            f"  D21 = {i['d21']:.5f}  lambda_max = {i['lambda_max']:.5f}  "
            f"k0 = ({i['k10']:.5g}, {i['k20']:.5g}) K/s"
        )
        print(
            f"worst over the envelope: lambda_max = {w['lambda_max']:.5f} at "
            f"dT = ({w['dT1']:g}, {w['dT2']:g})"
        )
        for s in res.sampled:
            print(
                f"sampled loop ({s['where']}, {s['delay_samples']} sample delay) at "
                f"({s['dT1']:g}, {s['dT2']:g}), sigma = {s['sigma']:g}: rho = {s['rho']:.4f}"
                f" {'stable' if s['stable'] else 'UNSTABLE'}"
            )
        if res.critical_phi:
            c = res.critical_phi
            print(
                f"smallest stable phi on the rig at sigma = {c['sigma']:g}: "
                f"phi1 > {c['phi1_min_rig_K']:.4g} K, phi2 > {c['phi2_min_rig_K']:.4g} K"
            )
        unstable = sum(not s["stable"] for s in res.sampled)
        if not res.feasible:
            print("NOT feasible")
        elif unstable:
            print(
                f"feasible, but the sampled loop is UNSTABLE at {unstable} of "
                f"{len(res.sampled)} operating points"
            )
        else:
            print("feasible")
        if written is not None:
            print(f"wrote {written}")
        if closed is not None:
            print(
                f"closed loop over the (cmin, cmax) grid: the Set II claim holds at "
                f"{closed['points_all_met']} of {closed['points']} points; wrote {closed['file']}"
            )
    for warning in res.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    if not res.feasible:
        print(
            f"error: SMC design not feasible: {res.failing()}; no positive gains satisfy eq. 22",
            file=sys.stderr,
        )
        return EXIT_INFEASIBLE
    unstable_at = [s for s in res.sampled if not s["stable"]]
    if unstable_at:
        worst = max(unstable_at, key=lambda s: s["rho"])
        raise RunFailed(
            f"sampled loop unstable at {len(unstable_at)} of {len(res.sampled)} "
            f"operating points (worst: rho = {worst['rho']:.4f} {worst['where']} at dT = "
            f"({worst['dT1']:g}, {worst['dT2']:g}), sigma = {worst['sigma']:g}): "
            "expect a limit cycle"
        )
    return EXIT_OK


def _closed_loop_map(args: argparse.Namespace, sc: Any) -> dict[str, Any]:
    """The design map (a closed-loop sweep per grid point), drawn; its summary."""
    import numpy as np

    from hil.analysis import robustness, sweep
    from hil.errors import ConfigError
    from hil.reports.map_figure import plot_closed_loop_map

    if args.map_sweep < 1:
        raise ConfigError(f"--map-sweep: need at least 1 variant per point, got {args.map_sweep}")
    params, design, cmin, cmax = robustness.design_grid(
        sc, points=args.map_grid, per_point=args.map_sweep
    )
    if args.scheduler:
        from hil.studies import distributed

        with distributed.connect(args.scheduler) as client:
            sw = distributed.run_sweep(
                client, sc, params, force=True, engine=args.engine, design=design
            )
    else:
        from hil.cli.sweep import tune_malloc

        tune_malloc()
        sw = sweep.run_sweep(sc, params, force=True, engine=args.engine, design=design)
    dm = robustness.design_map(sw, cmin, cmax, sc)
    path = args.out.with_name(args.out.stem + "-closed-loop.png")
    try:
        plot_closed_loop_map(dm, path, title=f"{sc.name}: closed loop at each (cmin, cmax)")
    except OSError as exc:
        raise ConfigError(f"--out: cannot write {path}: {exc.strerror}") from None
    return {
        "cmin": dm.cmin.tolist(),
        "cmax": dm.cmax.tolist(),
        "per_point": dm.per_point,
        "met_fraction": dm.met.tolist(),
        "diverged_fraction": dm.diverged.tolist(),
        "points": int(dm.met.size),
        "points_all_met": int(np.sum(dm.met == 1.0)),
        "file": str(path),
    }
