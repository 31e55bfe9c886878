"""Monte-Carlo sweeps of the offline closed loop over plant variants, and their summary.

N true plants (:mod:`hil.analysis.variants`) are driven by the scenario's one design in
batched runs of blocks of variants (:func:`run_block`: the numpy loop of
:func:`hil.analysis.batch.run_batch` or the compiled one of
:mod:`hil.analysis.compiled`); a variant the batch cannot account exactly is re-run
with the scalar loop.  Every variant's result depends on its parameters, its index
and the seed only, so any split into blocks (one process, or tasks on a cluster:
:mod:`hil.studies.distributed`) gives the same sweep.  :func:`summary` is the ``--json``
contract of ``hil sweep``: the distribution of every metric, the diverged fraction and
the worst variants.  Pure: no I/O (the CLI is :mod:`hil.cli.sweep`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.analysis.accumulate import EXTRA_KEYS, Bools
from hil.analysis.batch import BatchRun, run_batch
from hil.analysis.metrics import METRIC_KEYS
from hil.analysis.simulation import check_design, simulate
from hil.analysis.variants import (
    PARAMS,
    VaryRange,
    default_specs,
    draw_variants,
    nominal,
    parse_vary,
    structure_warnings,
    variant_plant,
)
from hil.config.schema import Scenario
from hil.errors import ConfigError

Arr = NDArray[np.float64]
#: One variant as a flat row (parameters, metrics, extras): a line of sweep.csv.
Row = dict[str, float | bool | None]
#: The engines of the batched loop (``--engine``).
ENGINES = ("numpy", "compiled")
#: Variants per block of a local sweep: bounds the numpy path's working set (a few
#: hundred temporaries of this length) whatever N is.
BLOCK = 10_000
#: The metrics ``--by`` may rank the worst variants by.
RANKABLE = tuple(k for k in (*METRIC_KEYS, *EXTRA_KEYS) if k != "diverged")


@dataclass
class Sweep:
    """A sweep: the variants' parameters and their per-variant results."""

    scenario: str
    bound: str
    params: dict[str, Arr]
    run: BatchRun
    vary: dict[str, VaryRange] = field(default_factory=dict)
    rerun: list[int] = field(default_factory=list)  # variants redone with the scalar loop
    inexact_kept: int = 0  # noisy variants stopped inside a ramp: batched metrics kept

    @property
    def n(self) -> int:
        return len(self.params["c"])

    @property
    def diverged_fraction(self) -> float:
        return float(np.mean(self.run.metrics["diverged"]))

    def row(self, i: int) -> Row:
        """Variant i: parameters, metrics, extras."""
        out: Row = {"variant": i}
        out.update({k: float(self.params[k][i]) for k in PARAMS})
        out.update(self.run.metrics_of(i))
        out.update({k: float(self.run.extras[k][i]) for k in EXTRA_KEYS})
        out["feasible"] = bool(self.run.feasible[i])
        return out


def check_engine(engine: str) -> None:
    """Raise ConfigError unless ``engine`` is one of :data:`ENGINES`."""
    if engine not in ENGINES:
        raise ConfigError(f"--engine: unknown engine '{engine}' (known: {', '.join(ENGINES)})")


def run_block(
    sc: Scenario,
    params: Mapping[str, Arr],
    *,
    start: int = 0,
    seed: int = 0,
    engine: str = "numpy",
    force: bool = False,
    progress: Callable[[int, int], None] | None = None,
    design: Mapping[str, Arr] | None = None,
) -> BatchRun:
    """The batched loop over one block of variants, the first being variant ``start`` of
    the sweep (its index keys the sensor noise).  ``design`` (``cmin``, ``cmax``
    arrays) gives each variant its own design range.  What a cluster task runs."""
    check_engine(engine)
    params = {k: np.asarray(params[k], dtype=float) for k in PARAMS}
    ids = np.arange(start, start + len(params["c"]), dtype=np.int64)
    cmin = None if design is None else np.asarray(design["cmin"], float)
    cmax = None if design is None else np.asarray(design["cmax"], float)
    kw: dict[str, Any] = dict(force=force, progress=progress, ids=ids, seed=seed)
    if engine == "compiled":
        from hil.analysis.compiled import run_compiled

        return run_compiled(sc, params, cmin=cmin, cmax=cmax, **kw)
    return run_batch(sc, params, cmin=cmin, cmax=cmax, **kw)


