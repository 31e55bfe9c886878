"""``hil sweep --plot``: the distribution of the key metrics over a sweep's variants.

Each panel is an empirical CDF over all N variants: a variant whose metric is
undefined or not finite (never settled, diverged) is not drawn, so the curve ends
below 1 by the fraction of such variants and the panel's title counts them.  The
deviation of kiln 2 carries the Set II claim ("ΔT2 stays within 5 °C of its
reference", Palmieri et al. 2019, see docs/paper.md) as a threshold, with the fraction
of variants that meet it.  The last panel places that deviation against the first
varied parameter, where the worst variants lie.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.analysis.sweep import Sweep
from hil.reports import figure_style as st

#: The paper's Set II claim: |ΔT2 − ref2| stays below this (K) after the step.
SET2_CLAIM_K = 5.0

#: The ECDF panels: (metric keys, their legend names, kiln of each (-1: both), axis
#: label, unit, scale to that unit).
ECDFS: tuple[tuple[tuple[str, ...], tuple[str, ...], tuple[int, ...], str, str, float], ...] = (
    (
        ("dT2_max_dev_K",),
        ("max |ΔT2 − ref2|",),
        (1,),
        "max |ΔT2 − ref2| after the step (K)",
        "K",
        1.0,
    ),
    (("dT1_rise_time_s",), ("ΔT1 rise time",), (0,), "ΔT1 rise time, 10–90 % (s)", "s", 1.0),
    (("dT1_overshoot_K",), ("ΔT1 overshoot",), (0,), "ΔT1 overshoot (K)", "K", 1.0),
    (("dT1_settling_time_s",), ("ΔT1 settling",), (0,), "ΔT1 settling time, 2 % (s)", "s", 1.0),
    (("Tf1_peak_W",), ("Tf1 peak",), (0,), "peak delivered heat flow Tf1 (kW)", "kW", 1e-3),
    (
        ("e1_late_pp_K", "e2_late_pp_K"),
        ("kiln 1", "kiln 2"),
        (0, 1),
        "peak-to-peak of ΔT − ref, last 25 % of the run (K)",
        "K",
        1.0,
    ),
    (
        ("u_tv_MW",),
        ("Tf1* + Tf2*",),
        (-1,),
        "total variation of the heat commands (MW)",
        "MW",
        1.0,
    ),
)
#: A threshold further than this factor beyond the data is stated, not drawn.
OFF_SCALE = 10.0
#: The panels' axis labels (``ax.get_label()``): one per ECDF, then the scatter.
PANELS = (*(e[0][0] for e in ECDFS), "scatter")


def values(sw: Sweep, key: str) -> NDArray[np.float64]:
    """The metric ``key`` of every variant, NaN where it is undefined."""
    run = sw.run
    if key in run.extras:
        return np.asarray(run.extras[key], dtype=float)
    v = np.asarray(run.metrics[key], dtype=float)
    return np.where(run.missing.get(key, np.zeros(v.shape, bool)), np.nan, v)


def _log_scale(arrays: list[NDArray[np.float64]], mark: float | None) -> bool:
    """Log x when every finite value is positive and they (or the mark) span > 30x."""
    vals = np.concatenate([a[np.isfinite(a)] for a in arrays]) if arrays else np.empty(0)
    if vals.size == 0 or np.min(vals) <= 0.0:
        return False
    hi = max(float(np.max(vals)), mark or 0.0)
    return hi / float(np.min(vals)) > 30.0


def _fmt(value: float, unit: str) -> str:
    return st.kelvin(value) if unit == "K" else f"{value:.3g} {unit}"


def _ecdf(ax: Any, sw: Sweep, spec: tuple[Any, ...]) -> None:
    keys, names, kilns, xlabel, unit, scale = spec
    n = sw.n
    arrays = [values(sw, k) * scale for k in keys]
    entries: list[tuple[Any, str]] = []
    counts = []
    for a, name, kiln in zip(arrays, names, kilns, strict=True):
        ok = np.sort(a[np.isfinite(a)])
        counts.append(n - ok.size)
        if ok.size == 0:
            continue
        colour = st.KILN_COLOURS[kiln] if kiln >= 0 else st.REF_COLOUR
        y = np.arange(1, ok.size + 1) / n
        (h,) = ax.step(ok, y, where="post", color=colour, linewidth=st.RUN_WIDTH + 0.3)
        p50, p95 = np.percentile(ok, [50, 95])
        entries.append((h, f"{name}: median {_fmt(p50, unit)}, p95 {_fmt(p95, unit)}"))
    mark = None
    if keys[0] == "dT2_max_dev_K":
        dev = arrays[0]
        meets = int(np.count_nonzero(np.isfinite(dev) & (dev < SET2_CLAIM_K)))
        label = f"Set II claim < {SET2_CLAIM_K:g} K: met by {meets} of {n}"
        top = float(np.max(dev[np.isfinite(dev)])) if np.isfinite(dev).any() else np.inf
        if top * OFF_SCALE < SET2_CLAIM_K:  # far off the data's scale: stated, not drawn
            h = st.line_handle(st.REF_COLOUR, style="--")
            entries.append((h, f"{label}\n(off the scale: {SET2_CLAIM_K / top:,.0f}× the largest)"))
        else:
            mark = SET2_CLAIM_K
            h = ax.axvline(mark, color=st.REF_COLOUR, linestyle="--", linewidth=1.5)
            entries.append((h, label))
    if _log_scale(arrays, mark):
        ax.set_xscale("log")
    elif unit == "K":
        from matplotlib.ticker import MaxNLocator

        ax.xaxis.set_major_locator(MaxNLocator(5))
    if unit == "K":
        ax.xaxis.set_major_formatter(st.kelvin_ticks())
    ax.set_ylim(0.0, 1.3)  # room above the curve for the legend
    ax.set_yticks(np.linspace(0.0, 1.0, 6))
    ax.set_xlabel(xlabel)
    ax.set_ylabel("fraction of variants")
    missing = max(counts) if counts else n
    title = f"{n - missing} of {n} variants" + (
        f" ({missing} undefined or diverged)" if missing else ""
    )
    ax.set_title(title, fontsize=9, loc="left")
    ax.grid(True, alpha=0.35)
    if entries:
        st.legend(ax, entries, loc="upper left")  # above an ECDF's curve
    ax.set_label(keys[0])


def _scatter(ax: Any, sw: Sweep) -> None:
    dev = values(sw, "dT2_max_dev_K")
    varied = list(sw.vary) or ["c"]
    name = varied[0]
    x = np.asarray(sw.params[name], dtype=float)
    diverged = np.asarray(sw.run.metrics["diverged"], dtype=bool)
    ok = np.isfinite(dev) & ~diverged
    entries: list[tuple[Any, str]] = []
    h = ax.scatter(x[ok], dev[ok], s=6, color=st.KILN_COLOURS[1], alpha=0.6, linewidths=0)
    entries.append((h, "variant"))
    if np.any(~ok):
        h = ax.scatter(x[~ok], np.full(int(np.sum(~ok)), SET2_CLAIM_K), s=14, marker="x", c="k")
        entries.append((h, "diverged / undefined (drawn at the claim)"))
    h = ax.axhline(SET2_CLAIM_K, color=st.REF_COLOUR, linestyle="--", linewidth=1.5)
    entries.append((h, f"Set II claim: < {SET2_CLAIM_K:g} K"))
    if _log_scale([dev], SET2_CLAIM_K):
        ax.set_yscale("log")
    ax.yaxis.set_major_formatter(st.kelvin_ticks())
    unit = {"c": " (J/(kg K))", "tau_a1": " (s)", "tau_a2": " (s)", "d0": " (s)"}.get(name, "")
    ax.set_xlabel(f"{name}{unit}" + ("" if sw.vary else ", nominal"))
    ax.set_ylabel("max |ΔT2 − ref2| after the step (K)")
    ax.set_title(f"kiln 2's deviation against {name}", fontsize=9, loc="left")
    ax.grid(True, alpha=0.35)
    st.legend(ax, entries, loc="best")
    ax.set_label("scatter")


def sweep_figure(sw: Sweep, *, title: str = "") -> Any:
    """The figure of a sweep (a matplotlib Figure, panels :data:`PANELS`)."""
    plt = st.pyplot()
    fig, axes = plt.subplots(2, 4, figsize=(17, 8.5), layout="constrained")
    flat = list(axes.ravel())
    for ax, spec in zip(flat, ECDFS, strict=False):
        _ecdf(ax, sw, spec)
    _scatter(flat[len(ECDFS)], sw)
    vary = ", ".join(f"{k} ∈ [{r.lo:.4g}, {r.hi:.4g}]" for k, r in sw.vary.items())
    diverged = int(np.sum(sw.run.metrics["diverged"]))
    head = title or f"hil sweep --scenario {sw.scenario}"
    fig.suptitle(
        f"{head}: {sw.n} variants, {vary or 'nominal plant'}, bound {sw.bound}; "
        f"diverged {diverged} of {sw.n}",
        fontsize=11,
    )
    return fig


def plot_sweep(sw: Sweep, path: Path, *, title: str = "") -> Path:
    """:func:`sweep_figure` written as PNG to ``path``."""
    return st.save(sweep_figure(sw, title=title), path, dpi=85)


#: Axis labels of the robustness figure's parameters (name -> label, scale to the unit).
PARAM_LABELS = {
    "c": ("true c (J/(kg K))", 1.0),
    "tau_a1": ("actuator lag τa1 (s)", 1.0),
    "tau_a2": ("actuator lag τa2 (s)", 1.0),
    "delay": ("transport delay (s)", 1.0),
    "noise": ("sensor noise σ (K)", 1.0),
    "p_max1": ("heat limit Tf1 (kW)", 1e-3),
    "p_max2": ("heat limit Tf2 (kW)", 1e-3),
}


def robustness_figure(st_: Any, *, title: str = "") -> Any:
    """The robustness study's figure: the fraction of variants failing the claim over
    each parameter's range (one panel each, largest effect first), and over the joint
    grid of the two parameters with the largest effect.  ``st_`` is a
    :class:`hil.analysis.robustness.Study`."""
    plt = st.pyplot()
    margs = st_.marginals
    panels = len(margs) + (1 if st_.joint is not None else 0)
    ncol = min(4, panels)
    nrow = -(-panels // ncol)
    fig, axes = plt.subplots(
        nrow, ncol, figsize=(3.9 * ncol + 0.6, 3.4 * nrow + 0.4), layout="constrained"
    )
    axes = np.atleast_1d(axes).ravel()
    for ax in axes[panels:]:
        ax.set_visible(False)
    for ax, m in zip(axes, margs, strict=False):
        label, scale = PARAM_LABELS.get(m.name, (m.name, 1.0))
        mid = 0.5 * (m.edges[:-1] + m.edges[1:]) * scale
        width = (m.edges[1] - m.edges[0]) * scale
        ax.bar(mid, 100 * np.nan_to_num(m.fail), width=0.9 * width, color=st.KILN_COLOURS[1])
        ax.set_xlabel(label)
        ax.set_ylabel("variants failing the claim (%)")
        ax.set_ylim(0, 100)
        ax.set_title(f"{m.name}: {100 * m.spread:.0f} points across the range", fontsize=9)
    if st_.joint is not None:
        ax = axes[len(margs)]
        a, b = margs[0], margs[1]
        la, sa = PARAM_LABELS.get(a.name, (a.name, 1.0))
        lb, sb = PARAM_LABELS.get(b.name, (b.name, 1.0))
        im = ax.pcolormesh(
            b.edges * sb, a.edges * sa, 100 * st_.joint, cmap="viridis_r", vmin=0, vmax=100
        )
        fig.colorbar(im, ax=ax, label="failing (%)")
        ax.set_xlabel(lb)
        ax.set_ylabel(la)
        ax.set_title(f"{a.name} × {b.name}", fontsize=9)
    n = st_.met.size
    fig.suptitle(
        title
        or f"Set II claim (max |ΔT2 − ref2| < {st_.claim_K:g} K) met by "
        f"{st_.met_fraction:.1%} of {n} variants",
        fontsize=11,
    )
    return fig


def plot_robustness(st_: Any, path: Path, *, title: str = "") -> Path:
    """:func:`robustness_figure` written as PNG to ``path``."""
    return st.save(robustness_figure(st_, title=title), path, dpi=85)
