"""The two-kiln plant as an FMI 2.0 co-simulation slave (pythonfmu), for ``hil fmu export``.

The slave steps :class:`plant_emulator.model.kiln.Plant`, the emulator's own model
(kilns, actuator lags, saturation, transport delay, RK4): there is no second
implementation of the equations.  So the FMU needs, where it runs, a Python with
kiln-hil installed (pythonfmu's own Python part travels inside the FMU).

Variables (the names are the DBC's signals where there is one, so a scenario that
plays the FMU back needs no mapping):

- inputs ``Tf1_cmd``, ``Tf2_cmd`` [W]: the commanded heat (HeatCmd);
- outputs ``dT1``, ``dT2`` [K] (PlantTemps) and ``Tf1_act``, ``Tf2_act`` [W], the
  delivered heat (PlantStatus);
- parameters: the true ``c_real``, the kilns' geometry (Table 1), the lags ``tau1``,
  ``tau2``, the saturation ``p_min*``/``p_max*`` (magnitude >= 1e30: none), the
  transport ``delay``, the rest state ``dT1_0``, ``dT2_0`` and the RK4 ``max_step``.
  ``c_real`` and ``S12`` are tunable (the plant faults change them mid-run).

Start values come from ``kiln_plant.json`` in the FMU's resources, written by the
exporter from a scenario.  The plant starts at rest at (``dT1_0``, ``dT2_0``), its
heat sources delivering the holding heat.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any
from xml.etree.ElementTree import Element, SubElement

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real
from pythonfmu.enums import Fmi2Initial

from plant_emulator.model.kiln import (
    ActuatorParams,
    KilnParams,
    Plant,
    steady_state_input,
)

#: The start values' file in the FMU's resources.
PARAMS_FILE = "kiln_plant.json"
#: A saturation limit at or beyond this magnitude means none.
UNLIMITED = 1e30

#: name -> (unit, description) of every parameter, in the order of the model description.
PARAMETERS: dict[str, tuple[str, str]] = {
    "c_real": ("J/(kg.K)", "specific heat of the kilns' air, the true c"),
    "V1": ("m3", "volume of kiln 1"),
    "V2": ("m3", "volume of kiln 2"),
    "S1": ("m2", "outer wall of kiln 1"),
    "S2": ("m2", "outer wall of kiln 2"),
    "S12": ("m2", "wall between the kilns"),
    "Tamb_C": ("degC", "ambient temperature"),
    "d0": ("kg/m3", "air density at ambient temperature"),
    "Rw": ("m2.K/W", "thermal resistance of the walls"),
    "tau1": ("s", "lag of heat source 1"),
    "tau2": ("s", "lag of heat source 2"),
    "p_min1": ("W", "lowest heat source 1 delivers (<= -1e30: none)"),
    "p_min2": ("W", "lowest heat source 2 delivers (<= -1e30: none)"),
    "p_max1": ("W", "highest heat source 1 delivers (>= 1e30: none)"),
    "p_max2": ("W", "highest heat source 2 delivers (>= 1e30: none)"),
    "delay": ("s", "transport delay from command to heat source"),
    "dT1_0": ("K", "kiln 1 at rest at the start, above ambient"),
    "dT2_0": ("K", "kiln 2 at rest at the start, above ambient"),
    "max_step": ("s", "largest RK4 step inside one communication step"),
}
TUNABLE = ("c_real", "S12")
INPUTS = {"Tf1_cmd": "commanded heat, source 1", "Tf2_cmd": "commanded heat, source 2"}
OUTPUTS: dict[str, tuple[str, str]] = {
    "dT1": ("K", "kiln 1 above ambient"),
    "dT2": ("K", "kiln 2 above ambient"),
    "Tf1_act": ("W", "heat delivered by source 1"),
    "Tf2_act": ("W", "heat delivered by source 2"),
}
UNITS = sorted({u for u, _ in (*PARAMETERS.values(), *OUTPUTS.values())} | {"W"})


def defaults() -> dict[str, float]:
    """The parameters' start values of the paper's plant at rest at ΔT = 0."""
    k, a = KilnParams(), ActuatorParams()
    return {
        "c_real": 1005.0,
        **{f.name: float(getattr(k, f.name)) for f in dataclasses.fields(k)},
        "tau1": a.tau[0],
        "tau2": a.tau[1],
        "p_min1": -UNLIMITED,
        "p_min2": -UNLIMITED,
        "p_max1": UNLIMITED,
        "p_max2": UNLIMITED,
        "delay": a.delay,
        "dT1_0": 0.0,
        "dT2_0": 0.0,
        "max_step": 0.01,
    }


def _limit(v: float) -> float | None:
    return None if abs(v) >= UNLIMITED else v


class KilnPlant(Fmi2Slave):
    """The true plant of a scenario: two kilns and their heat sources."""

    author = "kiln-hil"
    description = "Two adjacent kilns with lagged heat sources (Palmieri et al. 2019, eqs. 40-43)"

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        values = defaults()
        if self.resources is not None and (Path(self.resources) / PARAMS_FILE).exists():
            values.update(json.loads((Path(self.resources) / PARAMS_FILE).read_text()))
        for name, (_unit, desc) in PARAMETERS.items():
            setattr(self, name, float(values[name]))
            var = "tunable" if name in TUNABLE else "fixed"
            self.register_variable(
                Real(
                    name,
                    causality=Fmi2Causality.parameter,
                    variability=Fmi2Variability[var],
                    description=desc,
                )
            )
        self._plant = self._build()
        u = steady_state_input(self._plant.coeffs, self.dT1_0, self.dT2_0)
        self.Tf1_cmd, self.Tf2_cmd = u
        for name, desc in INPUTS.items():
            self.register_variable(
                Real(
                    name,
                    causality=Fmi2Causality.input,
                    variability=Fmi2Variability.continuous,
                    description=desc,
                )
            )
        for name, (_unit, desc) in OUTPUTS.items():
            self.register_variable(
                Real(
                    name,
                    causality=Fmi2Causality.output,
                    variability=Fmi2Variability.continuous,
                    initial=Fmi2Initial.calculated,
                    description=desc,
                    getter=self._output(name),
                )
            )

    # ------------------------------------------------------------------ the model
    def _build(self) -> Plant:
        kiln = KilnParams(
            V1=self.V1,
            V2=self.V2,
            S1=self.S1,
            S2=self.S2,
            S12=self.S12,
            Tamb_C=self.Tamb_C,
            d0=self.d0,
            Rw=self.Rw,
        )
        act = ActuatorParams(
            tau=(self.tau1, self.tau2),
            p_min=(_limit(self.p_min1), _limit(self.p_min2)),
            p_max=(_limit(self.p_max1), _limit(self.p_max2)),
            delay=self.delay,
        )
        return Plant.at_steady_state(
            kiln, self.c_real, act, self.dT1_0, self.dT2_0, max_step=self.max_step
        )

    def _output(self, name: str) -> Any:
        field = {"dT1": "x1", "dT2": "x2", "Tf1_act": "w1", "Tf2_act": "w2"}[name]
        return lambda: getattr(self._plant.state, field)

    def exit_initialization_mode(self) -> None:
        """The parameters are final now: the plant at rest at (dT1_0, dT2_0)."""
        self._plant = self._build()

    def do_step(self, current_time: float, step_size: float) -> bool:
        p = self._plant
        if (self.c_real, self.S12) != (p.c, p.kiln.S12):  # a tunable parameter changed
            p.set_params(kiln=dataclasses.replace(p.kiln, S12=self.S12), c=self.c_real)
        st = p.step(step_size, self.Tf1_cmd, self.Tf2_cmd, t=current_time)
        return math.isfinite(st.x1) and math.isfinite(st.x2)

    # ------------------------------------------------------------------ the description
    def to_xml(self, model_options: dict[str, str] | None = None) -> Element:
        """pythonfmu's model description plus what FMI 2.0 asks and fmpy's validation
        checks: the units, and the outputs (initial = calculated) as initial unknowns."""
        root: Element = super().to_xml(model_options or {})
        units = {
            **{n: u for n, (u, _) in PARAMETERS.items()},
            **dict.fromkeys(INPUTS, "W"),
            **{n: u for n, (u, _) in OUTPUTS.items()},
        }
        for sv in root.iter("ScalarVariable"):
            real = sv.find("Real")
            if real is not None and sv.get("name") in units:
                real.set("unit", units[sv.attrib["name"]])
        defs = Element("UnitDefinitions")
        for u in UNITS:
            SubElement(defs, "Unit", name=u)
        after = next(i for i, el in enumerate(root) if el.tag == "CoSimulation")
        root.insert(after + 1, defs)
        structure = root.find("ModelStructure")
        assert structure is not None
        outputs = structure.find("Outputs")
        if outputs is not None:
            initial = SubElement(structure, "InitialUnknowns")
            for unknown in outputs:
                SubElement(initial, "Unknown", index=unknown.attrib["index"])
        return root