def concat_runs(runs: list[BatchRun]) -> BatchRun:
    """The blocks' results, in order, as one run (no traces)."""
    if len(runs) == 1:
        return runs[0]

    def cat(get: Callable[[BatchRun], dict[str, NDArray[Any]]]) -> dict[str, NDArray[Any]]:
        return {k: np.concatenate([get(r)[k] for r in runs]) for k in get(runs[0])}

    return BatchRun(
        metrics=cat(lambda r: r.metrics),
        missing=cat(lambda r: r.missing),
        extras=cat(lambda r: r.extras),
        feasible=np.concatenate([r.feasible for r in runs]),
        length=np.concatenate([r.length for r in runs]),
        inexact=np.concatenate([r.inexact for r in runs]),
    )


def blocks(n: int, size: int) -> list[tuple[int, int]]:
    """[start, stop) of consecutive blocks of at most ``size`` variants."""
    if size < 1:
        raise ConfigError(f"--block: need at least 1 variant per block, got {size}")
    return [(a, min(n, a + size)) for a in range(0, n, size)]


def finish_sweep(
    sc: Scenario,
    params: Mapping[str, Arr],
    run: BatchRun,
    *,
    vary: Mapping[str, VaryRange] | None = None,
    own_design: bool = False,
) -> Sweep:
    """The sweep of ``run``: the variants it could not account exactly re-run with the
    scalar loop (not those with sensor noise, nor with their own design: the scalar
    loop has neither; their batched metrics stay and ``inexact_kept`` counts them)."""
    params = {k: np.asarray(params[k], dtype=float) for k in PARAMS}
    noisy = (params["noise"] != 0.0) | own_design
    redo = [int(i) for i in np.flatnonzero(run.inexact & ~noisy)]
    for i in redo:
        res = simulate(sc, force=True, true_plant=variant_plant(sc, params, i))
        for k in METRIC_KEYS:
            val = res.metrics[k]
            run.missing[k][i] = val is None
            run.metrics[k][i] = np.nan if val is None else val
    return Sweep(
        scenario=sc.name,
        bound=sc.design.bound,
        params=params,
        run=run,
        vary=dict(vary or {}),
        rerun=redo,
        inexact_kept=int(np.sum(run.inexact & noisy)),
    )


def _block_progress(
    progress: Callable[[int, int], None], a: int, b: int, n: int
) -> Callable[[int, int], None]:
    """The progress of block [a, b) as progress over all n variants."""

    def tick(done: int, total: int) -> None:
        progress(a + round((b - a) * done / max(total, 1)), n)

    return tick


def run_sweep(
    sc: Scenario,
    params: Mapping[str, Arr],
    *,
    force: bool = False,
    vary: Mapping[str, VaryRange] | None = None,
    progress: Callable[[int, int], None] | None = None,
    engine: str = "numpy",
    seed: int = 0,
    block: int = BLOCK,
    design: Mapping[str, Arr] | None = None,
) -> Sweep:
    """The sweep in this process, in blocks of ``block`` variants, with scalar re-runs
    where the batch cannot be exact.  ``design`` (``cmin``, ``cmax`` arrays): each
    variant its own design range (no eq. 25 check then)."""
    check_engine(engine)
    params = {k: np.asarray(params[k], dtype=float) for k in PARAMS}
    n = len(params["c"])
    if not force and design is None:
        check_design(sc)
    runs = []
    for a, b in blocks(n, block):
        sub = {k: v[a:b] for k, v in params.items()}
        tick = None if progress is None else _block_progress(progress, a, b, n)
        own = None if design is None else {k: np.asarray(v, float)[a:b] for k, v in design.items()}
        runs.append(
            run_block(
                sc, sub, start=a, seed=seed, engine=engine, force=True, progress=tick, design=own
            )
        )
    return finish_sweep(sc, params, concat_runs(runs), vary=vary, own_design=design is not None)


