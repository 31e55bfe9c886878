"""The offline closed loop for N plant variants at once (batched: one numpy step for all).

The loop of :func:`hil.analysis.simulation.simulate` (zero-order hold at ``rate_hz``,
``safe_command``, ``delay_samples``, stop at ±DIVERGENCE_LIMIT_K or when the law
fails), with :class:`plant_emulator.model.batch.BatchPlant` and
:class:`controller.law.batch.BatchSMC` in place of the scalar plant and law.  The
metrics are accumulated as it runs (:mod:`hil.analysis.accumulate`).  Each variant may
have its own heat limits, transport delay and sensor noise (:mod:`hil.analysis.noise`:
the law reads the noisy temperatures, the metrics the true ones).  :func:`unpack` turns
a sweep's parameter arrays into the law, plants and noise streams once, for this loop
and the compiled one (:mod:`hil.analysis.compiled`).  Pure: no I/O.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, TypedDict, Unpack

import numpy as np
from numpy.typing import NDArray

from controller.law.batch import BatchOutput, BatchSMC, safe_command_batch
from hil.analysis import build
from hil.analysis.accumulate import Accumulators, BatchMetrics, Bools, Timeline
from hil.analysis.metrics import DIVERGENCE_LIMIT_K, METRIC_KEYS
from hil.analysis.noise import normal_pairs, stream_keys
from hil.analysis.simulation import TRACES, check_design
from hil.analysis.variants import variant_kiln
from hil.config.schema import Scenario
from plant_emulator.model.batch import BatchPlant
from plant_emulator.model.kiln import ActuatorParams

Arr = NDArray[np.float64]


@dataclass
class BatchRun:
    """Per-variant results of one batched run.

    ``metrics[key]`` are float arrays (``diverged`` bool); ``missing[key]`` marks
    where compute_metrics would give None.  ``length`` is the number of recorded
    samples (as simulate's traces).  ``inexact`` marks variants whose metrics
    could not be accumulated exactly (stopped inside a reference ramp): the
    sweep re-runs those with the scalar loop.
    """

    metrics: dict[str, NDArray[Any]]
    missing: dict[str, Bools]
    extras: dict[str, Arr]
    feasible: Bools
    length: NDArray[np.int64]
    inexact: Bools
    traces: dict[str, Arr] | None = None  # (samples, N) when recorded

    @classmethod
    def of(
        cls,
        res: BatchMetrics,
        feasible: Bools,
        length: NDArray[np.int64],
        traces: dict[str, Arr] | None = None,
    ) -> BatchRun:
        """The run from its accumulated metrics, feasibility and lengths."""
        return cls(
            metrics=res.metrics,
            missing=res.missing,
            extras=res.extras,
            feasible=feasible,
            length=length,
            inexact=res.inexact,
            traces=traces,
        )

    def metrics_of(self, i: int) -> dict[str, float | bool | None]:
        """Variant i's metrics as the dict compute_metrics returns."""
        out: dict[str, float | bool | None] = {}
        for k in METRIC_KEYS:
            if k == "diverged":
                out[k] = bool(self.metrics[k][i])
            else:
                out[k] = None if self.missing[k][i] else float(self.metrics[k][i])
        return out


#: The traces ``run_batch(record=True)`` keeps: simulate's (:data:`TRACES`), but the
#: time and the references (the same for every variant) and lambda_max.
RECORDED = tuple(k for k in TRACES if k not in ("t", "r1", "r2", "lambda_max"))


def _recorded(
    out: BatchOutput, x1: Arr, x2: Arr, w1: Arr, w2: Arr, u1: Arr, u2: Arr
) -> tuple[tuple[str, Arr | float | None], ...]:
    """The :data:`RECORDED` traces of one sample, by name: the plant's and the command
    given, the law's from its output."""
    own = {"x1": x1, "x2": x2, "w1": w1, "w2": w2, "u1": u1, "u2": u2}
    return tuple((k, own[k] if k in own else getattr(out, k)) for k in RECORDED)


@dataclass(frozen=True)
class Variants:
    """N variants unpacked from a sweep's ``params`` once, for both loops (this
    module's and :mod:`hil.analysis.compiled`): the law over them, their plants and
    actuators, their heat limits, delays and noise, their noise streams, the timeline."""

    n: int
    law: BatchSMC
    plant: BatchPlant
    act: ActuatorParams
    p_max: tuple[Arr, Arr]
    delay: Arr
    sigma: Arr
    keys: NDArray[np.uint64]
    timeline: Timeline


class BatchOptions(TypedDict, total=False):
    """What both loops (:func:`run_batch`, :func:`hil.analysis.compiled.run_compiled`)
    take beside the scenario and ``params``, handed on to :func:`unpack`.

    ``force``: run an infeasible design (else InfeasibleDesign, as simulate);
    ``max_step``: the plant's RK4 step bound (s); ``cmin``/``cmax`` arrays: each variant
    its own design range instead of the scenario's (a study across designs: no eq. 25
    check then); ``ids``: the variants' indices in the whole sweep and ``seed`` its seed,
    on which alone a variant's sensor noise depends (default: 0..N-1).
    """

    force: bool
    max_step: float
    cmin: Arr | None
    cmax: Arr | None
    ids: NDArray[np.int64] | None
    seed: int


def unpack(
    sc: Scenario,
    params: Mapping[str, Arr],
    *,
    force: bool = False,
    max_step: float = 0.01,
    cmin: Arr | None = None,
    cmax: Arr | None = None,
    ids: NDArray[np.int64] | None = None,
    seed: int = 0,
) -> Variants:
    """The variants of ``params``, which maps every name of
    :data:`hil.analysis.variants.PARAMS` to an array of N values (the other arguments:
    :class:`BatchOptions`)."""
    if not force and cmin is None and cmax is None:
        check_design(sc)
    n_var = len(params["c"])
    law = BatchSMC(build.design(sc), cmin=cmin, cmax=cmax)
    kilns = [variant_kiln(sc, params, i) for i in range(n_var)]
    taus = list(zip(params["tau_a1"].tolist(), params["tau_a2"].tolist(), strict=True))
    act = build.actuator_params(sc)
    pmax = (np.asarray(params["p_max1"], float), np.asarray(params["p_max2"], float))
    own_pmax = bool(np.isfinite(pmax[0]).any() or np.isfinite(pmax[1]).any())
    delay = np.asarray(params["delay"], float)
    own_delay = bool(np.any(delay != act.delay))
    plant = BatchPlant(
        kilns,
        params["c"].tolist(),
        taus,
        act,
        sc.initial.dT1,
        sc.initial.dT2,
        max_step=max_step,
        p_max=pmax if own_pmax else None,
        delay=delay if own_delay else None,
    )
    return Variants(
        n=n_var,
        law=law,
        plant=plant,
        act=act,
        p_max=pmax,
        delay=delay,
        sigma=np.asarray(params["noise"], float),
        keys=stream_keys(seed, np.arange(n_var) if ids is None else ids),
        timeline=Timeline.of(sc),
    )


def run_batch(
    sc: Scenario,
    params: Mapping[str, Arr],
    *,
    record: bool = False,
    progress: Callable[[int, int], None] | None = None,
    **options: Unpack[BatchOptions],
) -> BatchRun:
    """The closed loop of :func:`hil.analysis.simulation.simulate` for every variant at once
    (``options``: :class:`BatchOptions`); with ``record``, the traces of every sample;
    ``progress(i, n)`` every two hundredth of the run."""
    v = unpack(sc, params, **options)
    n_var, bsmc, plant, sigma, tl = v.n, v.law, v.plant, v.sigma, v.timeline
    keys = v.keys if bool(np.any(sigma != 0.0)) else None
    n, T = tl.n, tl.T
    limit = sc.design.command_limit_W

    pending: deque[tuple[Arr, Arr]] = deque()
    for _ in range(sc.delay_samples):
        pending.append((plant.w1, plant.w2))

    acc = Accumulators(n_var, tl)
    alive = np.ones(n_var, bool)
    stopped = np.zeros(n_var, bool)
    length = np.full(n_var, n + 1, np.int64)
    feasible = np.ones(n_var, bool)
    rec: dict[str, list[Arr]] = {}
    tick = max(1, n // 200)
    with np.errstate(all="ignore"):
        for i in range(n + 1):
            t = tl.t[i]
            (r1, r1d), (r2, r2d) = tl.ref[i]
            x1, x2, w1, w2 = plant.x1, plant.x2, plant.w1, plant.w2
            if keys is not None:
                n1, n2 = normal_pairs(keys, i)
                out = bsmc.step(x1 + sigma * n1, x2 + sigma * n2, r1, r2, r1d, r2d, full=record)
            else:
                out = bsmc.step(x1, x2, r1, r2, r1d, r2d, full=record)
            if out.fail.any():
                dead = alive & out.fail  # stops before recording sample i
                if dead.any():
                    acc.freeze(dead)
                    length[dead] = i
                    alive &= ~dead
                    stopped |= dead
            feasible &= out.feasible | ~alive
            u1, u2 = safe_command_batch(out.u1, out.u2, limit)
            fin = acc.sample(i, x1, x2, w1, w2, r1, r2, out.k1, out.k2, u1, u2, alive)
            if record:
                for key, val in _recorded(out, x1, x2, w1, w2, u1, u2):
                    assert val is not None  # full=True computes every field
                    rec.setdefault(key, []).append(np.broadcast_to(val, (n_var,)).copy())
            bad = alive & (
                ~fin | (np.abs(x1) > DIVERGENCE_LIMIT_K) | (np.abs(x2) > DIVERGENCE_LIMIT_K)
            )
            if bad.any():  # stops after recording sample i
                acc.freeze(bad)
                length[bad] = i + 1
                alive &= ~bad
                stopped |= bad
            if progress is not None and i % tick == 0:
                progress(i, n)
            if i == n or not alive.any():
                break
            if sc.delay_samples:
                pending.append((u1, u2))
                u1, u2 = pending.popleft()
            plant.step(T, u1, u2, t=t)
        if progress is not None:
            progress(n, n)

    res = acc.result(stopped, length)  # the rest ran to the end: length n + 1
    traces = None
    if record:
        traces = {k: np.stack(a) for k, a in rec.items()}
        traces["t"] = tl.tt[: next(iter(traces.values())).shape[0]]
    return BatchRun.of(res, feasible, length, traces)
