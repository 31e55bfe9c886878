"""The metrics of :func:`hil.analysis.metrics.compute_metrics`, accumulated sample by sample
for N variants at once, so a batched run keeps no N×steps traces.

:class:`Timeline` is what every variant shares: the control instants, the references
and the reference step the time metrics are measured against.  :class:`Accumulators`
takes one sample of all N variants at a time (:meth:`Accumulators.sample`), freezes a
variant's running values when it stops (:meth:`Accumulators.freeze`), and turns them
into the per-variant metrics at the end (:meth:`Accumulators.result`) with the
definitions of compute_metrics and :func:`hil.analysis.metrics.divergence`.  Pure.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.analysis import build
from hil.analysis.metrics import (
    DIVERGENCE_LIMIT_K,
    DIVERGENCE_MIN_ERROR_K,
    METRIC_KEYS,
    Step,
    find_step,
)
from hil.config.schema import Scenario

Arr = NDArray[np.float64]
Bools = NDArray[np.bool_]
#: (value, rate) of both references at one instant.
RefSample = tuple[tuple[float, float], tuple[float, float]]

#: Per-variant quantities beyond METRIC_KEYS (gains and control effort over the run).
EXTRA_KEYS = ("k1_mean", "k2_mean", "k2_max", "u_tv_MW", "e1_late_pp_K", "e2_late_pp_K")
#: The late window of the ``e*_late_pp_K`` extras (peak-to-peak of ΔT - ref: limit cycles).
LATE_FRACTION = 0.25


@dataclass(frozen=True)
class Timeline:
    """The control instants of a run and the references at each, shared by all variants.

    ``n`` steps after t = 0 (n + 1 samples, as simulate records them); ``step`` is the
    ΔT1 reference step and ``i_after`` the first sample at or after it (0 without one).
    """

    n: int
    T: float
    t: list[float]
    ref: list[RefSample]
    tt: Arr
    q1: Arr
    q2: Arr
    step: Step | None
    i_after: int

    @classmethod
    def of(cls, sc: Scenario) -> Timeline:
        refs = build.References.of(sc)
        T = 1.0 / sc.design.rate_hz
        n = round(sc.duration_s * sc.design.rate_hz)
        tgrid = [i * T for i in range(n + 1)]
        ref = [(refs.at(0, t), refs.at(1, t)) for t in tgrid]
        q1 = np.array([r[0][0] for r in ref])
        q2 = np.array([r[1][0] for r in ref])
        step = find_step(tgrid, q1)
        tt = np.asarray(tgrid)
        i_after = int(np.flatnonzero(tt >= step.t)[0]) if step is not None else 0
        return cls(n=n, T=T, t=tgrid, ref=ref, tt=tt, q1=q1, q2=q2, step=step, i_after=i_after)


@dataclass(frozen=True)
class BatchMetrics:
    """Per-variant results: ``metrics[key]`` float arrays (``diverged`` bool),
    ``missing[key]`` where compute_metrics gives None, ``inexact`` where the metrics could
    not be accumulated exactly (stopped inside a reference ramp)."""

    metrics: dict[str, NDArray[Any]]
    missing: dict[str, Bools]
    extras: dict[str, Arr]
    inexact: Bools


class Accumulators:
    """Running accumulators; frozen per variant when it stops (no per-step masking)."""

    def __init__(self, n: int, tl: Timeline) -> None:
        nan, ninf = np.full(n, np.nan), np.full(n, -np.inf)
        self.n_var = n
        self.tl = tl
        self.i_late = int(np.ceil((1.0 - LATE_FRACTION) * tl.n))
        self.u_prev: tuple[Arr, Arr] | None = None
        self.v: dict[str, NDArray[Any]] = {
            "t10": nan.copy(),
            "t90": nan.copy(),
            "f10": np.zeros(n, bool),
            "f90": np.zeros(n, bool),
            "z10": nan.copy(),
            "z90": nan.copy(),
            "ovs": ninf.copy(),
            "last_out": np.full(n, -1, np.int64),
            "dev_before": ninf.copy(),
            "dev_after": ninf.copy(),
            "nonfinite": np.zeros(n, bool),
            "peak1": nan.copy(),
            "peak2": nan.copy(),
            "x1": nan.copy(),
            "x2": nan.copy(),
            "w1": nan.copy(),
            "w2": nan.copy(),
            "ksum1": np.zeros(n),
            "ksum2": np.zeros(n),
            "kmax2": ninf.copy(),
            "tv": np.zeros(n),
            "emax1": ninf.copy(),
            "emin1": -ninf,
            "emax2": ninf.copy(),
            "emin2": -ninf,
        }
        self.frozen = {k: a.copy() for k, a in self.v.items()}
        step = tl.step
        self.sign = 1.0 if step is not None and step.size > 0 else -1.0
        self.band = 0.02 * abs(step.size) if step is not None else 0.0
        # the 10 % and 90 % levels of the rise time: (level, found, time, last z)
        self.levels = (
            ()
            if step is None
            else (
                (step.before + 0.1 * step.size, "f10", "t10", "z10"),
                (step.before + 0.9 * step.size, "f90", "t90", "z90"),
            )
        )

    def freeze(self, mask: Bools) -> None:
        """Keep the values of the variants in ``mask`` as they are now (they stopped)."""
        for k, a in self.v.items():
            self.frozen[k][mask] = a[mask]

    def sample(
        self,
        i: int,
        x1: Arr,
        x2: Arr,
        w1: Arr,
        w2: Arr,
        r1: float,
        r2: float,
        k1: Arr,
        k2: Arr,
        u1: Arr,
        u2: Arr,
        alive: Bools,
    ) -> Bools:
        """Take sample i of every variant (states, references, gains, commands); returns
        where both temperatures are finite."""
        v, tl = self.v, self.tl
        step, tgrid = tl.step, tl.t
        t = tgrid[i]
        if i < tl.i_after:
            np.fmax(v["dev_before"], np.abs(x2 - r2), out=v["dev_before"])
        elif step is not None:
            sign = self.sign
            pend = ~(v["f10"] & v["f90"]) & alive
            if pend.any():
                for lev, fk, tk, zk in self.levels:
                    z = sign * (x1 - lev)
                    hit = (z >= 0) & ~v[fk]
                    if hit.any():
                        tc: Arr | float
                        if i == tl.i_after:
                            tc = t
                        else:
                            z0 = v[zk]
                            frac = np.where(z == z0, 0.0, -z0 / (z - z0))
                            tc = tgrid[i - 1] + frac * (t - tgrid[i - 1])
                        v[tk] = np.where(hit, tc, v[tk])
                        v[fk] |= hit
                    v[zk] = z
            np.maximum(v["ovs"], sign * (x1 - step.after), out=v["ovs"])
            v["last_out"][np.abs(x1 - r1) > self.band] = i
            np.maximum(v["dev_after"], np.abs(x2 - r2), out=v["dev_after"])
        else:
            np.fmax(v["dev_after"], np.abs(x2 - r2), out=v["dev_after"])
        fin: Bools = np.isfinite(x1) & np.isfinite(x2)
        v["nonfinite"] |= ~fin
        np.fmax(v["peak1"], w1, out=v["peak1"])
        np.fmax(v["peak2"], w2, out=v["peak2"])
        v["x1"], v["x2"], v["w1"], v["w2"] = x1, x2, w1, w2
        v["ksum1"] += k1
        v["ksum2"] += k2
        np.maximum(v["kmax2"], k2, out=v["kmax2"])
        if self.u_prev is not None:
            v["tv"] += np.abs(u1 - self.u_prev[0]) + np.abs(u2 - self.u_prev[1])
        self.u_prev = (u1, u2)
        if i >= self.i_late:
            e1, e2 = x1 - r1, x2 - r2
            np.maximum(v["emax1"], e1, out=v["emax1"])
            np.minimum(v["emin1"], e1, out=v["emin1"])
            np.maximum(v["emax2"], e2, out=v["emax2"])
            np.minimum(v["emin2"], e2, out=v["emin2"])
        return fin

    def result(self, stopped: Bools, length: NDArray[np.int64]) -> BatchMetrics:
        """The metrics of every variant; ``length`` samples were recorded of each (the
        ``stopped`` ones ended early, their values frozen then)."""
        f = {k: np.where(stopped, self.frozen[k], a) for k, a in self.v.items()}
        return finish(self.tl, f, length)


#: The accumulators' names, as :class:`Accumulators` keeps them and :func:`finish` reads.
ACC_KEYS = (
    "t10",
    "t90",
    "f10",
    "f90",
    "z10",
    "z90",
    "ovs",
    "last_out",
    "dev_before",
    "dev_after",
    "nonfinite",
    "peak1",
    "peak2",
    "x1",
    "x2",
    "w1",
    "w2",
    "ksum1",
    "ksum2",
    "kmax2",
    "tv",
    "emax1",
    "emin1",
    "emax2",
    "emin2",
)


def finish(tl: Timeline, f: dict[str, NDArray[Any]], length: NDArray[np.int64]) -> BatchMetrics:
    """The metrics of every variant from its final accumulators ``f`` (:data:`ACC_KEYS`,
    as :class:`Accumulators` or the compiled loop leave them); ``length`` samples were
    recorded of each."""
    tt, q1, q2, step = tl.tt, tl.q1, tl.q2, tl.step
    n_var = int(length.shape[0])
    lens = length
    idx = np.maximum(lens - 1, 0)
    empty = lens == 0
    # divergence(): per channel nonfinite / beyond the limit (those stopped the loop),
    # or a final error larger than the largest reference move
    pt1 = np.maximum.accumulate(q1) - np.minimum.accumulate(q1)
    pt2 = np.maximum.accumulate(q2) - np.minimum.accumulate(q2)
    err1 = np.abs(f["x1"] - q1[idx])
    err2 = np.abs(f["x2"] - q2[idx])
    beyond = (
        f["nonfinite"]
        | (np.abs(f["x1"]) > DIVERGENCE_LIMIT_K)
        | (np.abs(f["x2"]) > DIVERGENCE_LIMIT_K)
    )
    diverged = (
        beyond
        | (err1 > np.maximum(DIVERGENCE_MIN_ERROR_K, pt1[idx]))
        | (err2 > np.maximum(DIVERGENCE_MIN_ERROR_K, pt2[idx]))
        | empty
    )

    # the step each variant's (possibly truncated) reference trace shows
    nostep = np.zeros(n_var, bool) if step is not None else np.ones(n_var, bool)
    inexact = np.zeros(n_var, bool)
    if step is not None:
        for ln in np.unique(lens[lens < tt.size]):
            s_l = find_step(tt[:ln], q1[:ln]) if ln > 0 else None
            sel = lens == ln
            if s_l is None:
                nostep[sel] = True
            elif s_l != step:
                inexact[sel] = True
    finite = ~f["nonfinite"]
    timed = finite & ~nostep & ~empty
    m: dict[str, NDArray[Any]] = {}
    miss: dict[str, Bools] = {}
    rise = f["t90"] - f["t10"]
    m["dT1_rise_time_s"] = rise
    miss["dT1_rise_time_s"] = ~timed | ~f["f10"] | ~f["f90"]
    m["dT1_overshoot_K"] = np.maximum(0.0, f["ovs"])
    miss["dT1_overshoot_K"] = ~timed
    lo = f["last_out"]
    t0 = step.t if step is not None else 0.0
    settle = np.where(lo < 0, 0.0, tt[np.minimum(lo + 1, tt.size - 1)] - t0)
    m["dT1_settling_time_s"] = settle
    miss["dT1_settling_time_s"] = ~timed | ((lo >= 0) & (lo == lens - 1))
    dev = np.where(nostep, np.fmax(f["dev_before"], f["dev_after"]), f["dev_after"])
    m["dT2_max_dev_K"] = np.where(finite, dev, np.inf)
    m["dT1_final_error_K"] = err1
    m["dT2_final_error_K"] = err2
    m["Tf1_peak_W"] = f["peak1"]
    m["Tf2_peak_W"] = f["peak2"]
    m["Tf1_final_W"] = f["w1"]
    m["Tf2_final_W"] = f["w2"]
    m["diverged"] = diverged
    for k in METRIC_KEYS:
        miss.setdefault(k, np.zeros(n_var, bool))
        if k != "diverged":
            miss[k] = miss[k] | empty
    cnt = np.maximum(lens, 1)
    extras = {
        "k1_mean": f["ksum1"] / cnt,
        "k2_mean": f["ksum2"] / cnt,
        "k2_max": f["kmax2"],
        "u_tv_MW": f["tv"] / 1e6,
        # NaN when the variant stopped before the late window
        "e1_late_pp_K": np.where(np.isfinite(f["emax1"]), f["emax1"] - f["emin1"], np.nan),
        "e2_late_pp_K": np.where(np.isfinite(f["emax2"]), f["emax2"] - f["emin2"], np.nan),
    }
    return BatchMetrics(metrics=m, missing=miss, extras=extras, inexact=inexact)
