"""Controller timing measured on the wire, whoever the controller is (pure).

The inputs are the kernel receive timestamps (wall seconds) of the HeatCmd and the
PlantTemps frames that *one* listener saw (the tap, a benchmark's socket): both sets
carry the same clock and the same receive path, so their differences are what the
bus shows, independent of what a controller says of itself.

- **Command jitter**: each interval between consecutive HeatCmd frames less the
  nominal period (``1 / design.rate_hz / speed`` wall s); p50/p99/max of its
  absolute value.  An interval of more than 1.5 periods is a cycle without a command:
  counted in ``skipped`` (``round(interval / period) - 1`` each).
- **Sensor-to-command latency**: for each HeatCmd, the time since the newest
  PlantTemps before it, i.e. the age of the freshest temperatures the controller
  could have used.  A command whose newest PlantTemps is older than ``stale_after_s``
  (default two periods: the plant fell silent) is counted in ``stale_commands`` and
  left out of the latency.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: An interval longer than this many periods is a skipped cycle, not jitter alone.
SKIP_FACTOR = 1.5


@dataclass(frozen=True)
class Spread:
    """p50, p99 and max of a set of durations (s); None for an empty set."""

    p50: float | None
    p99: float | None
    max: float | None
    n: int

    @classmethod
    def of(cls, x: NDArray[np.float64]) -> Spread:
        if x.size == 0:
            return cls(None, None, None, 0)
        p50, p99 = np.percentile(x, [50.0, 99.0])
        return cls(float(p50), float(p99), float(x.max()), int(x.size))


@dataclass(frozen=True)
class WireTiming:
    """On-wire timing of a controller (see the module docstring); seconds, wall."""

    period_s: float
    commands: int
    sensors: int
    interval_p50_s: float | None
    jitter: Spread
    latency: Spread
    skipped: int
    stale_commands: int

    def as_dict(self) -> dict[str, float | int | None]:
        """Flat keys (``jitter_p99_s``, ``latency_max_s``, ...) for reports and JSON."""
        out: dict[str, float | int | None] = {
            "period_s": self.period_s,
            "commands": self.commands,
            "sensors": self.sensors,
            "interval_p50_s": self.interval_p50_s,
            "skipped": self.skipped,
            "stale_commands": self.stale_commands,
        }
        for name, sp in (("jitter", self.jitter), ("latency", self.latency)):
            for q, v in asdict(sp).items():
                if q != "n":
                    out[f"{name}_{q}_s"] = v
        return out


def _sorted(ts: ArrayLike) -> NDArray[np.float64]:
    a = np.asarray(ts, dtype=np.float64).ravel()
    a = a[np.isfinite(a)]
    return np.sort(a, kind="stable")


def command_jitter(cmd_ts: ArrayLike, period_s: float) -> tuple[Spread, int, float | None]:
    """(|interval - period| spread, skipped cycles, median interval) of HeatCmd times."""
    if not period_s > 0:
        raise ValueError(f"period_s must be > 0, not {period_s}")
    t = _sorted(cmd_ts)
    d = np.diff(t)
    skipped = int(np.sum(np.maximum(np.rint(d[d > SKIP_FACTOR * period_s] / period_s) - 1, 0)))
    median = float(np.median(d)) if d.size else None
    return Spread.of(np.abs(d - period_s)), skipped, median


def sensor_to_command(
    temps_ts: ArrayLike, cmd_ts: ArrayLike, *, stale_after_s: float
) -> tuple[Spread, int]:
    """(latency spread, stale commands): each HeatCmd against the newest PlantTemps at or
    before it; commands with none within ``stale_after_s`` (or none at all) are stale."""
    s, c = _sorted(temps_ts), _sorted(cmd_ts)
    idx = np.searchsorted(s, c, side="right") - 1
    has = idx >= 0
    lat = c[has] - s[idx[has]]
    fresh = lat <= stale_after_s
    stale = int(np.count_nonzero(~has) + np.count_nonzero(~fresh))
    return Spread.of(lat[fresh]), stale


def wire_timing(
    cmd_ts: ArrayLike,
    temps_ts: ArrayLike,
    *,
    period_s: float,
    stale_after_s: float | None = None,
    window: Sequence[float] | None = None,
) -> WireTiming:
    """The on-wire timing of the HeatCmd times ``cmd_ts`` against the nominal
    ``period_s`` and the PlantTemps times ``temps_ts`` (one listener's kernel receive
    timestamps, wall s).  ``window`` (lo, hi): only commands within it (the PlantTemps
    before ``lo`` still count as the first commands' sensors)."""
    c = _sorted(cmd_ts)
    if window is not None:
        lo, hi = window
        c = c[(c >= lo) & (c <= hi)]
    s = _sorted(temps_ts)
    jitter, skipped, median = command_jitter(c, period_s)
    latency, stale = sensor_to_command(
        s, c, stale_after_s=2.0 * period_s if stale_after_s is None else stale_after_s
    )
    n_s = (
        int(s.size)
        if window is None
        else int(np.count_nonzero((s >= window[0]) & (s <= window[1])))
    )
    return WireTiming(
        period_s=float(period_s),
        commands=int(c.size),
        sensors=n_s,
        interval_p50_s=median,
        jitter=jitter,
        latency=latency,
        skipped=skipped,
        stale_commands=stale,
    )
