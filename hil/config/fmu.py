"""A scenario's plant FMU: how its variables map onto the DBC's signals.

``[plant] fmu = "path.fmu"`` (relative to the scenario file) names the FMU;
``[plant.fmu_map]`` maps each DBC signal onto an FMU variable, by name or as a table
with the variable's unit and a linear conversion::

    [plant.fmu_map]
    Tf1_cmd = "Q_burner1"                               # HeatCmd, W
    dT1 = { var = "T_kiln1", unit = "degC", offset = -15.0 }   # PlantTemps, K

A key left out maps to the variable of its own name, which is what ``hil fmu
export`` writes, so a plant exported by the rig needs no table.  ``[plant.fmu_start]``
sets the FMU's parameters (start values) before it is initialised.  The FMU
itself (FMI 2.0, co-simulation, the variables there) is checked when it is loaded
(:mod:`plant_emulator.fmu.load`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, model_validator

Finite = Annotated[float, Field(allow_inf_nan=False)]

#: The DBC signals an FMU plant must provide: its inputs (HeatCmd) and outputs (PlantTemps).
REQUIRED = ("Tf1_cmd", "Tf2_cmd", "dT1", "dT2")
#: Optional: the delivered heat (PlantStatus; without it, what was applied is reported)
#: and the parameters the plant faults change (plant_c_step, plant_door).
OPTIONAL = ("Tf1_act", "Tf2_act", "c_real", "S12")
#: Each key's role and the unit the rig uses for it.
ROLES: dict[str, tuple[str, str]] = {
    "Tf1_cmd": ("input", "W"),
    "Tf2_cmd": ("input", "W"),
    "dT1": ("output", "K"),
    "dT2": ("output", "K"),
    "Tf1_act": ("output", "W"),
    "Tf2_act": ("output", "W"),
    "c_real": ("parameter", "J/(kg.K)"),
    "S12": ("parameter", "m2"),
}


class FmuVar(BaseModel):
    """One FMU variable: ``rig value = scale * FMU value + offset`` (the inverse for an
    input).  ``unit``, when given, must be the unit the FMU declares for it."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    var: Annotated[str, Field(min_length=1)]
    unit: str | None = None
    scale: Finite = 1.0
    offset: Finite = 0.0

    @model_validator(mode="after")
    def _scale(self) -> FmuVar:
        if self.scale == 0.0:
            raise ValueError("scale must not be 0")
        return self


class FmuMap(BaseModel):
    """DBC signal (or plant parameter) -> FMU variable."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    Tf1_cmd: str | FmuVar | None = None
    Tf2_cmd: str | FmuVar | None = None
    dT1: str | FmuVar | None = None
    dT2: str | FmuVar | None = None
    Tf1_act: str | FmuVar | None = None
    Tf2_act: str | FmuVar | None = None
    c_real: str | FmuVar | None = None
    S12: str | FmuVar | None = None

    def entry(self, key: str) -> tuple[FmuVar, bool]:
        """The variable for ``key`` and whether the scenario named it (else the default:
        the variable of the same name)."""
        v = getattr(self, key)
        if v is None:
            return FmuVar(var=key), False
        return (FmuVar(var=v) if isinstance(v, str) else v), True


def fmu_path(fmu: str, scenario_file: Path) -> str:
    """``[plant] fmu`` as an absolute path: relative paths are the scenario file's."""
    return os.path.abspath(Path(scenario_file).parent / Path(fmu).expanduser())


__all__ = ["OPTIONAL", "REQUIRED", "ROLES", "FmuMap", "FmuVar", "fmu_path"]
