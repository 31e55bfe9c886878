"""The batched closed loop compiled with numba: ``hil sweep --engine compiled``.

The loop of :func:`hil.analysis.batch.run_batch` (the law of
:class:`controller.law.batch.BatchSMC`, ``safe_command``, the bus delay, the plant of
:class:`plant_emulator.model.batch.BatchPlant` with its RK4, lags, heat limits and
transport-delay FIFO, the sensor noise of :mod:`hil.analysis.noise` and the
accumulators of :mod:`hil.analysis.accumulate`) written once as scalar code and
compiled: a few hundred variants in lock step (:data:`LANES`), each stage one loop
over them that LLVM vectorises, their state in small arrays that stay in the cache,
instead of one numpy temporary per operation for all N.  The floating-point
operations are the numpy path's, in its order, so the results are the same to
rounding (the tests assert 1e-12 relative, and see them bit for bit equal).
:func:`hil.analysis.accumulate.finish` turns the final accumulators into the
metrics, as for the numpy path.

numba is imported on the first call only (``pip install 'kiln-hil[compiled]'``); the
compiled code is cached on disk (``cache=True``), so only the first run on a machine
pays the JIT.  Pure: no I/O of its own.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any, Unpack

import numpy as np
from numpy.typing import NDArray

from hil.analysis.accumulate import ACC_KEYS, finish
from hil.analysis.batch import BatchOptions, BatchRun, Variants, unpack
from hil.analysis.metrics import DIVERGENCE_LIMIT_K
from hil.analysis.noise import (
    GOLDEN,
    LOW16,
    M1,
    M2,
    S27,
    S30,
    S31,
    S32,
    S48,
    TABLE,
)
from hil.config.schema import Scenario
from hil.errors import ConfigError

Arr = NDArray[np.float64]
#: Variants run in lock step by one call of the compiled loop (its lanes: a few hundred
#: keep every lane array in the L1/L2 cache).
LANES = 256

_COMPILED: Any = None


def _lanes(
    tg: Arr,
    ref: Arr,
    tl_i: NDArray[np.int64],
    tl_f: Arr,
    law_v: Arr,
    law_f: Arr,
    law_i: NDArray[np.int64],
    pl_v: Arr,
    pl_f: Arr,
    keys: NDArray[np.uint64],
    table: Arr,
    j0: int,
    j1: int,
    acc: Arr,
    length: NDArray[np.int64],
    stopped: NDArray[np.bool_],
    feasible: NDArray[np.bool_],
) -> None:
    """Variants j0..j1-1 of the loop, in lock step: each stage one loop over the lanes
    (which LLVM vectorises), the lanes' state in small arrays.  Outputs are written
    into ``acc`` (ACC_KEYS rows), ``length``, ``stopped`` and ``feasible``.

    The arguments are packed by :func:`_pack`: ``tl_*`` the timeline, ``law_*`` the
    design (``law_v`` per variant), ``pl_*`` the plants (``pl_v`` per variant).  A lane
    that stops has its accumulators written out then and is computed on, unused, as
    the numpy path computes its stopped variants.
    """
    nan, inf = math.nan, math.inf
    n, i_after, has_step, i_late, nbus, nring, nsub = (
        tl_i[0],
        tl_i[1],
        tl_i[2],
        tl_i[3],
        tl_i[4],
        tl_i[5],
        tl_i[6],
    )
    sign, band, lev10, lev90, after, limit, h, hh, h6 = (
        tl_f[0],
        tl_f[1],
        tl_f[2],
        tl_f[3],
        tl_f[4],
        tl_f[5],
        tl_f[6],
        tl_f[7],
        tl_f[8],
    )
    structured, scalar_design, feasible0, eps0 = (
        law_i[0] != 0,
        law_i[1] != 0,
        law_i[2] != 0,
        law_i[3] != 0,
    )
    sg_on, ep_on, has_ovr = law_i[4], law_i[5], law_i[6] != 0
    Tamb, negA, Bk, Ck, eta1, eta2, phi1, phi2 = (
        law_f[0],
        law_f[1],
        law_f[2],
        law_f[3],
        law_f[4],
        law_f[5],
        law_f[6],
        law_f[7],
    )
    sg_lo, sg_hi, sg_elo, sg_ehi, ep_lo, ep_hi, ep_elo, ep_ehi, ovr = (
        law_f[8],
        law_f[9],
        law_f[10],
        law_f[11],
        law_f[12],
        law_f[13],
        law_f[14],
        law_f[15],
        law_f[16],
    )
    pmin1, pmin2 = pl_f[0], pl_f[1]
    nb = j1 - j0
    a1c, a2c, a1c2, a2c2, rel = (
        law_v[0, j0:j1],
        law_v[1, j0:j1],
        law_v[2, j0:j1],
        law_v[3, j0:j1],
        law_v[4, j0:j1],
    )
    pT, P1, P2, Q1, Q2 = (
        pl_v[0, j0:j1],
        pl_v[1, j0:j1],
        pl_v[2, j0:j1],
        pl_v[3, j0:j1],
        pl_v[4, j0:j1],
    )
    AC1, AC2_, AC21, AC22 = pl_v[5, j0:j1], pl_v[6, j0:j1], pl_v[7, j0:j1], pl_v[8, j0:j1]
    IT1, IT2 = pl_v[9, j0:j1], pl_v[10, j0:j1]
    pmax1, pmax2, dly, sig = pl_v[13, j0:j1], pl_v[14, j0:j1], pl_v[15, j0:j1], pl_v[16, j0:j1]
    key = keys[j0:j1]
    noisy = False
    delayed = False
    for q in range(nb):
        noisy = noisy or sig[q] != 0.0
        delayed = delayed or dly[q] > 0.0
    x1 = np.full(nb, pl_f[2])
    x2 = np.full(nb, pl_f[3])
    w1 = pl_v[11, j0:j1].copy()
    w2 = pl_v[12, j0:j1].copy()
    y1 = np.empty(nb)
    y2 = np.empty(nb)
    u1 = np.empty(nb)
    u2 = np.empty(nb)
    k1 = np.empty(nb)
    k2 = np.empty(nb)
    fail = np.zeros(nb, np.bool_)
    fz = np.zeros(nb, np.bool_)
    feas = np.ones(nb, np.bool_)
    alive = np.ones(nb, np.bool_)
    # the accumulators, ACC_KEYS order
    A = np.empty((25, nb))
    for q in range(nb):
        A[0, q] = nan
        A[1, q] = nan
        A[2, q] = 0.0
        A[3, q] = 0.0
        A[4, q] = nan
        A[5, q] = nan
        A[6, q] = -inf
        A[7, q] = -1.0
        A[8, q] = -inf
        A[9, q] = -inf
        A[10, q] = 0.0
        for r in range(11, 17):
            A[r, q] = nan
        A[17, q] = 0.0
        A[18, q] = 0.0
        A[19, q] = -inf
        A[20, q] = 0.0
        A[21, q] = -inf
        A[22, q] = inf
        A[23, q] = -inf
        A[24, q] = inf
    t10, t90, f10, f90, z10, z90, ovs, lout = A[0], A[1], A[2], A[3], A[4], A[5], A[6], A[7]
    devb, deva, nonf, pk1, pk2, lx1, lx2, lw1, lw2 = (
        A[8],
        A[9],
        A[10],
        A[11],
        A[12],
        A[13],
        A[14],
        A[15],
        A[16],
    )
    ks1, ks2, km2, tv, emax1, emin1, emax2, emin2 = (
        A[17],
        A[18],
        A[19],
        A[20],
        A[21],
        A[22],
        A[23],
        A[24],
    )
    up1 = np.zeros(nb)
    up2 = np.zeros(nb)
    busq = np.empty((2, max(nbus, 1), nb))
    for b in range(nbus):
        for q in range(nb):
            busq[0, b, q] = w1[q]
            busq[1, b, q] = w2[q]
    due = np.empty((nring, nb))
    uq = np.empty((2, nring, nb))
    head = np.zeros(nb, np.int64)
    cur1 = w1.copy()
    cur2 = w2.copy()
    v1 = np.empty(nb)
    v2 = np.empty(nb)
    count = 0
    left = nb
    for i in range(n + 1):
        t = tg[i]
        q1, q1d, q2, q2d = ref[0, i], ref[1, i], ref[2, i], ref[3, i]
        # ---- the sensors: x + sigma * N(0, 1), counter-based (hil.analysis.noise)
        if noisy:
            ci = np.uint64(i) * M2 + GOLDEN
            for q in range(nb):
                hk = key[q] ^ ci
                hk = (hk ^ (hk >> S30)) * M1
                hk = (hk ^ (hk >> S27)) * M2
                hk = hk ^ (hk >> S31)
                y1[q] = x1[q] + sig[q] * table[np.intp(hk >> S48)]
                y2[q] = x2[q] + sig[q] * table[np.intp((hk >> S32) & LOW16)]
        else:
            for q in range(nb):
                y1[q] = x1[q]
                y2[q] = x2[q]
        # ---- the law (BatchSMC._step, full=False) and safe_command; every branch is
        # computed and selected (no jumps: the loop vectorises)
        nfail = 0
        for q in range(nb):
            ya, yb, r_ = y1[q], y2[q], rel[q]
            tx1, tx2 = Tamb + ya, Tamb + yb
            f1 = tx1 / a1c[q] * (negA * ya + Ck * yb)
            f2 = tx2 / a2c[q] * (Ck * ya - Bk * yb)
            b11 = tx1 / a1c2[q]
            b21 = tx2 / a2c2[q]
            b22 = 2.0 * b21
            F1, F2 = r_ * abs(f1), r_ * abs(f2)
            d21g = r_ * b21 / b11 + r_ * b22 * b21 / (b11 * b22)
            d21 = 0.0 if structured else d21g
            g1, g2 = abs(q1d - f1), abs(q2d - f2)
            hh1 = eta1 + F1 + r_ * g1 + 0.0 * g2
            hh2 = eta2 + F2 + d21 * g1 + r_ * g2
            om = 1.0 - r_
            det = om * om - 0.0 * d21
            fl = (not ((tx1 > 0.0) & (tx2 > 0.0))) | (det == 0.0) | (om == 0.0)
            fail[q] = fl
            nfail += 1 if (fl & alive[q]) else 0
            k20 = (d21 * hh1 + om * hh2) / det
            s1, s2 = ya - q1, yb - q2
            as1, as2 = abs(s1), abs(s2)
            z = as1 if sg_on == 1 else as2
            mid = sg_lo + (sg_hi - sg_lo) * (z - sg_elo) / (sg_ehi - sg_elo)
            sr = sg_lo if z <= sg_elo else (sg_hi if z >= sg_ehi else mid)
            sigma = ovr if has_ovr else (sg_lo if sg_lo == sg_hi else sr)
            z = as1 if ep_on == 1 else as2
            mid = ep_lo + (ep_hi - ep_lo) * (z - ep_elo) / (ep_ehi - ep_elo)
            er = ep_lo if z <= ep_elo else (ep_hi if z >= ep_ehi else mid)
            eps = ep_lo if ep_lo == ep_hi else er
            kb = sigma * k20
            k1_min = 0.0 / om * kb + hh1 / om
            pos = d21 > 0.0
            sd = d21 if pos else 1.0
            Am0 = om / sd
            Bc0 = -hh2 / sd
            Am = Am0 if pos else inf
            Bc = Bc0 if pos else -inf
            km0 = Am * kb + Bc
            k1_max = inf if abs(Am) == inf else km0
            kg0 = (1.0 - eps) * k1_min + eps * k1_max
            kg = k1_min if abs(k1_max) == inf else kg0
            ka = k1_min if (structured | eps0) else kg
            c1 = s1 / phi1
            c1 = c1 if c1 != c1 else (-1.0 if c1 < -1.0 else (1.0 if c1 > 1.0 else c1))
            c2 = s2 / phi2
            c2 = c2 if c2 != c2 else (-1.0 if c2 < -1.0 else (1.0 if c2 > 1.0 else c2))
            ua = (q1d - f1 - c1 * ka) / b11
            ub = (q2d - f2 - c2 * kb - b21 * ua) / b22
            fs = (d21 - d21 == 0.0) & feasible0
            lam = 0.5 * (r_ + r_ + math.sqrt(0.0 * 0.0 + 4.0 * 0.0 * d21))
            fg = (r_ < 1.0) & (lam < 1.0) & (det > 0.0)
            fz[q] = fs if scalar_design else fg
            ok = (ua - ua == 0.0) & (ub - ub == 0.0)
            ca = -limit if ua < -limit else (limit if ua > limit else ua)
            cb = -limit if ub < -limit else (limit if ub > limit else ub)
            u1[q] = ca if ok else 0.0
            u2[q] = cb if ok else 0.0
            k1[q] = ka
            k2[q] = kb
        if nfail:  # these stop before sample i: their accumulators as after sample i - 1
            for q in range(nb):
                if alive[q] and fail[q]:
                    acc[:, j0 + q] = A[:, q]
                    length[j0 + q] = i
                    stopped[j0 + q] = True
                    alive[q] = False
                    left -= 1
        for q in range(nb):
            feas[q] = feas[q] and (fz[q] or not alive[q])
        # ---- the accumulators (Accumulators.sample), on the true temperatures
        if i < i_after:
            for q in range(nb):
                dv = abs(x2[q] - q2)
                devb[q] = dv if (devb[q] != devb[q] or dv > devb[q]) else devb[q]
        elif has_step:
            first = i == i_after
            tp = tg[i - 1] if i > 0 else t
            for q in range(nb):
                xa = x1[q]
                pend = not ((f10[q] != 0.0) & (f90[q] != 0.0))
                z = sign * (xa - lev10)
                z0 = z10[q]
                fr = -z0 / (z - z0)
                tc = t if first else tp + (0.0 if z == z0 else fr) * (t - tp)
                hit = pend & (z >= 0) & (f10[q] == 0.0)
                t10[q] = tc if hit else t10[q]
                f10[q] = 1.0 if hit else f10[q]
                z10[q] = z if pend else z0
                z = sign * (xa - lev90)
                z0 = z90[q]
                fr = -z0 / (z - z0)
                tc = t if first else tp + (0.0 if z == z0 else fr) * (t - tp)
                hit = pend & (z >= 0) & (f90[q] == 0.0)
                t90[q] = tc if hit else t90[q]
                f90[q] = 1.0 if hit else f90[q]
                z90[q] = z if pend else z0
                dv = sign * (xa - after)
                o = ovs[q]
                ovs[q] = nan if (o != o or dv != dv) else (o if o >= dv else dv)
                lout[q] = float(i) if abs(xa - q1) > band else lout[q]
                dv = abs(x2[q] - q2)
                o = deva[q]
                deva[q] = nan if (o != o or dv != dv) else (o if o >= dv else dv)
        else:
            for q in range(nb):
                dv = abs(x2[q] - q2)
                deva[q] = dv if (deva[q] != deva[q] or dv > deva[q]) else deva[q]
        nbad = 0
        for q in range(nb):
            xa, xb, wa, wb = x1[q], x2[q], w1[q], w2[q]
            fin = (xa - xa == 0.0) & (xb - xb == 0.0)
            nonf[q] = 1.0 if not fin else nonf[q]
            pk1[q] = wa if (pk1[q] != pk1[q] or wa > pk1[q]) else pk1[q]
            pk2[q] = wb if (pk2[q] != pk2[q] or wb > pk2[q]) else pk2[q]
            lx1[q] = xa
            lx2[q] = xb
            lw1[q] = wa
            lw2[q] = wb
            ks1[q] += k1[q]
            ks2[q] += k2[q]
            kb, o = k2[q], km2[q]
            km2[q] = nan if (o != o or kb != kb) else (o if o >= kb else kb)
            bad = (not fin) | (abs(xa) > DIVERGENCE_LIMIT_K) | (abs(xb) > DIVERGENCE_LIMIT_K)
            nbad += 1 if (bad & alive[q]) else 0
            fail[q] = bad
        if i > 0:
            for q in range(nb):
                tv[q] += abs(u1[q] - up1[q]) + abs(u2[q] - up2[q])
        for q in range(nb):
            up1[q] = u1[q]
            up2[q] = u2[q]
        if i >= i_late:
            for q in range(nb):
                e1, e2 = x1[q] - q1, x2[q] - q2
                o = emax1[q]
                emax1[q] = nan if (o != o or e1 != e1) else (o if o >= e1 else e1)
                o = emin1[q]
                emin1[q] = nan if (o != o or e1 != e1) else (o if o <= e1 else e1)
                o = emax2[q]
                emax2[q] = nan if (o != o or e2 != e2) else (o if o >= e2 else e2)
                o = emin2[q]
                emin2[q] = nan if (o != o or e2 != e2) else (o if o <= e2 else e2)
        if nbad:  # these stop after sample i
            for q in range(nb):
                if alive[q] and fail[q]:
                    acc[:, j0 + q] = A[:, q]
                    length[j0 + q] = i + 1
                    stopped[j0 + q] = True
                    alive[q] = False
                    left -= 1
        if i == n or left == 0:
            break
        # ---- the bus delay (delay_samples)
        if nbus > 0:
            bslot = i % nbus
            for q in range(nb):
                o1, o2 = busq[0, bslot, q], busq[1, bslot, q]
                busq[0, bslot, q] = u1[q]
                busq[1, bslot, q] = u2[q]
                u1[q] = o1
                u2[q] = o2
        # ---- the plant (BatchPlant.step): transport delay, heat limits, RK4
        if delayed:
            slot = count % nring
            count += 1
            for q in range(nb):
                if dly[q] > 0.0:
                    due[slot, q] = t + dly[q]
                    uq[0, slot, q] = u1[q]
                    uq[1, slot, q] = u2[q]
                    hd = head[q]
                    while hd < count and due[hd % nring, q] <= t + 1e-9:
                        cur1[q] = uq[0, hd % nring, q]
                        cur2[q] = uq[1, hd % nring, q]
                        hd += 1
                    head[q] = hd
                    v1[q] = cur1[q]
                    v2[q] = cur2[q]
                else:
                    v1[q] = u1[q]
                    v2[q] = u2[q]
        else:
            for q in range(nb):
                v1[q] = u1[q]
                v2[q] = u2[q]
        for _ in range(nsub):
            for q in range(nb):
                va, vb = v1[q], v2[q]
                va = va if va != va else (pmin1 if va < pmin1 else va)
                va = va if va != va else (pmax1[q] if va > pmax1[q] else va)
                vb = vb if vb != vb else (pmin2 if vb < pmin2 else vb)
                vb = vb if vb != vb else (pmax2[q] if vb > pmax2[q] else vb)
                xa, xb, wa, wb = x1[q], x2[q], w1[q], w2[q]
                Ta, p1, p2, qa, qb = pT[q], P1[q], P2[q], Q1[q], Q2[q]
                c1_, c2_, c21, c22, i1, i2 = AC1[q], AC2_[q], AC21[q], AC22[q], IT1[q], IT2[q]
                t1, t2 = Ta + xa, Ta + xb
                D11 = t1 / c1_ * (p1 * xa + qa * xb) + (t1 / c21) * wa
                D12 = t2 / c2_ * (p2 * xa + qb * xb) + (t2 / c22) * wa + (2.0 * (t2 / c22)) * wb
                E11 = (va - wa) * i1
                E12 = (vb - wb) * i2
                hw1, hw2 = wa + hh * E11, wb + hh * E12
                hx1, hx2 = xa + hh * D11, xb + hh * D12
                t1, t2 = Ta + hx1, Ta + hx2
                D21 = t1 / c1_ * (p1 * hx1 + qa * hx2) + (t1 / c21) * hw1
                D22 = t2 / c2_ * (p2 * hx1 + qb * hx2) + (t2 / c22) * hw1 + (2.0 * (t2 / c22)) * hw2
                E21 = (va - hw1) * i1
                E22 = (vb - hw2) * i2
                hw1, hw2 = wa + hh * E21, wb + hh * E22
                hx1, hx2 = xa + hh * D21, xb + hh * D22
                t1, t2 = Ta + hx1, Ta + hx2
                D31 = t1 / c1_ * (p1 * hx1 + qa * hx2) + (t1 / c21) * hw1
                D32 = t2 / c2_ * (p2 * hx1 + qb * hx2) + (t2 / c22) * hw1 + (2.0 * (t2 / c22)) * hw2
                E31 = (va - hw1) * i1
                E32 = (vb - hw2) * i2
                hw1, hw2 = wa + h * E31, wb + h * E32
                hx1, hx2 = xa + h * D31, xb + h * D32
                t1, t2 = Ta + hx1, Ta + hx2
                D41 = t1 / c1_ * (p1 * hx1 + qa * hx2) + (t1 / c21) * hw1
                D42 = t2 / c2_ * (p2 * hx1 + qb * hx2) + (t2 / c22) * hw1 + (2.0 * (t2 / c22)) * hw2
                E41 = (va - hw1) * i1
                E42 = (vb - hw2) * i2
                x1[q] = xa + h6 * (D11 + 2.0 * D21 + 2.0 * D31 + D41)
                x2[q] = xb + h6 * (D12 + 2.0 * D22 + 2.0 * D32 + D42)
                w1[q] = wa + h6 * (E11 + 2.0 * E21 + 2.0 * E31 + E41)
                w2[q] = wb + h6 * (E12 + 2.0 * E22 + 2.0 * E32 + E42)
    for q in range(nb):
        if alive[q]:
            acc[:, j0 + q] = A[:, q]
            length[j0 + q] = n + 1
    for q in range(nb):
        feasible[j0 + q] = feas[q]


def compiled_loop() -> Any:
    """The numba-compiled :func:`_lanes` (compiled, or loaded from numba's cache, once)."""
    global _COMPILED
    if _COMPILED is None:
        try:
            import numba
        except ImportError:
            raise ConfigError(
                "--engine compiled needs numba (pip install 'kiln-hil[compiled]')"
            ) from None
        _COMPILED = numba.njit(cache=True, nogil=True, error_model="numpy")(_lanes)
    return _COMPILED


def _pack(sc: Scenario, v: Variants) -> tuple[Any, ...]:
    """The loop's arguments for these variants (constants of the design, plants, timeline)."""
    n_var, bs, bp, act, tl = v.n, v.law, v.plant, v.act, v.timeline
    T = tl.T
    nsub = max(1, math.ceil(T / bp.max_step - 1e-9))
    h = T / nsub
    step = tl.step
    sign = 1.0 if step is not None and step.size > 0 else -1.0
    band = 0.02 * abs(step.size) if step is not None else 0.0
    lev10 = step.before + 0.1 * step.size if step is not None else 0.0
    lev90 = step.before + 0.9 * step.size if step is not None else 0.0
    delay = v.delay
    nring = math.ceil(float(np.max(delay, initial=0.0)) / T) + 3
    tl_i = np.array(
        [
            tl.n,
            tl.i_after,
            int(step is not None),
            int(np.ceil((1.0 - 0.25) * tl.n)),
            sc.delay_samples,
            nring,
            nsub,
        ],
        np.int64,
    )
    tl_f = np.array(
        [
            sign,
            band,
            lev10,
            lev90,
            step.after if step is not None else 0.0,
            sc.design.command_limit_W,
            h,
            0.5 * h,
            h / 6.0,
        ]
    )
    ref = np.array([[r[0][0], r[0][1], r[1][0], r[1][1]] for r in tl.ref]).T.copy()
    tun = bs.tuning
    eps_r = tun.eps
    eps0 = eps_r.lo == eps_r.hi and isinstance(eps_r.lo, float) and eps_r.lo == 0.0
    law_i = np.array(
        [
            int(bs.structured),
            int(bs.scalar_design),
            int(bs.feasible0) if bs.scalar_design else 0,
            int(eps0),
            tun.sigma_on,
            tun.eps_on,
            int(bs.sigma_override is not None),
        ],
        np.int64,
    )
    law_f = np.array(
        [
            bs.Tamb,
            bs.negA,
            bs.B,
            bs.C,
            bs.eta[0],
            bs.eta[1],
            bs.phi[0],
            bs.phi[1],
            tun.sigma.lo,
            tun.sigma.hi,
            tun.sigma.e_lo,
            tun.sigma.e_hi,
            eps_r.lo,
            eps_r.hi,
            eps_r.e_lo,
            eps_r.e_hi,
            math.nan if bs.sigma_override is None else bs.sigma_override,
        ],
        float,
    )
    law_v = np.stack(
        [
            np.broadcast_to(np.asarray(a, float), (n_var,))
            for a in (bs.a1c, bs.a2c, bs.a1c2, bs.a2c2, bs.rel)
        ]
    )
    pmin = act.p_min
    pl_f = np.array(
        [
            -math.inf if pmin[0] is None else pmin[0],
            -math.inf if pmin[1] is None else pmin[1],
            float(sc.initial.dT1),
            float(sc.initial.dT2),
        ]
    )
    pl_v = np.stack(
        [
            bp.Tamb,
            bp.P[0],
            bp.P[1],
            bp.Q[0],
            bp.Q[1],
            bp.AC[0],
            bp.AC[1],
            bp.AC2[0],
            bp.AC2[1],
            bp.IT[0],
            bp.IT[1],
            bp.W[0],
            bp.W[1],
            v.p_max[0],
            v.p_max[1],
            delay,
            v.sigma,
        ]
    )
    return (tl.tt, ref, tl_i, tl_f, law_v, law_f, law_i, pl_v, pl_f)


def run_compiled(
    sc: Scenario,
    params: Mapping[str, Arr],
    *,
    progress: Callable[[int, int], None] | None = None,
    loop: Any = None,
    **options: Unpack[BatchOptions],
) -> BatchRun:
    """:func:`hil.analysis.batch.run_batch` (without traces) on the compiled loop.

    ``progress(done, N)`` is called after each call of the loop (:data:`LANES` variants).
    ``loop`` replaces the compiled loop (tests pass ``_lanes`` itself: plain Python).
    """
    v = unpack(sc, params, **options)
    run = compiled_loop() if loop is None else loop
    n_var, tl, keys = v.n, v.timeline, v.keys
    args = _pack(sc, v)
    acc = np.empty((len(ACC_KEYS), n_var))
    length = np.empty(n_var, np.int64)
    stopped = np.zeros(n_var, np.bool_)
    feasible = np.ones(n_var, np.bool_)
    for j0 in range(0, n_var, LANES):
        j1 = min(n_var, j0 + LANES)
        run(*args, keys, TABLE, j0, j1, acc, length, stopped, feasible)
        if progress is not None:
            progress(j1, n_var)
    f: dict[str, NDArray[Any]] = dict(zip(ACC_KEYS, acc, strict=True))
    for k in ("f10", "f90", "nonfinite"):
        f[k] = f[k] != 0.0
    f["last_out"] = f["last_out"].astype(np.int64)
    return BatchRun.of(finish(tl, f, length), feasible, length)
