"""A recording's own verdict: VALID or INVALID, judged from what the recording holds.

``hil review`` has no run directory, only the ``.rrd``.  The recording has what the
verdict needs (:func:`hil.runtime.validity.judge`): the controller's ``timing`` stream
(its cycles and skipped cycles), the plant's ``state`` samples (one per publishing
tick that ran, so their count says how many of its ticks the plant ran), the
controller's state (its SAFE episodes) and the plant's mode (its watchdog trips).  The
faults' windows come from the scenario's ``[[faults]]`` when it is given; faults given
on ``hil up``'s command line are not in the recording, so their episodes count here
(``hil up``'s report has the run's verdict with them).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, Protocol

import numpy as np

from hil.runtime.validity import Bounds, judge


class Traces(Protocol):
    """What of :class:`hil.recording.review.Traces` the verdict reads."""

    @property
    def t(self) -> np.ndarray: ...

    @property
    def controller_timing(self) -> dict[str, float] | None: ...

    def get(self, path: str) -> np.ndarray | None: ...


CONTROLLER_STATE = "/controller/state/state"
PLANT_MODE = "/plant/state/mode"
_RUNNING, _SAFE = 1, 2  # CtrlState
_WATCHDOG = 2  # PlantMode.WATCHDOG_TRIPPED


def _entries(t: np.ndarray, v: np.ndarray | None, into: int, *, after: int | None) -> list[float]:
    """Times where ``v`` becomes ``into`` (from ``after``, if given) on the time base ``t``."""
    if v is None or v.size < 2:
        return []
    prev, cur = v[:-1], v[1:]
    hit = (cur == into) & (prev != into)
    if after is not None:
        hit &= prev == after
    return [float(x) for x in t[1:][hit]]


def recording_validity(
    traces: Traces,
    *,
    bounds: Bounds | None = None,
    state_rate_hz: float | None = None,
    faults: Iterable[Any] = (),
) -> dict[str, Any]:
    """The verdict on the recorded run (:meth:`hil.runtime.validity.Verdict.as_dict`)."""
    if bounds is None or state_rate_hz is None:
        from hil.config.schema import load_rig

        rig = load_rig()
        bounds = bounds or Bounds.of(rig.validity)
        state_rate_hz = state_rate_hz or rig.telemetry.state_rate_hz
    t = traces.t
    loops: dict[str, tuple[int, int]] = {}
    timing = traces.controller_timing or {}
    if "cycles" in timing and "overruns" in timing:
        loops["controller"] = (int(timing["cycles"]), int(timing["overruns"]))
    span = float(t[-1] - t[0]) if t.size > 1 else 0.0
    if span > 0:
        due = round(span * state_rate_hz) + 1
        ran = min(int(t.size), due)
        loops["plant"] = (ran, due - ran)
    state = traces.get(CONTROLLER_STATE)
    t0 = None
    if state is not None and np.any(state == _RUNNING):
        t0 = float(t[np.argmax(state == _RUNNING)])
    windows = []
    if t0 is not None:
        for f in faults:
            start = t0 + float(getattr(f, "start_s", 0.0))
            windows.append((start, start + float(getattr(f, "duration_s", 0.0))))
    verdict = judge(
        loops=loops,
        stale_at=_entries(t, state, _SAFE, after=_RUNNING),
        trips_at=_entries(t, traces.get(PLANT_MODE), _WATCHDOG, after=None),
        fault_windows=windows,
        control_end=float(t[-1]) if t.size else None,
        bounds=bounds,
        stale_from=CONTROLLER_STATE,
        stale_counted=state is not None,
        not_counted=()
        if state is not None
        else (
            f"stale-data episodes: not counted, the recording has no {CONTROLLER_STATE} "
            "(a controller that is not the built-in one; hil up's report has them)",
        ),
    )
    return verdict.as_dict()
