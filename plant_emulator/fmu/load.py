"""A plant FMU behind the rig's step interface (:class:`FmuPlant`), loaded with fmpy.

Refused at load, with a :class:`~hil.errors.ConfigError` naming the file and what is
wrong: a file that is not an FMU, an FMU that fails fmpy's validation of its model
description, one that is not FMI 2.0 or has no co-simulation interface or no binary
for this platform, a mapped variable it lacks (or of the wrong kind or unit), a start
value it cannot take, an instantiation or initialisation that fails.

While stepping, an FMU that returns an error (or raises inside) or whose outputs are
not finite raises :class:`~plant_emulator.model.interface.PlantModelError` once; the
state stays at the last good step and later steps do not advance it (the emulator
then turns the heat off and says so).
"""

from __future__ import annotations

import ctypes
import importlib
import logging
import math
import shutil
import sys
import tempfile
import zipfile
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from xml.etree import ElementTree

from hil.analysis import build
from hil.config.fmu import OPTIONAL, REQUIRED, ROLES, FmuVar
from hil.config.schema import Scenario
from hil.errors import ConfigError
from plant_emulator.fmu.extras import need
from plant_emulator.model.interface import PlantModel, PlantModelError
from plant_emulator.model.kiln import Coeffs, KilnParams, PlantState, steady_state_input

log = logging.getLogger("plant_emulator")

#: The faults that change the true plant, and the parameter each needs.
FAULT_PARAMS = {"plant_c_step": "c_real", "plant_door": "S12"}
#: FMU log messages kept for the error of a failed step.
LOG_LINES = 8


@dataclass(frozen=True)
class Bound:
    """A mapped variable: value reference and the linear conversion to the rig's unit."""

    key: str
    var: str
    vr: int
    scale: float
    offset: float

    def to_rig(self, v: float) -> float:
        return self.scale * v + self.offset

    def to_fmu(self, v: float) -> float:
        return (v - self.offset) / self.scale


def _unit(v: Any) -> str | None:
    unit = v.unit
    if unit is None and v.declaredType is not None:
        unit = v.declaredType.unit
    return unit if isinstance(unit, str) else None


