"""From a validated :class:`~hil.config.schema.Scenario` to the pure core's objects.

The one place that maps configuration onto the model, the design and the
reference schedule, so the offline simulation, ``hil analyze`` and both daemons
build exactly the same things; and the one place the offline commands' overrides
(``--tuning``, ``--delay-samples``, ...) are applied to a scenario.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from controller.law.cone import CONVENTIONAL, ConeTuning, Ramp
from controller.law.kiln import KilnSMC, Uncertainty
from hil.config.schema import RampLaw, Scenario
from hil.errors import ConfigError
from plant_emulator.model.kiln import ActuatorParams, KilnParams, Plant

#: The most samples of bus delay an override may add (``--delay-samples``).
MAX_DELAY_SAMPLES = 100


def with_overrides(
    sc: Scenario,
    *,
    bound: Literal["eq29", "structured"] | None = None,
    tuning: Literal["conventional", "cone"] | None = None,
    delay_samples: int | None = None,
    duration_s: float | None = None,
) -> Scenario:
    """The scenario with the command line's overrides (None keeps the scenario's value);
    raises ConfigError naming the option that is out of range."""
    upd: dict[str, Any] = {}
    design: dict[str, Any] = {}
    if bound:
        design["bound"] = bound
    if tuning:
        design["tuning"] = tuning
    if design:
        upd["design"] = sc.design.model_copy(update=design)
    if delay_samples is not None:
        if not 0 <= delay_samples <= MAX_DELAY_SAMPLES:
            raise ConfigError(f"--delay-samples: {delay_samples} outside 0..{MAX_DELAY_SAMPLES}")
        upd["delay_samples"] = delay_samples
    if duration_s is not None:
        if not 0 < duration_s < 1e6:
            raise ConfigError(f"--duration: {duration_s} must be positive")
        upd["duration_s"] = duration_s
    return sc.model_copy(update=upd) if upd else sc


def kiln_params(sc: Scenario) -> KilnParams:
    g = sc.plant.kiln
    return KilnParams(
        V1=g.V1, V2=g.V2, S1=g.S1, S2=g.S2, S12=g.S12, Tamb_C=g.Tamb_C, d0=g.d0, Rw=g.Rw
    )


def actuator_params(sc: Scenario) -> ActuatorParams:
    p = sc.plant
    return ActuatorParams(tau=p.tau_a, p_min=p.p_min, p_max=p.p_max, delay=p.transport_delay_s)


def true_plant(sc: Scenario, *, max_step: float = 0.01) -> Plant:
    """The plant as it really is (c_real), resting at the scenario's initial state.

    Refused for a scenario whose plant is an FMU: loading one is I/O, done by
    :func:`plant_emulator.fmu.load.true_plant`, never silently replaced by this model."""
    if sc.plant.fmu is not None:
        raise ConfigError(
            f"scenario {sc.name!r}: the plant is the FMU {sc.plant.fmu} (key 'plant.fmu'); "
            "this command steps the built-in model only"
        )
    return Plant.at_steady_state(
        kiln_params(sc),
        sc.plant.c_real,
        actuator_params(sc),
        sc.initial.dT1,
        sc.initial.dT2,
        max_step=max_step,
    )


def _ramp(law: RampLaw) -> Ramp:
    return Ramp(lo=law.lo, hi=law.hi, e_lo=law.e_lo, e_hi=law.e_hi)


def tuning(sc: Scenario) -> ConeTuning:
    d = sc.design
    if d.tuning == "conventional":
        return CONVENTIONAL
    return ConeTuning(
        sigma=_ramp(d.cone.sigma),
        eps=_ramp(d.cone.eps),
        sigma_on=1 if d.cone.sigma.on == "e1" else 2,
        eps_on=1 if d.cone.eps.on == "e1" else 2,
    )


def sigma_max(sc: Scenario) -> float:
    """The largest σ the tuning can reach (1 for conventional tuning)."""
    return (
        1.0
        if sc.design.tuning == "conventional"
        else max(sc.design.cone.sigma.lo, sc.design.cone.sigma.hi)
    )


def design(sc: Scenario, *, sigma_override: float | None = None) -> KilnSMC:
    d = sc.design
    return KilnSMC(
        kiln=kiln_params(sc),
        unc=Uncertainty(d.cmin, d.cmax),
        eta=d.eta,
        phi=d.phi,
        tuning=tuning(sc),
        sigma_override=sigma_override,
        bound=d.bound,
    )


@dataclass(frozen=True)
class References:
    """Piecewise-linear references: value and rate of each channel at time t."""

    initial: tuple[float, float]
    # per channel: sorted (t_start, t_end, v_from, v_to)
    segments: tuple[tuple[tuple[float, float, float, float], ...], ...]

    @classmethod
    def of(cls, sc: Scenario) -> References:
        init = (sc.initial.dT1, sc.initial.dT2)
        segs: list[list[tuple[float, float, float, float]]] = [[], []]
        current = list(init)
        for ev in sorted(sc.references, key=lambda e: e.t):
            ch = ev.channel - 1
            segs[ch].append((ev.t, ev.t + ev.ramp_s, current[ch], ev.value))
            current[ch] = ev.value
        return cls(initial=init, segments=(tuple(segs[0]), tuple(segs[1])))

    def at(self, ch: int, t: float) -> tuple[float, float]:
        """(value, rate) of channel ch (0-based) at time t."""
        v, rate = self.initial[ch], 0.0
        for t0, t1, a, b in self.segments[ch]:
            if t < t0:
                break
            if t >= t1:
                v, rate = b, 0.0
            else:
                v = a + (b - a) * (t - t0) / (t1 - t0)
                rate = (b - a) / (t1 - t0)
        return v, rate
