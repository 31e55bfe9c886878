"""The offline closed loop: the controller sampled at its rate (zero-order hold), the
plant and actuators integrated in between.  No bus, no processes, no clock.

This is the reference every HIL run is compared with.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from controller.law.kiln import ControlOutput
from controller.law.output import safe_command
from hil.analysis import build
from hil.analysis.metrics import DIVERGENCE_LIMIT_K, compute_metrics, divergence
from hil.config.schema import Scenario
from hil.errors import InfeasibleDesign
from plant_emulator.model.interface import PlantModel, PlantModelError

TRACES = (
    "t",
    "x1",
    "x2",
    "w1",
    "w2",
    "u1",
    "u2",
    "r1",
    "r2",
    "s1",
    "s2",
    "k1",
    "k2",
    "k10",
    "k20",
    "k1_min",
    "k1_max",
    "sigma",
    "eps",
    "lambda_max",
)


@dataclass
class SimResult:
    """Traces sampled at the control instants and the metrics computed from them."""

    traces: dict[str, NDArray[np.float64]]
    metrics: dict[str, float | bool | None]
    feasible: bool
    failing: tuple[str, float] | None
    why: str  # one line: why the loop diverged (empty when it did not)


def check_design(sc: Scenario) -> None:
    """Refuse a design that is infeasible at the initial state or any reference."""
    smc = build.design(sc)
    points = [(sc.initial.dT1, sc.initial.dT2)]
    refs = build.References.of(sc)
    for ch in (0, 1):
        for _, _, _, v in refs.segments[ch]:
            x = list(points[-1])
            x[ch] = v
            points.append((x[0], x[1]))
    for x1, x2 in points:
        smc.check(x1, x2)


def simulate(
    sc: Scenario,
    *,
    force: bool = False,
    sigma_override: float | None = None,
    max_step: float = 0.01,
    true_plant: PlantModel | None = None,
) -> SimResult:
    """Run the scenario's closed loop; raises InfeasibleDesign unless ``force``.

    ``true_plant`` replaces the scenario's true plant (the design stays the
    scenario's): ``hil sweep`` checks its variants against this, ``hil simulate``
    a plant FMU (:class:`plant_emulator.fmu.load.FmuPlant`).  A plant that fails
    to step ends the run (``why`` says so), with the traces up to it.
    """
    if not force:
        check_design(sc)
    smc = build.design(sc, sigma_override=sigma_override)
    plant: PlantModel = (
        true_plant if true_plant is not None else build.true_plant(sc, max_step=max_step)
    )
    refs = build.References.of(sc)
    T = 1.0 / sc.design.rate_hz
    n = round(sc.duration_s * sc.design.rate_hz)
    limit = sc.design.command_limit_W
    # A bus between controller and plant delays the command by whole samples.
    pending: deque[tuple[float, float]] = deque()
    s0 = plant.state
    for _ in range(sc.delay_samples):
        pending.append((s0.w1, s0.w2))

    rec: dict[str, list[float]] = {k: [] for k in TRACES}
    out: ControlOutput | None = None
    failing = None
    why = ""
    for i in range(n + 1):
        t = i * T
        st = plant.state
        r1, r1d = refs.at(0, t)
        r2, r2d = refs.at(1, t)
        try:
            out = smc.step(st.x1, st.x2, r1, r2, r1d, r2d)
        except (ValueError, ArithmeticError) as exc:
            why = f"the control law failed at t = {t:.2f} s: {exc}"
            break
        if out.failing is not None and failing is None:
            failing = out.failing
        u1, u2, _ = safe_command(out.u1, out.u2, limit)
        for key, val in (
            ("t", t),
            ("x1", st.x1),
            ("x2", st.x2),
            ("w1", st.w1),
            ("w2", st.w2),
            ("u1", u1),
            ("u2", u2),
            ("r1", r1),
            ("r2", r2),
            ("s1", out.s1),
            ("s2", out.s2),
            ("k1", out.k1),
            ("k2", out.k2),
            ("k10", out.k10),
            ("k20", out.k20),
            ("k1_min", out.k1_min),
            ("k1_max", out.k1_max),
            ("sigma", out.sigma),
            ("eps", out.eps),
            ("lambda_max", out.lambda_max),
        ):
            rec[key].append(val)
        if (
            not (math.isfinite(st.x1) and math.isfinite(st.x2))
            or max(abs(st.x1), abs(st.x2)) > DIVERGENCE_LIMIT_K
        ):
            why = f"temperatures left ±{DIVERGENCE_LIMIT_K:g} K at t = {t:.2f} s"
            break
        if i == n:
            break
        if sc.delay_samples:
            pending.append((u1, u2))
            u1, u2 = pending.popleft()
        try:
            plant.step(T, u1, u2, t=t)
        except PlantModelError as exc:
            why = f"the plant model failed: {exc}"
            break

    traces = {k: np.asarray(v, dtype=float) for k, v in rec.items()}
    metrics = compute_metrics(
        traces["t"],
        traces["x1"],
        traces["x2"],
        traces["r1"],
        traces["r2"],
        traces["w1"],
        traces["w2"],
    )
    if metrics["diverged"] and not why:
        why = divergence(traces["t"], traces["x1"], traces["x2"], traces["r1"], traces["r2"])
    if why and failing is not None:
        k10 = traces["k10"]
        neg = k10[k10 < 0]
        why += (
            f"; the design is infeasible ({failing[0]} fails, value {failing[1]:.4g}), so "
            f"(I - D)^-1 has negative entries and k10 = (I-D)^-1 h comes out negative "
            f"(min {neg.min():.4g} K/s): positive feedback on channel 1"
            if neg.size
            else f"; the design is infeasible ({failing[0]} fails)"
        )
    return SimResult(
        traces=traces, metrics=metrics, feasible=failing is None, failing=failing, why=why
    )


__all__ = ["TRACES", "InfeasibleDesign", "SimResult", "check_design", "simulate"]
