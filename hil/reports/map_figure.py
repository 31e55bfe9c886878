"""``hil analyze --map``: the feasibility quantities over the envelope, over the
(cmin, cmax) plane, and the cone of admissible gains at the operating points.

Only what varies gets a panel.  A quantity that is constant over the envelope (with c
the only uncertainty, D11 = D22 = λmax(D) everywhere) is stated in the figure's
subtitle with its value instead of a flat colour; two quantities that are equal
everywhere share one panel.  The panels are laid out in a grid with no empty cell
beyond the last row's remainder.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.analysis.feasibility import ConeAt, FeasibilityMaps
from hil.reports import figure_style as st

#: The fields over the envelope: attribute of FeasibilityMaps, name, colour map.
FIELDS = (
    ("lambda_max", "λmax(D)", "viridis"),
    ("d11", "D11", "viridis"),
    ("d22", "D22", "viridis"),
    ("d21", "D21", "magma"),
)
#: A field whose spread is below this (relative to its size) is constant.
FLAT_RTOL = 1e-9


def _flat(z: NDArray[np.float64]) -> bool:
    zf = z[np.isfinite(z)]
    return bool(zf.size == 0 or np.ptp(zf) <= FLAT_RTOL * max(1.0, float(np.max(np.abs(zf)))))


def field_groups(maps: FeasibilityMaps) -> tuple[list[tuple[str, str, NDArray[Any]]], list[str]]:
    """The fields that vary, equal ones merged (names joined by " = "), each with its
    colour map; and the statements of the constant ones ("D11 = D22 = 0.22992")."""
    groups: list[tuple[list[str], str, NDArray[Any]]] = []
    for attr, name, cmap in FIELDS:
        z = np.asarray(getattr(maps, attr), dtype=float)
        twin = next((g for g in groups if np.allclose(g[2], z, rtol=FLAT_RTOL, atol=0.0)), None)
        if twin is not None:
            twin[0].append(name)
        else:
            groups.append(([name], cmap, z))
    varying = [(" = ".join(n), c, z) for n, c, z in groups if not _flat(z)]
    constant: list[str] = []
    for names, _, z in groups:
        if _flat(z):
            zf = z[np.isfinite(z)]
            if not zf.size:
                continue
            text = f"{' = '.join(names)} = {zf.mean():.5g}"
            if names[0] == "λmax(D)":
                text += " (< 1: feasible)" if zf.mean() < 1.0 else " (≥ 1: NOT feasible)"
            constant.append(text)
    return varying, constant


def _field(fig: Any, a: Any, maps: FeasibilityMaps, name: str, cmap: str, z: Any) -> None:
    ext = (maps.dT1[0], maps.dT1[-1], maps.dT2[0], maps.dT2[-1])
    zf = z[np.isfinite(z)]
    lo, hi = (float(zf.min()), float(zf.max())) if zf.size else (0.0, 1.0)
    im = a.imshow(z, origin="lower", extent=ext, aspect="auto", cmap=cmap, vmin=lo, vmax=hi)
    if name.startswith(("λmax", "D11", "D22")) and lo < 1.0 < hi:
        a.contour(maps.dT1, maps.dT2, z, levels=[1.0], colors="red", linewidths=2)
    fig.colorbar(im, ax=a, label=name)
    a.set_xlabel("ΔT1 (K)")
    a.set_ylabel("ΔT2 (K)")
    a.set_title(f"{name} over the envelope ({maps.bound})", fontsize=10)
    a.set_label(f"field:{name}")


def _plane(fig: Any, a: Any, maps: FeasibilityMaps) -> None:
    z = maps.plane_lambda_max
    im = a.pcolormesh(
        maps.cmin,
        maps.cmax,
        np.clip(z, 0.0, 2.0),
        shading="auto",
        cmap="RdYlGn_r",
        vmin=0.0,
        vmax=2.0,
    )
    fig.colorbar(im, ax=a, label="λmax(D) (clipped at 2)")
    a.contour(maps.cmin, maps.cmax, z, levels=[1.0], colors="black", linewidths=2)
    a.plot(maps.cmin, 3.0 * maps.cmin, "w--", lw=1.5, label="cmax = 3 cmin (eq. 72)")
    a.plot(maps.cmin, maps.cmin, "k:", lw=1, label="cmax = cmin")
    a.plot(*maps.design, "b*", ms=14, label=f"design [{maps.design[0]:g}, {maps.design[1]:g}]")
    a.set_xlim(maps.cmin[0], maps.cmin[-1])
    a.set_ylim(maps.cmax[0], maps.cmax[-1])
    a.set_xlabel("cmin (J/(kg K))")
    a.set_ylabel("cmax (J/(kg K))")
    a.set_title("feasibility over (cmin, cmax): λmax(D) = 1 black", fontsize=10)
    st.legend(a, [(h, h.get_label()) for h in a.lines], loc="upper left")
    a.set_label("plane")


def _cone(a: Any, c: ConeAt, oth: ConeAt | None) -> None:
    k2top = 3.0 * max(abs(c.k20), abs(oth.k20) if oth else 0.0, 1e-6)
    k2 = np.linspace(0.0, k2top, 400)
    k1min = c.a * k2 + c.b
    k1top = 3.0 * max(abs(c.k10), 1e-6)
    entries: list[tuple[Any, str]] = []
    (h,) = a.plot(k2, k1min, "b-", lw=2)
    entries.append((h, "k1,min(k2)"))
    if math.isfinite(c.A):
        k1max = c.A * k2 + c.B
        (h,) = a.plot(k2, k1max, "r-", lw=2)
        entries.append((h, "k1,max(k2)"))
        top = np.minimum(k1max, k1top)
    else:
        top = np.full_like(k2, k1top)
        a.text(
            0.97,
            0.9,
            "D21 = 0: no k1,max\n(cone unbounded in k1)",
            ha="right",
            transform=a.transAxes,
            fontsize=8,
        )
    ok = (top > k1min) & (k2 >= min(c.k20, k2top))
    h = a.fill_between(k2, k1min, top, where=ok, color="tab:green", alpha=0.25)
    entries.append((h, "admissible (eq. 33)"))
    (h,) = a.plot(c.k20, c.k10, "ko", ms=8)
    entries.append((h, f"k0 = ({c.k10:.4g}, {c.k20:.4g})"))
    if not (c.k10 > 0 and c.k20 > 0):
        a.text(
            0.5,
            0.6,
            "infeasible (eq. 25 fails):\nno positive gains satisfy eq. 22",
            transform=a.transAxes,
            ha="center",
            color="red",
            fontsize=11,
        )
    if oth is not None:
        (h,) = a.plot(k2, oth.a * k2 + oth.b, "c--", lw=1)
        entries.append((h, f"{oth.bound}: k1,min(k2)"))
        if math.isfinite(oth.A):
            (h,) = a.plot(k2, oth.A * k2 + oth.B, "m--", lw=1)
            entries.append((h, f"{oth.bound}: k1,max(k2)"))
        (h,) = a.plot(oth.k20, oth.k10, "kx", ms=9, mew=2)
        entries.append((h, f"{oth.bound}: k0 = ({oth.k10:.4g}, {oth.k20:.4g})"))
    a.set_xlim(0.0, k2top)
    a.set_ylim(min(0.0, 1.2 * c.k10), k1top)
    a.ticklabel_format(axis="both", style="sci", scilimits=(-3, 4))
    a.set_xlabel("k2 (K/s)")
    a.set_ylabel("k1 (K/s)")
    a.set_title(
        f"cone at ΔT = ({c.x[0]:g}, {c.x[1]:g}) K, {c.bound} (D21 = {c.d21:.4g})", fontsize=10
    )
    st.legend(a, entries, loc="lower right")
    a.grid(True, alpha=0.35)
    a.set_label(f"cone:{c.x[0]:g},{c.x[1]:g}")


def map_figure(maps: FeasibilityMaps, *, title: str = "") -> Any:
    """The figure of ``maps`` (a matplotlib Figure): the varying fields, the (cmin, cmax)
    plane, one cone per operating point; the constant fields in the subtitle."""
    plt = st.pyplot()
    varying, constant = field_groups(maps)
    n = len(varying) + 1 + len(maps.cones)
    ncol = 2 if n <= 4 else 3
    nrow = math.ceil(n / ncol)
    fig, axes = plt.subplots(
        nrow, ncol, figsize=(6.0 * ncol, 4.8 * nrow), squeeze=False, layout="constrained"
    )
    flat = list(axes.ravel())
    for a, (name, cmap, z) in zip(flat, varying, strict=False):
        _field(fig, a, maps, name, cmap, z)
    _plane(fig, flat[len(varying)], maps)
    for a, c in zip(flat[len(varying) + 1 :], maps.cones, strict=False):
        _cone(a, c, next((o for o in maps.cones_other if o.x == c.x), None))
    for a in flat[n:]:
        fig.delaxes(a)
    lines = [title] if title else []
    if constant:
        lines.append(
            f"constant over the envelope ΔT1 ∈ [{maps.dT1[0]:g}, {maps.dT1[-1]:g}] K, "
            f"ΔT2 ∈ [{maps.dT2[0]:g}, {maps.dT2[-1]:g}] K ({maps.bound}): " + "; ".join(constant)
        )
    if lines:
        fig.suptitle("\n".join(lines), fontsize=11)
    return fig


def plot_feasibility_map(maps: FeasibilityMaps, path: Path, *, title: str = "") -> Path:
    """:func:`map_figure` written as PNG to ``path``."""
    return st.save(map_figure(maps, title=title), path, dpi=80)


def closed_loop_map_figure(dm: Any, *, title: str = "") -> Any:
    """The design map of ``hil analyze --map --map-sweep N`` (a
    :class:`hil.analysis.robustness.DesignMap`): over (cmin, cmax), the fraction of the
    closed-loop variants (true c over each point's range) that meet the Set II claim,
    and the fraction that diverge, with eq. 72's cmax = 3 cmin."""
    plt = st.pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), layout="constrained")
    for a, z, label, cmap in (
        (axes[0], dm.met, "variants meeting the Set II claim (%)", "RdYlGn"),
        (axes[1], dm.diverged, "variants diverged (%)", "RdYlGn_r"),
    ):
        im = a.pcolormesh(dm.cmin, dm.cmax, 100 * z, shading="nearest", cmap=cmap, vmin=0, vmax=100)
        fig.colorbar(im, ax=a, label=label)
        a.plot(dm.cmin, 3.0 * dm.cmin, "k--", lw=1.5, label="cmax = 3 cmin (eq. 72)")
        a.plot(*dm.design, "b*", ms=14, label=f"design [{dm.design[0]:g}, {dm.design[1]:g}]")
        a.set_xlim(dm.cmin[0], dm.cmin[-1])
        a.set_ylim(dm.cmax[0], dm.cmax[-1])
        a.set_xlabel("cmin (J/(kg K))")
        a.set_ylabel("cmax (J/(kg K))")
        st.legend(a, [(h, h.get_label()) for h in a.lines], loc="lower right")
    fig.suptitle(
        title or f"closed loop at each design, {dm.per_point} true c per point over its range",
        fontsize=11,
    )
    return fig


def plot_closed_loop_map(dm: Any, path: Path, *, title: str = "") -> Path:
    """:func:`closed_loop_map_figure` written as PNG to ``path``."""
    return st.save(closed_loop_map_figure(dm, title=title), path, dpi=80)
