"""The figures a control engineer wants from a run, from traces of the same names as
:data:`hil.simulation.TRACES` (missing traces are left out of the figure)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np


def plot_run(traces: Mapping[str, np.ndarray], path: Path, *, title: str = "") -> Path:
    """Temperatures vs references, commanded vs delivered heat, k1/k2 in their cone
    bounds, and the sliding variables against the boundary layer; written as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = traces["t"]
    has = traces.__contains__
    fig, ax = plt.subplots(4, 1, figsize=(10, 12), sharex=True)
    a = ax[0]
    a.plot(t, traces["x1"], label="ΔT1")
    a.plot(t, traces["x2"], label="ΔT2")
    if has("r1"):
        a.plot(t, traces["r1"], "--", label="ΔT1 ref")
        a.plot(t, traces["r2"], "--", label="ΔT2 ref")
    a.set_ylabel("K above ambient")
    a.legend(loc="best")
    a.grid(True)
    a = ax[1]
    for key, lab, sty in (("u1", "Tf1* commanded", "--"), ("w1", "Tf1 delivered", "-"),
                          ("u2", "Tf2* commanded", "--"), ("w2", "Tf2 delivered", "-")):
        if has(key):
            a.plot(t, np.asarray(traces[key]) / 1e3, sty, label=lab)
    a.set_ylabel("heat flow (kW)")
    a.legend(loc="best")
    a.grid(True)
    a = ax[2]
    if has("k1"):
        a.plot(t, traces["k1"], label="k1")
        a.plot(t, traces["k2"], label="k2")
    if has("k1_min"):
        a.plot(t, traces["k1_min"], ":", label="k1,min(k2)")
        kmax = np.asarray(traces["k1_max"], dtype=float)
        if np.all(np.isfinite(kmax)) and kmax.size and np.nanmax(np.abs(kmax)) < 1e4:
            a.plot(t, kmax, ":", label="k1,max(k2)")
    if has("k20"):
        a.plot(t, traces["k20"], "-.", label="k20")
    a.set_ylabel("gain (K/s)")
    a.legend(loc="best")
    a.grid(True)
    a = ax[3]
    if has("s1"):
        a.plot(t, traces["s1"], label="s1")
        a.plot(t, traces["s2"], label="s2")
        a.set_yscale("symlog", linthresh=1e-3)
    a.set_ylabel("sliding variable (K)")
    a.set_xlabel("simulated time (s)")
    a.legend(loc="best")
    a.grid(True)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
