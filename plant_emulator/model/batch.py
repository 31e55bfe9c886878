"""N kiln plants at once: a numpy twin of :meth:`plant_emulator.model.kiln.Plant.step`.

Every element has its own Table-1 parameters, true c and actuator lags, and may have
its own upper heat limits and transport delay (else the shared ones of ``act``).  The
RK4 stages, the actuator lags, the clipping and the FIFO of delayed commands follow
:class:`~plant_emulator.model.kiln.Plant` operation for operation, so element i
reproduces a scalar ``Plant`` with the same parameters to rounding.  Pure.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from plant_emulator.model.kiln import ActuatorParams, Coeffs, KilnParams, steady_state_input

Arr = NDArray[np.float64]


def _col(values: Sequence[float] | Arr) -> Arr:
    return np.asarray(values, dtype=float)


class BatchPlant:
    """Kilns plus actuators for N parameter sets, zero-order-hold inputs, fixed-step RK4.

    ``kilns``, ``c`` and ``tau`` (pairs) have one entry per element; ``act``
    supplies p_min, p_max and the transport delay (its ``tau`` is ignored);
    ``p_max`` (two arrays, inf: unlimited) and ``delay`` (an array, s) give each
    element its own instead.
    """

    def __init__(
        self,
        kilns: Sequence[KilnParams],
        c: Sequence[float],
        tau: Sequence[tuple[float, float]],
        act: ActuatorParams,
        x1: float,
        x2: float,
        *,
        max_step: float = 0.01,
        p_max: tuple[Arr, Arr] | None = None,
        delay: Arr | None = None,
    ) -> None:
        n = len(kilns)
        if not n == len(c) == len(tau):
            raise ValueError("BatchPlant: kilns, c and tau must have the same length")
        ks = [Coeffs.of(kp) for kp in kilns]
        self.n = n
        self.act = act
        self.max_step = max_step
        c_ = _col(c)
        self.Tamb = _col([k.Tamb for k in ks])
        a1, a2 = _col([k.a1 for k in ks]), _col([k.a2 for k in ks])
        A, B, C = (_col([getattr(k, n) for k in ks]) for n in "ABC")
        # Rows are the two kilns.  f_i = (Tamb + x_i)/(a_i c)·(P_i x1 + Q_i x2) with
        # P = (-A, C), Q = (C, -B): C·x1 - B·x2 == C·x1 + (-B)·x2 exactly in IEEE arithmetic.
        self.P = np.stack([-A, C])
        self.Q = np.stack([C, -B])
        # derivative() forms (k.a_i * c) and (2.0 * k.a_i * c): the same products, once
        self.AC = np.stack([a1 * c_, a2 * c_])
        self.AC2 = np.stack([2.0 * a1 * c_, 2.0 * a2 * c_])
        self.IT = np.stack([1.0 / _col([t[0] for t in tau]), 1.0 / _col([t[1] for t in tau])])
        ss = [steady_state_input(k, x1, x2) for k in ks]
        self.X = np.stack([np.full(n, float(x1)), np.full(n, float(x2))])
        self.W = np.stack([_col([s[0] for s in ss]), _col([s[1] for s in ss])])
        self._queue: deque[tuple[float, Arr, Arr]] = deque()
        self._current: tuple[Arr, Arr] | None = None
        self.p_max: tuple[Arr | float | None, Arr | float | None] = (
            act.p_max if p_max is None else (_col(p_max[0]), _col(p_max[1]))
        )
        self.delay = None if delay is None else _col(delay)
        self._ring: _Ring | None = None

    @property
    def x1(self) -> Arr:
        return self.X[0, :]

    @property
    def x2(self) -> Arr:
        return self.X[1, :]

    @property
    def w1(self) -> Arr:
        return self.W[0, :]

    @property
    def w2(self) -> Arr:
        return self.W[1, :]

    def _deriv(self, X: Arr, W: Arr) -> Arr:
        """ẋ = f(x; c) + B(x; c) w for both kilns (rows), as
        :func:`plant_emulator.model.kiln.derivative` computes them."""
        tx = self.Tamb + X
        d: Arr = tx / self.AC * (self.P * X[0] + self.Q * X[1]) + (tx / self.AC2) * W[0]
        # row 2: f2 + b21·w1 + b22·w2 with b22 = 2·b21
        d[1] += (2.0 * (tx[1] / self.AC2[1])) * W[1]
        return d

    def _delayed(self, t: float, u1: Arr, u2: Arr) -> tuple[Arr, Arr]:
        if self.act.delay <= 0.0:
            return u1, u2
        if self._current is None:
            self._current = (self.w1, self.w2)
        q = self._queue
        q.append((t + self.act.delay, u1, u2))
        while q and q[0][0] <= t + 1e-9:
            _, c1, c2 = q.popleft()
            self._current = (c1, c2)
        return self._current

    def _delayed_each(self, dt: float, t: float, u1: Arr, u2: Arr) -> tuple[Arr, Arr]:
        """:meth:`_delayed` with a delay per element: each element's own FIFO."""
        assert self.delay is not None
        if self._ring is None:
            self._ring = _Ring(self.delay, dt, self.w1, self.w2)
        return self._ring.push(t, u1, u2)

    def step(self, dt: float, u1: Arr, u2: Arr, *, t: float = 0.0) -> None:
        """Advance every element by dt (s) with its commands held constant."""
        if self.delay is None:
            v1, v2 = self._delayed(t, u1, u2)
        else:
            v1, v2 = self._delayed_each(dt, t, u1, u2)
        a = self.act
        if a.p_min[0] is not None:
            v1 = np.maximum(v1, a.p_min[0])
        if self.p_max[0] is not None:
            v1 = np.minimum(v1, self.p_max[0])
        if a.p_min[1] is not None:
            v2 = np.maximum(v2, a.p_min[1])
        if self.p_max[1] is not None:
            v2 = np.minimum(v2, self.p_max[1])
        V = np.stack([np.broadcast_to(v1, (self.n,)), np.broadcast_to(v2, (self.n,))])
        n = max(1, math.ceil(dt / self.max_step - 1e-9))
        h = dt / n
        hh, h6 = 0.5 * h, h / 6.0
        X, W, IT = self.X, self.W, self.IT
        der = self._deriv
        for _ in range(n):
            D1 = der(X, W)
            E1 = (V - W) * IT
            HW = W + hh * E1
            D2 = der(X + hh * D1, HW)
            E2 = (V - HW) * IT
            HW = W + hh * E2
            D3 = der(X + hh * D2, HW)
            E3 = (V - HW) * IT
            HW = W + h * E3
            D4 = der(X + h * D3, HW)
            E4 = (V - HW) * IT
            X = X + h6 * (D1 + 2.0 * D2 + 2.0 * D3 + D4)
            W = W + h6 * (E1 + 2.0 * E2 + 2.0 * E3 + E4)
        self.X, self.W = X, W