@dataclass(frozen=True)
class Plan:
    """The variants a sweep will run, drawn before it runs; ``warnings`` say which
    assumption of the design they break."""

    vary: dict[str, VaryRange]
    params: dict[str, Arr]
    warnings: list[str]


def plan(
    sc: Scenario,
    specs: list[str] | None,
    samples: int,
    *,
    seed: int = 0,
    grid: bool = False,
    sample: str = "uniform",
) -> Plan:
    """``samples`` variants drawn over the ``--vary`` items ``specs`` (see
    :func:`hil.analysis.variants.default_specs`) by ``sample`` (uniform, lhs, sobol)."""
    vary = parse_vary(default_specs(sc, specs), nominal(sc))
    return Plan(
        vary=vary,
        params=draw_variants(sc, vary, samples, seed=seed, grid=grid, sample=sample),
        warnings=structure_warnings(sc, vary),
    )


def distribution(
    values: NDArray[Any], missing: Bools | None = None
) -> dict[str, float | int | None]:
    """min/p5/median/p95/max over the finite values; counts of missing and non-finite."""
    a = np.asarray(values, dtype=float)
    miss = np.zeros(a.shape, bool) if missing is None else np.asarray(missing)
    ok = ~miss & np.isfinite(a)
    sel = a[ok]
    out: dict[str, float | int | None] = {
        "n": int(sel.size),
        "missing": int(miss.sum()),
        "nonfinite": int((~miss & ~np.isfinite(a)).sum()),
    }
    if sel.size:
        p = np.percentile(sel, [5, 50, 95])
        out.update(
            min=float(sel.min()),
            p5=float(p[0]),
            median=float(p[1]),
            p95=float(p[2]),
            max=float(sel.max()),
        )
    else:
        out.update(min=None, p5=None, median=None, p95=None, max=None)
    return out


def check_options(samples: int, by: str, count: int) -> None:
    """Raise ConfigError unless ``samples`` variants can be drawn and the worst ``count``
    of them ranked by ``by`` (before a sweep runs, so a bad option fails at once)."""
    if samples < 1:
        raise ConfigError(f"--samples: need at least 1, got {samples}")
    if count < 0:
        raise ConfigError(f"--worst: need >= 0, got {count}")
    if by not in RANKABLE:
        raise ConfigError(f"--by: unknown metric '{by}' (known: {', '.join(RANKABLE)})")


def worst(sw: Sweep, *, by: str = "dT2_max_dev_K", count: int = 5) -> list[Row]:
    """The ``count`` worst variants: diverged first, then the largest ``by``."""
    vals = (sw.run.extras[by] if by in sw.run.extras else sw.run.metrics[by]).astype(float)
    vals = np.where(sw.run.missing.get(by, np.zeros(sw.n, bool)) | np.isnan(vals), np.inf, vals)
    order = np.lexsort((-vals, ~sw.run.metrics["diverged"]))
    return [sw.row(int(i)) for i in order[:count]]


def summary(sw: Sweep, *, by: str = "dT2_max_dev_K", count: int = 5) -> dict[str, Any]:
    """The sweep as one JSON-able object (the ``--json`` contract of ``hil sweep``)."""
    check_options(sw.n, by, count)
    m = sw.run
    dist = {k: distribution(m.metrics[k], m.missing[k]) for k in METRIC_KEYS if k != "diverged"}
    dist.update({k: distribution(m.extras[k]) for k in EXTRA_KEYS})
    return {
        "scenario": sw.scenario,
        "samples": sw.n,
        "bound": sw.bound,
        "vary": {k: {"lo": r.lo, "hi": r.hi, "spec": r.spec} for k, r in sw.vary.items()},
        "diverged_fraction": sw.diverged_fraction,
        "diverged": int(np.sum(m.metrics["diverged"])),
        "feasible_fraction": float(np.mean(m.feasible)),
        "metrics": dist,
        "worst_by": by,
        "worst": worst(sw, by=by, count=count),
        "scalar_reruns": len(sw.rerun),
        "inexact_kept": sw.inexact_kept,
    }