class FmuPlant:
    """The true plant stepped inside an FMU (fmpy's ``FMU2Slave``), one instance.

    ``coeffs`` and ``kiln`` are the scenario's (the rig's local hold is computed from
    them); ``c`` is the scenario's ``c_real``; :meth:`set_params` sets the mapped
    ``c_real`` / ``S12`` parameters.
    """

    def __init__(self, sc: Scenario, *, name: str = "plant", load: bool = True) -> None:
        if sc.plant.fmu is None:
            raise ConfigError(f"scenario {sc.name!r}: key 'plant.fmu' is not set")
        self.path = Path(sc.plant.fmu)
        self.scenario = sc
        self._kiln = build.kiln_params(sc)
        self._coeffs = Coeffs.of(self._kiln)
        self._c = sc.plant.c_real
        self.messages: deque[str] = deque(maxlen=LOG_LINES)
        self.failure: str | None = None
        self._fmu: Any = None
        self._tmp: str | None = None
        fmpy = need("fmpy", f"the plant FMU {self.path}")
        self.md = self._describe(fmpy)
        self._bind()
        self._arrays()
        if not load:  # checked only (check_fmu)
            return
        try:
            self._instantiate(fmpy, name)
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ loading
    def _where(self, key: str) -> str:
        return f"{self.path}: key 'plant.{key}'"

    def _describe(self, fmpy: Any) -> Any:
        p = self.path
        if not p.is_file():
            raise ConfigError(f"{p}: file not found (key 'plant.fmu')")
        if not zipfile.is_zipfile(p):
            raise ConfigError(f"{p}: not an FMU (not a zip archive; key 'plant.fmu')")
        from fmpy.model_description import ValidationError

        try:  # the version and the interface first: fmpy's validation depends on them
            with zipfile.ZipFile(p) as z:
                root = ElementTree.fromstring(z.read("modelDescription.xml"))
        except KeyError:
            raise ConfigError(f"{p}: not an FMU (no modelDescription.xml)") from None
        except (ElementTree.ParseError, OSError, zipfile.BadZipFile) as exc:
            raise ConfigError(f"{p}: cannot read its model description: {exc}") from None
        version = root.get("fmiVersion")
        if version != "2.0":
            raise ConfigError(f"{p}: FMI {version}: the rig steps FMI 2.0 co-simulation FMUs only")
        if root.find("CoSimulation") is None:
            raise ConfigError(
                f"{p}: a model-exchange FMU (no CoSimulation interface): the rig steps "
                "FMI 2.0 co-simulation FMUs only"
            )
        try:
            md = fmpy.read_model_description(str(p), validate=True)
        except ValidationError as exc:
            raise ConfigError(
                f"{p}: fails fmpy's validation of its model description: " + "; ".join(exc.problems)
            ) from None
        except Exception as exc:
            raise ConfigError(
                f"{p}: fails fmpy's validation of its model description: {exc}"
            ) from None
        platforms = fmpy.supported_platforms(str(p))
        if fmpy.platform not in platforms:
            raise ConfigError(
                f"{p}: no binary for this platform ({fmpy.platform}); it has "
                f"{', '.join(sorted(platforms)) or 'none'}"
            )
        return md

    def _bind(self) -> None:
        """Each DBC signal (and fault parameter) onto its FMU variable, checked."""
        md, m = self.md, self.scenario.plant.fmu_map
        variables = {v.name: v for v in md.modelVariables}
        needed = {FAULT_PARAMS[f.kind] for f in self.scenario.faults if f.kind in FAULT_PARAMS}
        self.bound: dict[str, Bound] = {}
        for key in (*REQUIRED, *OPTIONAL):
            fv, named = m.entry(key)
            v = variables.get(fv.var)
            if v is None:
                if key in REQUIRED or named or key in needed:
                    why = (
                        f" (fault {', '.join(k for k, p in FAULT_PARAMS.items() if p == key)})"
                        if key in needed and not named
                        else ""
                    )
                    raise ConfigError(
                        f"{self._where('fmu_map.' + key)}: the FMU has no variable "
                        f"{fv.var!r}{why}; it has {', '.join(sorted(variables))}"
                    )
                continue
            self.bound[key] = self._check(key, fv, v)

    def _check(self, key: str, fv: FmuVar, v: Any) -> Bound:
        role, rig_unit = ROLES[key]
        where = self._where(f"fmu_map.{key}")
        if v.type != "Real":
            raise ConfigError(f"{where}: {fv.var!r} is {v.type}, not Real")
        ok = {"input": ("input",), "output": ("output",), "parameter": ("parameter",)}[role]
        if v.causality not in ok:
            raise ConfigError(f"{where}: {fv.var!r} has causality {v.causality!r}, not {role!r}")
        if role == "parameter" and v.variability != "tunable":
            raise ConfigError(
                f"{where}: {fv.var!r} is not tunable (variability {v.variability!r}): the "
                "plant faults change it while the FMU runs"
            )
        unit = _unit(v)
        if fv.unit is not None and unit is not None and fv.unit != unit:
            raise ConfigError(f"{where}: unit {fv.unit!r}, but the FMU declares {unit!r}")
        if (
            unit is not None
            and unit != rig_unit
            and fv.unit is None
            and (fv.scale, fv.offset) == (1.0, 0.0)
        ):
            raise ConfigError(
                f"{where}: {fv.var!r} is in {unit!r}, the rig's {key} in {rig_unit!r}: give "
                f"{{ var = {fv.var!r}, unit = {unit!r}, scale = ..., offset = ... }}"
            )
        return Bound(key, fv.var, int(v.valueReference), fv.scale, fv.offset)

    def _callbacks(self) -> Any:
        from fmpy import calloc, free
        from fmpy.fmi2 import (
            fmi2CallbackAllocateMemoryTYPE,
            fmi2CallbackFreeMemoryTYPE,
            fmi2CallbackFunctions,
            fmi2CallbackLoggerTYPE,
        )

        def logger(_c: Any, _name: bytes, status: int, _cat: bytes, message: bytes) -> None:
            text = " ".join(message.decode("utf-8", "replace").split())
            self.messages.append(text)
            log.log(logging.WARNING if status >= 1 else logging.DEBUG, "FMU: %s", text)

        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(logger)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        try:
            from fmpy.logging import addLoggerProxy

            addLoggerProxy(ctypes.byref(cb))  # formats the FMU's printf-style messages
        except Exception:  # unformatted messages are still messages
            pass
        self._logger = logger  # the ctypes callback must outlive the instance
        return cb

    def _instantiate(self, fmpy: Any, name: str) -> None:
        from fmpy.fmi2 import FMU2Slave

        p, md = self.path, self.md
        self._tmp = tempfile.mkdtemp(prefix="kiln-plant-fmu-")
        try:
            fmpy.extract(str(p), self._tmp)
            fmu = FMU2Slave(
                guid=md.guid,
                unzipDirectory=self._tmp,
                modelIdentifier=md.coSimulation.modelIdentifier,
                instanceName=name,
            )
        except Exception as exc:
            raise ConfigError(f"{p}: cannot load its binary: {exc}") from None
        self._fmu = fmu
        stage = "instantiate"
        try:
            held = self._pythonfmu_module()
            before = 0 if held is None else sys.getrefcount(held)
            fmu.instantiate(callbacks=self._callbacks(), loggingOn=True)
            if held is not None:  # give back what pythonfmu's instantiate took
                global _python_fmus
                _python_fmus += 1
                for _ in range(before - sys.getrefcount(held)):
                    ctypes.pythonapi.Py_IncRef(ctypes.py_object(held))
            stage = "setupExperiment"
            fmu.setupExperiment(startTime=0.0)
            stage = "start values"
            self._start_values()
            stage = "enterInitializationMode"
            fmu.enterInitializationMode()
            x0 = self.scenario.initial
            u = steady_state_input(self._coeffs, x0.dT1, x0.dT2)
            self._set_inputs(*u)
            stage = "exitInitializationMode"
            fmu.exitInitializationMode()
            stage = "reading the outputs"
            self._state = self._read(u)
        except ConfigError:
            raise
        except Exception as exc:
            raise ConfigError(f"{p}: failed at {stage}: {exc}{self._said()}") from None
        s = self._state
        log.info(
            "plant FMU %s (%s, %s): starts at dT = (%.3f, %.3f) K, delivering (%.0f, %.0f) W",
            p,
            md.modelName,
            md.generationTool or "unknown tool",
            s.x1,
            s.x2,
            s.w1,
            s.w2,
        )

    def _pythonfmu_module(self) -> dict[str, Any] | None:
        """For an FMU built by pythonfmu: its Python module, imported here, and the
        module's namespace (else None).

        pythonfmu 0.7's ``fmi2Instantiate`` releases one reference to that namespace it
        does not own, so a second instance in the process (or any later use of the
        module) reads freed memory.  The caller holds the namespace across the call and
        restores what it lost.  Importing it here also turns a module that cannot be
        imported (kiln-hil missing, say) into an error that names it.
        """
        assert self._tmp is not None
        res = Path(self._tmp) / "resources"
        marker = res / "slavemodule.txt"
        if not marker.is_file():
            return None
        name = marker.read_text().strip()
        if str(res) not in sys.path:
            sys.path.insert(0, str(res))
        try:
            module = importlib.import_module(name)
        except Exception as exc:
            raise ConfigError(
                f"{self.path}: its Python module {name!r} cannot be imported here: {exc}"
            ) from None
        namespace: dict[str, Any] = module.__dict__
        return namespace

    def _start_values(self) -> None:
        variables = {v.name: v for v in self.md.modelVariables}
        for name, value in self.scenario.plant.fmu_start.items():
            v = variables.get(name)
            where = self._where(f"fmu_start.{name}")
            if v is None:
                raise ConfigError(f"{where}: the FMU has no variable {name!r}")
            if v.type != "Real" or v.causality not in ("parameter", "input"):
                raise ConfigError(
                    f"{where}: {name!r} is a {v.causality} {v.type}: only Real parameters "
                    "and inputs take start values"
                )
            self._fmu.setReal([v.valueReference], [value])

    def _said(self) -> str:
        return f" (the FMU said: {' | '.join(self.messages)})" if self.messages else ""

    # ------------------------------------------------------------------ stepping
    def _arrays(self) -> None:
        """The value references and value buffers of every tick's calls, made once (fmpy's
        ``setReal``/``getReal`` build them on every call)."""
        b = self.bound
        self._in = (b["Tf1_cmd"], b["Tf2_cmd"])
        self._out = [b[k] for k in ("dT1", "dT2", "Tf1_act", "Tf2_act") if k in b]
        self._in_vr = (ctypes.c_uint * 2)(*(x.vr for x in self._in))
        self._in_val = (ctypes.c_double * 2)()
        self._out_vr = (ctypes.c_uint * len(self._out))(*(x.vr for x in self._out))
        self._out_val = (ctypes.c_double * len(self._out))()

    def _set_inputs(self, u1: float, u2: float) -> None:
        v = self._in_val
        v[0], v[1] = self._in[0].to_fmu(u1), self._in[1].to_fmu(u2)
        self._fmu.fmi2SetReal(self._fmu.component, self._in_vr, 2, v)

    def _read(self, u: tuple[float, float]) -> PlantState:
        fmu, v = self._fmu, self._out_val
        fmu.fmi2GetReal(fmu.component, self._out_vr, len(self._out), v)
        x = {b.key: b.to_rig(v[i]) for i, b in enumerate(self._out)}
        return PlantState(x["dT1"], x["dT2"], x.get("Tf1_act", u[0]), x.get("Tf2_act", u[1]))

    @property
    def state(self) -> PlantState:
        return self._state

    @property
    def coeffs(self) -> Coeffs:
        return self._coeffs

    @property
    def kiln(self) -> KilnParams:
        return self._kiln

    @property
    def c(self) -> float:
        return self._c

    def set_params(self, *, kiln: KilnParams | None = None, c: float | None = None) -> None:
        """Set the mapped parameters (the plant faults); refused at load when unmapped."""
        changes: list[tuple[str, float]] = []
        if c is not None and c != self._c:
            self._c = c
            changes.append(("c_real", c))
        if kiln is not None and kiln.S12 != self._kiln.S12:
            changes.append(("S12", kiln.S12))
        if kiln is not None:
            self._kiln, self._coeffs = kiln, Coeffs.of(kiln)
        for key, value in changes:
            b = self.bound.get(key)
            if b is None:
                raise PlantModelError(f"{self.path}: no FMU parameter mapped for {key}")
            if self.failure is None:
                self._fmu.setReal([b.vr], [b.to_fmu(value)])

    def step(self, dt: float, u1: float, u2: float, *, t: float = 0.0) -> PlantState:
        """One communication step of dt from t with the heat (u1, u2) held."""
        if self.failure is not None:
            return self._state
        try:
            self._set_inputs(u1, u2)
            self._fmu.doStep(currentCommunicationPoint=t, communicationStepSize=dt)
            st = self._read((u1, u2))
        except Exception as exc:
            self.failure = f"{self.path}: step at t = {t:.3f} s failed: {exc}{self._said()}"
        else:
            if all(math.isfinite(v) for v in (st.x1, st.x2, st.w1, st.w2)):
                self._state = st
                return st
            self.failure = (
                f"{self.path}: step at t = {t:.3f} s returned non-finite outputs "
                f"(dT = ({st.x1}, {st.x2}) K, heat = ({st.w1}, {st.w2}) W){self._said()}"
            )
        raise PlantModelError(self.failure)

    def close(self) -> None:
        """Free the instance and remove the extracted FMU (safe to call twice)."""
        fmu, self._fmu = self._fmu, None
        # After a failed step the instance is left alone: pythonfmu 0.7 has already
        # released its Python object on that path, and freeing it again crashes.  The
        # library stays loaded either way: unloading a pythonfmu FMU crashes the process.
        if fmu is not None and self.failure is None:
            try:
                fmu.terminate()
                fmu.fmi2FreeInstance(fmu.component)
            except Exception as exc:
                log.debug("FMU terminate/free: %s", exc)
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None

    def __enter__(self) -> FmuPlant:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


