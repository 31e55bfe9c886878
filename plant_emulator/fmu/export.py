"""``hil fmu export``: a scenario's true plant as an FMI 2.0 co-simulation FMU.

The FMU holds a one-line module that imports :class:`plant_emulator.fmu.slave.KilnPlant`
and the scenario's values as the parameters' start values (``kiln_plant.json``), so
it steps the emulator's own model.  It is checked with fmpy's validation of the
model description and its structure before it is kept.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path

from hil.analysis import build
from hil.config.schema import Scenario
from hil.errors import ConfigError
from plant_emulator.fmu.extras import need
from plant_emulator.fmu.slave import PARAMS_FILE, UNLIMITED

#: The module inside the FMU that pythonfmu loads (resources/<name>.py).
MODULE = "kilnplant"
SHIM = (
    '"""The kiln-hil plant: the model is plant_emulator.model (kiln-hil must be installed)."""\n\n'
    "from plant_emulator.fmu.slave import KilnPlant\n\n"
    '__all__ = ["KilnPlant"]\n'
)


def start_values(sc: Scenario, *, max_step: float = 0.01) -> dict[str, float]:
    """The FMU's parameters for the scenario's true plant (c_real, lags, limits, delay)
    at rest at the scenario's initial state."""
    k, a = build.kiln_params(sc), build.actuator_params(sc)

    def lim(v: float | None, sign: float) -> float:
        return sign * UNLIMITED if v is None else float(v)

    return {
        "c_real": sc.plant.c_real,
        "V1": k.V1,
        "V2": k.V2,
        "S1": k.S1,
        "S2": k.S2,
        "S12": k.S12,
        "Tamb_C": k.Tamb_C,
        "d0": k.d0,
        "Rw": k.Rw,
        "tau1": a.tau[0],
        "tau2": a.tau[1],
        "p_min1": lim(a.p_min[0], -1.0),
        "p_min2": lim(a.p_min[1], -1.0),
        "p_max1": lim(a.p_max[0], 1.0),
        "p_max2": lim(a.p_max[1], 1.0),
        "delay": a.delay,
        "dT1_0": sc.initial.dT1,
        "dT2_0": sc.initial.dT2,
        "max_step": max_step,
    }


def problems(path: Path) -> list[str]:
    """What fmpy's validation finds wrong with an FMU (schema, names, structure, units)."""
    validation = need("fmpy.validation", "checking an FMU")
    found: list[str] = validation.validate_fmu(str(path))
    return found


def export_fmu(sc: Scenario, out: Path, *, max_step: float = 0.01) -> Path:
    """Write the FMU of the scenario's true plant to ``out`` (``.fmu``); returns it."""
    if out.suffix != ".fmu":
        raise ConfigError(f"-o {out}: the file name must end in .fmu")
    if out.parent and not out.parent.is_dir():
        raise ConfigError(f"-o {out}: no directory {out.parent}")
    builder = need("pythonfmu.builder", "hil fmu export")
    with tempfile.TemporaryDirectory(prefix="kiln-fmu-") as tmp:
        d = Path(tmp)
        script = d / f"{MODULE}.py"
        script.write_text(SHIM)
        params = d / PARAMS_FILE
        params.write_text(json.dumps(start_values(sc, max_step=max_step), indent=2) + "\n")
        staged = d / "out" / out.name
        staged.parent.mkdir()
        try:
            builder.FmuBuilder.build_FMU(script, dest=staged, project_files=[params])
        finally:  # pythonfmu leaves the script's folder on sys.path and its module loaded
            while str(d) in sys.path:
                sys.path.remove(str(d))
            sys.modules.pop(MODULE, None)
        found = problems(staged)
        if found:
            raise ConfigError(f"{out}: the exported FMU fails fmpy's validation: {found}")
        shutil.move(staged, out)
    return out
