"""A robustness study of one design over a sweep: which variants meet a claim, and where
in the space of uncertain parameters the others lie.

The claim is the paper's Set II one, max |ΔT2 − ref2| after the step below
:data:`SET2_CLAIM_K` (a diverged or undefined variant does not meet it).  For each
varied parameter the study gives the failing fraction over equal-width bins of its
range, and over the two parameters whose bins differ most, the failing fraction on
their joint grid.  A design map (``hil analyze --map --map-sweep N``) is a closed-loop
sweep at each point of a (cmin, cmax) grid.  Pure: no I/O
(``benchmarks/bench_sweep_robustness.py`` runs the study).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from hil.analysis.accumulate import Bools
from hil.analysis.sweep import Sweep
from hil.analysis.variants import draw_variants
from hil.config.schema import Scenario
from hil.errors import ConfigError

Arr = NDArray[np.float64]
#: The paper's Set II claim: |ΔT2 − ref2| stays below this (K) after the step.
SET2_CLAIM_K = 5.0


@dataclass(frozen=True)
class Marginal:
    """The failing fraction of one parameter's bins: ``edges`` (bins + 1), ``n`` and
    ``fail`` per bin."""

    name: str
    edges: Arr
    n: NDArray[np.int64]
    fail: Arr

    @property
    def spread(self) -> float:
        """How much the failing fraction changes across the bins (max - min)."""
        f = self.fail[self.n > 0]
        return float(f.max() - f.min()) if f.size else 0.0


@dataclass(frozen=True)
class Study:
    """The claim over a sweep: ``met`` per variant, per-parameter marginals (largest
    spread first) and the joint grid of the first two."""

    claim_K: float
    met: Bools
    diverged: Bools
    marginals: list[Marginal]
    joint: Arr | None  # fail fraction, (bins of marginals[0], bins of marginals[1])

    @property
    def met_fraction(self) -> float:
        return float(np.mean(self.met))


def meets_claim(sw: Sweep, claim_K: float = SET2_CLAIM_K) -> Bools:
    """Variants whose max |ΔT2 − ref2| after the step is finite and below ``claim_K``."""
    dev = sw.run.metrics["dT2_max_dev_K"].astype(float)
    ok: Bools = (
        ~sw.run.metrics["diverged"].astype(bool)
        & ~sw.run.missing["dT2_max_dev_K"]
        & np.isfinite(dev)
        & (dev < claim_K)
    )
    return ok


def _bin(x: Arr, lo: float, hi: float, bins: int) -> NDArray[np.intp]:
    if hi <= lo:
        return np.zeros(x.shape, np.intp)
    return np.clip(((x - lo) / (hi - lo) * bins).astype(np.intp), 0, bins - 1)


def study(sw: Sweep, *, claim_K: float = SET2_CLAIM_K, bins: int = 8) -> Study:
    """The claim's failing fractions over the varied parameters' ranges."""
    met = meets_claim(sw, claim_K)
    fail = ~met
    margs = []
    idx = {}
    for name, r in sw.vary.items():
        b = _bin(sw.params[name], r.lo, r.hi, bins)
        idx[name] = b
        n = np.bincount(b, minlength=bins)
        f = np.bincount(b, weights=fail.astype(float), minlength=bins)
        margs.append(
            Marginal(
                name=name,
                edges=np.linspace(r.lo, r.hi, bins + 1),
                n=n.astype(np.int64),
                fail=np.divide(f, n, out=np.full(bins, np.nan), where=n > 0),
            )
        )
    margs.sort(key=lambda m: -m.spread)
    joint = None
    if len(margs) >= 2:
        a, b = idx[margs[0].name], idx[margs[1].name]
        n2 = np.zeros((bins, bins))
        f2 = np.zeros((bins, bins))
        np.add.at(n2, (a, b), 1.0)
        np.add.at(f2, (a, b), fail.astype(float))
        joint = np.divide(f2, n2, out=np.full((bins, bins), np.nan), where=n2 > 0)
    return Study(
        claim_K=claim_K,
        met=met,
        diverged=sw.run.metrics["diverged"].astype(bool),
        marginals=margs,
        joint=joint,
    )


def markdown(st: Study) -> str:
    """The study as markdown: the totals, then one row per parameter (its bins' failing
    fractions, in % from the low end of its range to the high end)."""
    n = st.met.size
    lines = [
        f"{n} variants: {st.met_fraction:.1%} meet the Set II claim (max |ΔT2 − ref2| < "
        f"{st.claim_K:g} K after the step); {np.mean(st.diverged):.1%} diverge.",
        "",
        "| parameter | range | variants failing the claim, by bin of the range, low → high (%) |",
        "|---|---|---|",
    ]
    for m in st.marginals:
        cells = " / ".join("–" if not np.isfinite(f) else f"{100 * f:.0f}" for f in m.fail)
        lines.append(f"| {m.name} | {m.edges[0]:.4g} – {m.edges[-1]:.4g} | {cells} |")
    return "\n".join(lines)


@dataclass(frozen=True)
class DesignMap:
    """A closed-loop sweep at each point of a (cmin, cmax) grid: the design is the grid
    point's, the true c spread evenly over its [cmin, cmax].  ``met`` and ``diverged``
    are fractions per point, shape (cmax, cmin); NaN where cmax <= cmin."""

    cmin: Arr
    cmax: Arr
    per_point: int
    met: Arr
    diverged: Arr
    design: tuple[float, float]


def design_grid(
    sc: Scenario, *, points: int = 7, per_point: int = 32
) -> tuple[dict[str, Arr], dict[str, Arr], Arr, Arr]:
    """The variants of a design map (``params``, per-variant ``design`` arrays) over
    cmin in [0.4, 1.1] x the scenario's and cmax in [0.9, 2] x its (the design inside,
    eq. 72's cmax = 3 cmin across it), point by point (cmax-major), ``per_point`` each."""
    if points < 2 or per_point < 1:
        raise ConfigError(
            f"--map-grid: need >= 2 points and >= 1 variant, got {points}, {per_point}"
        )
    cmin = np.linspace(0.4 * sc.design.cmin, 1.1 * sc.design.cmin, points)
    cmax = np.linspace(0.9 * sc.design.cmax, 2.0 * sc.design.cmax, points)
    if cmin[-1] >= cmax[0]:
        raise ConfigError(
            f"--map: the design range [{sc.design.cmin:g}, {sc.design.cmax:g}] "
            "is too narrow for the grid (cmin must stay below cmax)"
        )
    hi, lo = np.meshgrid(cmax, cmin, indexing="ij")
    frac = (np.arange(per_point) + 0.5) / per_point
    lo_v = np.repeat(lo.ravel(), per_point)
    hi_v = np.repeat(hi.ravel(), per_point)
    c = lo_v + (hi_v - lo_v) * np.tile(frac, lo.size)
    params = draw_variants(sc, {}, c.size)
    params["c"] = c
    return params, {"cmin": lo_v, "cmax": hi_v}, cmin, cmax


def design_map(sw: Sweep, cmin: Arr, cmax: Arr, sc: Scenario) -> DesignMap:
    """The grid's fractions from the sweep of :func:`design_grid`'s variants."""
    per = sw.n // (cmin.size * cmax.size)
    shape = (cmax.size, cmin.size, per)
    met = meets_claim(sw).reshape(shape).mean(axis=2)
    div = sw.run.metrics["diverged"].astype(float).reshape(shape).mean(axis=2)
    return DesignMap(
        cmin=cmin,
        cmax=cmax,
        per_point=per,
        met=met,
        diverged=div,
        design=(sc.design.cmin, sc.design.cmax),
    )