#: pythonfmu FMUs instantiated in this process (see :func:`python_fmu_loaded`).
_python_fmus = 0


def python_fmu_loaded() -> bool:
    """Whether this process instantiated an FMU built by pythonfmu.  Such an FMU runs its
    slave in this very interpreter, and pythonfmu 0.7 leaves the heap in a state that
    Python's finalization can trip over (glibc aborts: "corrupted double-linked list"),
    so the process should end without it once its files are written
    (:func:`hil.cli.entry`)."""
    return _python_fmus > 0


def check_fmu(sc: Scenario) -> None:
    """What :class:`FmuPlant` checks before it loads the FMU's binary (the file, fmpy's
    validation, FMI 2.0 co-simulation, this platform, the mapping): ``hil up`` runs it
    before it starts anything."""
    if sc.plant.fmu is not None:
        FmuPlant(sc, load=False)


def true_plant(sc: Scenario, *, name: str = "plant") -> PlantModel:
    """The scenario's true plant: its FMU when ``[plant] fmu`` names one, else the
    built-in model (:func:`hil.analysis.build.true_plant`)."""
    if sc.plant.fmu is None:
        return build.true_plant(sc)
    return FmuPlant(sc, name=name)


def close(plant: object) -> None:
    """Release a plant from :func:`true_plant` (nothing to do for the built-in model)."""
    if isinstance(plant, FmuPlant):
        plant.close()


__all__ = ["FmuPlant", "check_fmu", "close", "python_fmu_loaded", "true_plant"]
