"""The emulator's trace of a campaign run on the controlled time axis (what the judge
and the detection read)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.protocol.enums import PlantMode

RUNNING = int(PlantMode.RUNNING)


@dataclass(frozen=True)
class Trace:
    """The emulator's trace on the controlled time axis: ``tf`` = t - control_start."""

    cs: float
    tf: np.ndarray
    x: np.ndarray  # (2, n) ΔT1, ΔT2
    u: np.ndarray  # (2, n) heat applied
    mode: np.ndarray  # PlantMode per tick

    @classmethod
    def of(cls, tr: dict[str, Any]) -> Trace:
        cs = float(tr["control_start"])
        return cls(
            cs,
            tr["t"] - cs,
            np.vstack([tr["x1"], tr["x2"]]),
            np.vstack([tr["u1"], tr["u2"]]),
            tr["mode"],
        )
