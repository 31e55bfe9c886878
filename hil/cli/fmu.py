"""``hil fmu``: the kilns as an FMI 2.0 co-simulation FMU, and any plant FMU checked.

``hil fmu export --scenario S -o kiln.fmu`` writes the scenario's true plant (c_real,
the actuator lags, saturation, delay; start values from the scenario) as an FMU
that steps the emulator's own model: where it runs, Python needs kiln-hil.
``hil fmu check F.fmu [--scenario S]`` loads an FMU as the rig would (fmpy's
validation, FMI 2.0 co-simulation, the scenario's ``[plant.fmu_map]``) and prints
its variables.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hil.errors import EXIT_OK


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "fmu", help="export the kilns as an FMU; check a plant FMU", description=__doc__
    )
    fsub = p.add_subparsers(dest="fmu_command", metavar="ACTION", required=True)
    e = fsub.add_parser(
        "export",
        help="write a scenario's true plant as an FMI 2.0 co-simulation FMU",
        description="Write the scenario's true plant (kilns, heat sources' lags, "
        "saturation, delay) as an FMI 2.0 co-simulation FMU, checked with fmpy.",
    )
    e.add_argument(
        "--scenario",
        required=True,
        metavar="NAME_OR_PATH",
        help="the scenario whose true plant is exported (a shipped name or a TOML file)",
    )
    e.add_argument(
        "-o", "--out", required=True, type=Path, metavar="FILE.fmu", help="the FMU to write"
    )
    e.add_argument(
        "--max-step",
        type=float,
        default=0.01,
        metavar="S",
        help="largest RK4 step inside one communication step (default 0.01 s, the emulator's)",
    )
    e.set_defaults(func=run_export)
    c = fsub.add_parser(
        "check",
        help="load a plant FMU as the emulator would and list its variables",
        description="Load an FMU as the emulator would: fmpy's validation, FMI 2.0 "
        "co-simulation, the mapping, instantiation and initialisation.",
    )
    c.add_argument("fmu", type=Path, metavar="FILE.fmu", help="the FMU to check")
    c.add_argument(
        "--scenario",
        default="paper-set2",
        metavar="NAME_OR_PATH",
        help="the scenario whose [plant.fmu_map] and start values apply (default paper-set2)",
    )
    c.add_argument("--json", action="store_true", help="print the result as JSON")
    c.set_defaults(func=run_check)


def run_export(args: argparse.Namespace) -> int:
    from hil.config.schema import load_scenario
    from plant_emulator.fmu.export import export_fmu

    if not 0 < args.max_step <= 1.0:
        from hil.errors import ConfigError

        raise ConfigError(f"--max-step: {args.max_step} outside (0, 1] s")
    sc = load_scenario(args.scenario)
    out = export_fmu(sc, args.out, max_step=args.max_step)
    print(f"{out}: FMI 2.0 co-simulation FMU of {sc.name}'s true plant (fmpy: valid)")
    return EXIT_OK


def run_check(args: argparse.Namespace) -> int:
    from hil.config.schema import load_scenario
    from plant_emulator.fmu.export import problems
    from plant_emulator.fmu.load import FmuPlant

    sc = load_scenario(args.scenario)
    plant_cfg = sc.plant.model_copy(update={"fmu": str(args.fmu.absolute())})
    sc = sc.model_copy(update={"plant": plant_cfg})
    with FmuPlant(sc, name="check") as plant:
        md = plant.md
        st = plant.state
        out = {
            "fmu": str(args.fmu),
            "model": md.modelName,
            "generation_tool": md.generationTool,
            "mapping": {k: b.var for k, b in plant.bound.items()},
            "initial": {"dT1": st.x1, "dT2": st.x2, "Tf1_act": st.w1, "Tf2_act": st.w2},
            "variables": [
                {
                    "name": v.name,
                    "causality": v.causality,
                    "variability": v.variability,
                    "unit": v.unit,
                    "start": v.start,
                }
                for v in md.modelVariables
            ],
            "structure_problems": problems(args.fmu),
        }
    if args.json:
        print(json.dumps(out, indent=2))
        return EXIT_OK
    print(f"{out['fmu']}: {out['model']} ({out['generation_tool']}), FMI 2.0 co-simulation")
    for v in out["variables"]:
        unit = f" [{v['unit']}]" if v["unit"] else ""
        start = "" if v["start"] is None else f" = {v['start']}"
        print(f"  {v['causality']:<10} {v['name']}{unit}{start}")
    print("  mapping: " + ", ".join(f"{k} <- {n}" for k, n in out["mapping"].items()))
    print(
        "  starts at dT = ({dT1:.3f}, {dT2:.3f}) K, heat = ({Tf1_act:.0f}, {Tf2_act:.0f}) W".format(
            **out["initial"]
        )
    )
    for p in out["structure_problems"]:
        print(f"  note (fmpy, not needed to run): {p}")
    return EXIT_OK
