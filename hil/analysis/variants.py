"""The plant variants of a sweep: which parameters vary, over what, and the N draws.

A variant is one true plant (its c_real, Table-1 geometry, actuator lags, heat
limits and transport delay) and the noise of the sensors the controller reads; the
design stays the scenario's.  ``--vary`` items name a range per parameter; the draws
are uniform, Latin hypercube or Sobol (``scipy.stats.qmc``), or an even grid, in a
fixed parameter order, so a seed always gives the same variants.  All N are drawn
before a sweep runs, so splitting them into blocks changes no variant.  Pure: no I/O.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from hil.analysis import build
from hil.config.schema import Scenario
from hil.errors import ConfigError
from plant_emulator.model.kiln import KilnParams, Plant

Arr = NDArray[np.float64]

#: The parameters a sweep can vary: c is the true plant's c_real, then Table 1, the
#: actuator lags (s), the upper heat limits of the two sources (W; inf: unlimited), the
#: transport delay (s) and the standard deviation of the sensor noise the controller
#: reads (K; the plant and the metrics keep the true temperatures).
PARAMS = (
    "c",
    "V1",
    "V2",
    "S1",
    "S2",
    "S12",
    "Rw",
    "d0",
    "tau_a1",
    "tau_a2",
    "p_max1",
    "p_max2",
    "delay",
    "noise",
)
#: What the structured bound still covers: c, and what lies outside the kiln model.
STRUCTURED_SAFE = ("c", "tau_a1", "tau_a2", "p_max1", "p_max2", "delay", "noise")
#: The parameters whose range may start at 0.
MAY_BE_ZERO = ("S12", "delay", "noise")
#: How ``--sample`` draws the variants.
SAMPLERS = ("uniform", "lhs", "sobol")

_RANGE = re.compile(r"^\s*([-+0-9.eE]+)\s*:\s*([-+0-9.eE]+)\s*$")
_PCT = re.compile(r"^\s*(?:±|\+-|\+/-)?\s*([0-9.eE+]+)\s*%\s*$")


def nominal(sc: Scenario) -> dict[str, float]:
    """The scenario's own value of every parameter in :data:`PARAMS`."""
    g, p = sc.plant.kiln, sc.plant
    return {
        "c": p.c_real,
        "V1": g.V1,
        "V2": g.V2,
        "S1": g.S1,
        "S2": g.S2,
        "S12": g.S12,
        "Rw": g.Rw,
        "d0": g.d0,
        "tau_a1": p.tau_a[0],
        "tau_a2": p.tau_a[1],
        "p_max1": math.inf if p.p_max[0] is None else p.p_max[0],
        "p_max2": math.inf if p.p_max[1] is None else p.p_max[1],
        "delay": p.transport_delay_s,
        "noise": 0.0,
    }


@dataclass(frozen=True)
class VaryRange:
    """A parameter drawn uniformly from [lo, hi]; ``spec`` is the item as written."""

    name: str
    lo: float
    hi: float
    spec: str


def default_specs(sc: Scenario, specs: list[str] | None) -> list[str]:
    """The ``--vary`` items a sweep uses: as given; none given: c over the design's own
    [cmin, cmax]; ``["none"]``: no item (N copies of the nominal plant)."""
    if specs is None:
        return [f"c={sc.design.cmin:g}:{sc.design.cmax:g}"]
    if [s.strip().lower() for s in specs] == ["none"]:
        return []
    return list(specs)


def parse_vary(specs: str | list[str] | None, base: Mapping[str, float]) -> dict[str, VaryRange]:
    """``"c=772:1127,S12=±20%"`` -> ranges; raises ConfigError naming the bad item.

    ``NAME=LO:HI`` is an absolute range, ``NAME=±P%`` (also ``+-P%`` or ``P%``) is
    the nominal value ± P percent (0 <= P < 100).  Every name of :data:`PARAMS` takes
    either form; values must stay positive (S12, delay and noise may be 0).
    """
    if specs is None:
        return {}
    items = [
        s for chunk in ([specs] if isinstance(specs, str) else specs) for s in chunk.split(",")
    ]
    out: dict[str, VaryRange] = {}
    for raw in items:
        item = raw.strip()
        if not item:
            continue
        where = f"--vary: bad item '{item}'"
        name, eq, val = item.partition("=")
        name = name.strip()
        if not eq:
            raise ConfigError(f"{where}: expected NAME=LO:HI or NAME=±P%")
        if name not in PARAMS:
            raise ConfigError(f"{where}: unknown parameter '{name}' (known: {', '.join(PARAMS)})")
        if name in out:
            raise ConfigError(f"{where}: '{name}' given twice")
        lo, hi = _bounds(where, name, val, base)
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ConfigError(f"{where}: bounds must be finite")
        if lo > hi:
            raise ConfigError(f"{where}: lower bound {lo:g} above upper bound {hi:g}")
        if lo < 0.0 or (lo == 0.0 and name not in MAY_BE_ZERO):
            raise ConfigError(f"{where}: {name} must stay positive (range starts at {lo:g})")
        out[name] = VaryRange(name=name, lo=lo, hi=hi, spec=item)
    return out