class _Ring:
    """Per-element FIFOs of delayed commands, as :meth:`Plant._delayed` keeps one.

    Slot k holds the command pushed at the k-th step with its due time (t + delay); an
    element's head advances over every due command, the last one is delivered.  A
    delay of 0 delivers the command at once, as the scalar plant does.
    """

    def __init__(self, delay: Arr, dt: float, w1: Arr, w2: Arr) -> None:
        n = delay.shape[0]
        self.delay = delay
        self.size = math.ceil(float(np.max(delay, initial=0.0)) / dt) + 3
        self.due = np.zeros((self.size, n))
        self.u = np.zeros((2, self.size, n))
        self.head = np.zeros(n, np.int64)
        self.count = 0
        self.cur = np.stack([np.array(w1, dtype=float), np.array(w2, dtype=float)])
        self.cols = np.arange(n)

    def push(self, t: float, u1: Arr, u2: Arr) -> tuple[Arr, Arr]:
        slot = self.count % self.size
        self.due[slot] = t + self.delay
        self.u[0, slot] = u1
        self.u[1, slot] = u2
        self.count += 1
        cur = self.cur.copy()
        while True:
            idx = self.head % self.size
            ok = (self.head < self.count) & (self.due[idx, self.cols] <= t + 1e-9)
            if not ok.any():
                break
            cols = self.cols[ok]
            cur[:, cols] = self.u[:, idx[ok], cols]
            self.head[ok] += 1
        self.cur = cur
        return cur[0], cur[1]
