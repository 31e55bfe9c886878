"""A recording's traces under the names of the offline run, so that one figure
(:mod:`hil.reports.figures`) draws a HIL run and its offline twin alike.

The names are those of :data:`hil.analysis.simulation.TRACES`: ``x`` the true ΔT, ``r``
the references, ``u`` the controller's heat commands, ``w`` the delivered heat, ``s``
the sliding variables, ``k`` the gains.  Time starts at the controller's first
controlled cycle, where the offline run's ``t = 0`` is, so that the two share the
scenario's reference times.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from hil.recording.review import CONTROLLER, PLANT, REFERENCE, Traces

#: Offline trace name -> entity path of the recording.
ENTITIES: dict[str, str] = {
    "x1": PLANT + "dT1",
    "x2": PLANT + "dT2",
    "w1": PLANT + "Tf1",
    "w2": PLANT + "Tf2",
    "u1": CONTROLLER + "Tf1_cmd",
    "u2": CONTROLLER + "Tf2_cmd",
    "r1": CONTROLLER + "ref1",
    "r2": CONTROLLER + "ref2",
    "s1": CONTROLLER + "s1",
    "s2": CONTROLLER + "s2",
    "k1": CONTROLLER + "k1",
    "k2": CONTROLLER + "k2",
    "k10": CONTROLLER + "k10",
    "k20": CONTROLLER + "k20",
    "k1_min": CONTROLLER + "k1_min",
    "k1_max": CONTROLLER + "k1_max",
    "sigma": CONTROLLER + "sigma",
}


#: Without the built-in controller's telemetry: the references reviewed from the
#: scenario, the commands the plant applied.
FROM_BUS_AND_PLANT: dict[str, str] = {
    "u1": PLANT + "Tf1_cmd",
    "u2": PLANT + "Tf2_cmd",
    "r1": REFERENCE + "ref1",
    "r2": REFERENCE + "ref2",
}


def run_traces(traces: Traces) -> dict[str, NDArray[np.float64]]:
    """``traces`` (:func:`hil.recording.review.load_traces`, which keeps the controlled
    window) renamed; ``t`` from the window's first sample.  Entities the recording
    lacks are left out."""
    t = np.asarray(traces.t, dtype=float)
    out: dict[str, NDArray[np.float64]] = {"t": t - t[0] if t.size else t}
    for name, entity in ENTITIES.items():
        y = traces.get(entity)
        if y is None and name in FROM_BUS_AND_PLANT:  # another controller: no telemetry
            y = traces.get(FROM_BUS_AND_PLANT[name])
        if y is not None:
            out[name] = np.asarray(y, dtype=float)
    return out