def _bounds(where: str, name: str, val: str, base: Mapping[str, float]) -> tuple[float, float]:
    """(lo, hi) of one item's value: ``LO:HI`` or ``±P%`` of the nominal value."""
    m, mp = _RANGE.match(val), _PCT.match(val)
    try:
        if m:
            return float(m.group(1)), float(m.group(2))
        if mp:
            pct = float(mp.group(1))
            if not 0.0 <= pct < 100.0:
                raise ConfigError(f"{where}: percentage must be in [0, 100), got {pct:g}")
            if not math.isfinite(base[name]):
                raise ConfigError(f"{where}: {name} is unlimited in the scenario; give LO:HI")
            return base[name] * (1 - pct / 100.0), base[name] * (1 + pct / 100.0)
    except ValueError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"{where}: not a number ({exc})") from None
    raise ConfigError(f"{where}: expected NAME=LO:HI or NAME=±P%")


def structure_warnings(sc: Scenario, vary: Mapping[str, VaryRange]) -> list[str]:
    """Why these variants break an assumption of the scenario's design ([] when none)."""
    beyond_c = [k for k in vary if k not in STRUCTURED_SAFE]
    if sc.design.bound == "structured" and beyond_c:
        return [
            f"the structured bound assumes c is the only uncertainty of the kiln model; "
            f"varying {', '.join(beyond_c)} breaks that assumption (the true Δ is no "
            "longer diagonal)"
        ]
    return []


def draw_variants(
    sc: Scenario,
    vary: Mapping[str, VaryRange],
    n: int,
    *,
    seed: int = 0,
    grid: bool = False,
    sample: str = "uniform",
) -> dict[str, Arr]:
    """N parameter sets over the ranges: ``sample`` uniform (independent draws), lhs
    (Latin hypercube) or sobol (scrambled Sobol points) over the varied parameters in
    :data:`PARAMS` order; ``grid``: evenly spaced, lo to hi, every parameter together."""
    if n < 1:
        raise ConfigError(f"--samples: need at least 1, got {n}")
    if sample not in SAMPLERS:
        raise ConfigError(f"--sample: unknown sampler '{sample}' (known: {', '.join(SAMPLERS)})")
    base = nominal(sc)
    names = [k for k in PARAMS if k in vary]  # fixed order: the same seed, the same variants
    unit: Arr | None = None
    if names and not grid and sample != "uniform":
        unit = _qmc(sample, len(names), n, seed)
    rng = np.random.default_rng(seed)
    out: dict[str, Arr] = {}
    for name in PARAMS:
        r = vary.get(name)
        if r is None:
            out[name] = np.full(n, float(base[name]))
        elif grid:
            out[name] = np.linspace(r.lo, r.hi, n)
        elif unit is not None:
            out[name] = r.lo + (r.hi - r.lo) * unit[:, names.index(name)]
        else:
            out[name] = rng.uniform(r.lo, r.hi, n)
    return out


def _qmc(sample: str, d: int, n: int, seed: int) -> Arr:
    """n points of the unit d-cube from ``scipy.stats.qmc`` (lhs or scrambled sobol)."""
    try:
        from scipy.stats import qmc  # type: ignore[import-untyped]
    except ImportError:
        raise ConfigError(
            f"--sample {sample} needs scipy (pip install 'kiln-hil[sampling]')"
        ) from None
    if sample == "lhs":
        pts = qmc.LatinHypercube(d=d, seed=seed).random(n)
    else:
        import warnings

        with warnings.catch_warnings():  # n not a power of 2: balance warning, still valid
            warnings.simplefilter("ignore", UserWarning)
            pts = qmc.Sobol(d=d, scramble=True, seed=seed).random(n)
    return np.asarray(pts, dtype=float)


def variant_kiln(sc: Scenario, params: Mapping[str, Arr], i: int) -> KilnParams:
    """The true kiln geometry of variant i (Tamb is the scenario's)."""
    return KilnParams(
        V1=float(params["V1"][i]),
        V2=float(params["V2"][i]),
        S1=float(params["S1"][i]),
        S2=float(params["S2"][i]),
        S12=float(params["S12"][i]),
        Tamb_C=sc.plant.kiln.Tamb_C,
        d0=float(params["d0"][i]),
        Rw=float(params["Rw"][i]),
    )


def variant_plant(
    sc: Scenario, params: Mapping[str, Arr], i: int, *, max_step: float = 0.01
) -> Plant:
    """The scalar :class:`Plant` of variant i at the scenario's initial state, for
    ``simulate(sc, true_plant=...)`` (the design stays the scenario's; the sensor
    noise is not the plant's, see :func:`hil.analysis.noise.normal_pairs`)."""
    base = build.actuator_params(sc)
    pmax = tuple(
        None if base.p_max[ch] is None and math.isinf(v) else v
        for ch, v in enumerate((float(params["p_max1"][i]), float(params["p_max2"][i])))
    )
    act = replace(
        base,
        tau=(float(params["tau_a1"][i]), float(params["tau_a2"][i])),
        p_max=(pmax[0], pmax[1]),
        delay=float(params["delay"][i]),
    )
    return Plant.at_steady_state(
        variant_kiln(sc, params, i),
        float(params["c"][i]),
        act,
        sc.initial.dT1,
        sc.initial.dT2,
        max_step=max_step,
    )
