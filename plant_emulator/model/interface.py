"""What the emulator and the offline loop need of a true plant: the step interface.

:class:`plant_emulator.model.kiln.Plant` (the built-in kilns) and
:class:`plant_emulator.fmu.load.FmuPlant` (a plant FMU) both provide it, so the
daemon and :func:`hil.analysis.simulation.simulate` step either one unchanged.
Pure: no I/O.
"""

from __future__ import annotations

from typing import Protocol

from plant_emulator.model.kiln import Coeffs, KilnParams, PlantState


class PlantModelError(RuntimeError):
    """The plant model failed while stepping (an FMU returned an error or raised).

    Raised once, by the step that failed; the plant's state stays at the last
    good step and later steps do not advance it.  The emulator then turns the
    heat off (PlantMode FAULT) and says so.
    """


class PlantModel(Protocol):
    """A true plant: two kilns' ΔT (K) and the heat delivered (W), stepped with the
    commanded heat held over each step."""

    @property
    def state(self) -> PlantState: ...

    @property
    def coeffs(self) -> Coeffs:
        """The kiln constants the rig's local hold is computed from."""
        ...

    @property
    def kiln(self) -> KilnParams: ...

    @property
    def c(self) -> float: ...

    def set_params(self, *, kiln: KilnParams | None = None, c: float | None = None) -> None:
        """Change the true plant at run time (the plant faults)."""
        ...

    def step(self, dt: float, u1: float, u2: float, *, t: float = 0.0) -> PlantState:
        """Advance by dt (s) from time t with the commands held; the new state."""
        ...
