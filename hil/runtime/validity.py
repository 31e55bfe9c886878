"""Whether a run's figures count: VALID or INVALID, with the reasons (pure).

A rig that cannot keep real time still produces numbers: a loop that skipped most of
its cycles, or went SAFE on stale data the run did not inject, has metrics that say
nothing about the controller.  :func:`judge` compares what the daemons counted with
the rig file's ``[validity]`` bounds (:class:`Bounds`) and says which were exceeded.

Stale episodes and watchdog trips inside a fault's window (its start to its end plus
``fault_recovery_s``) are the fault's own, and so is the plant's watchdog trip after
the controller's stop: those never make a run invalid.  A controller that writes no
events (not the built-in one) is judged from the wire: :func:`wire_episodes` finds its
episodes in the (state, fault code) changes the tap's log shows; what could not be
counted is said in the verdict (``not_counted``), never passed over.

:func:`pace` judges the first seconds of a run from the frames counted on the wire
(``hil up``'s early check), and :func:`sustainable_speed` turns such a count into the
speed-up the machine sustains.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from hil.protocol.enums import CtrlState, FaultCode

VALID = "VALID"
INVALID = "INVALID"
#: The share of the speed-up measured that ``--speed auto`` takes (headroom for the
#: recorder, the tap and a busier moment than the measured one).
AUTO_MARGIN = 0.7


@dataclass(frozen=True)
class Bounds:
    """The ``[validity]`` section of the rig file."""

    max_skipped_share: float = 0.2
    max_stale_episodes: int = 0
    max_watchdog_trips: int = 0
    fault_recovery_s: float = 3.0

    @classmethod
    def of(cls, section: object) -> Bounds:
        """From the rig file's section (any object with these attributes)."""
        return cls(
            **{k: getattr(section, k) for k in cls.__dataclass_fields__ if hasattr(section, k)}
        )


@dataclass(frozen=True)
class Verdict:
    verdict: str
    reasons: tuple[str, ...] = ()
    figures: Mapping[str, Any] = field(default_factory=dict)

    @property
    def valid(self) -> bool:
        return self.verdict == VALID

    def as_dict(self) -> dict[str, Any]:
        return {"verdict": self.verdict, "reasons": list(self.reasons), **dict(self.figures)}


def skipped_share(cycles: int, skipped: int) -> float:
    """Share of a loop's cycles skipped (0 for a loop that never ran)."""
    total = cycles + skipped
    return skipped / total if total > 0 else 0.0


def _inside(t: float, windows: Sequence[tuple[float, float]]) -> bool:
    return any(a <= t <= b for a, b in windows)


@dataclass(frozen=True)
class WireEpisodes:
    """A controller's SAFE episodes as the wire shows them (sim times; None: no time)."""

    stale_at: tuple[float | None, ...]  # SAFE with FaultCode SENSOR_STALE
    unexplained_at: tuple[float | None, ...]  # SAFE, no fault code saying why


def wire_episodes(changes: Iterable[tuple[float, str, str]]) -> WireEpisodes:
    """The SAFE episodes in a controller's (sim time, state, fault code) changes
    (:meth:`hil.recording.buslog.WireLog.transitions`), each at the time it went SAFE.

    An episode is one stretch of SAFE, whatever fault codes its CtrlStatus frames give
    during it (the code may follow the HeatCmd that went SAFE a status period later).
    It is a stale-data episode if one of them is SENSOR_STALE, and unexplained if none
    is other than NONE (a controller that sends no CtrlStatus), except a last stretch
    the log ends in: the controller's SAFE at its stop.  A non-finite time (no
    PlantClock on the wire to map it) is None.
    """
    safe, stale, none = CtrlState.SAFE.name, FaultCode.SENSOR_STALE.name, FaultCode.NONE.name
    stretches: list[tuple[float | None, set[str]]] = []
    inside = False
    for t, state, fault in changes:
        if state != safe:
            inside = False
            continue
        if not inside:
            stretches.append((t if math.isfinite(t) else None, set()))
            inside = True
        stretches[-1][1].add(fault)
    last = len(stretches) - 1 if inside else -1
    return WireEpisodes(
        stale_at=tuple(t for t, codes in stretches if stale in codes),
        unexplained_at=tuple(
            t for i, (t, codes) in enumerate(stretches) if codes <= {none} and i != last
        ),
    )


def judge(
    *,
    loops: Mapping[str, tuple[int, int]],
    stale_at: Iterable[float | None] = (),
    trips_at: Iterable[float | None] = (),
    fault_windows: Iterable[tuple[float, float]] = (),
    control_end: float | None = None,
    bounds: Bounds | None = None,
    extra: Iterable[str] = (),
    stale_from: str | None = None,
    stale_counted: bool = True,
    unexplained_at: Iterable[float | None] = (),
    not_counted: Iterable[str] = (),
) -> Verdict:
    """The verdict on a run.

    ``loops``: each daemon's (cycles run, cycles skipped); ``stale_at``: the sim times
    the controller went SAFE on stale data; ``trips_at``: the plant's watchdog trips;
    ``fault_windows``: (start, end) sim times of the injected faults, on the same clock;
    ``control_end``: where the controller stopped (a trip after it is the stop's own);
    ``extra``: reasons found elsewhere (the recorder's losses), each making it INVALID.
    An event without a time (None) counts against the run.

    ``stale_from`` names where ``stale_at`` was read (a figure); ``stale_counted`` False:
    the episodes could not be counted at all (``stale_episodes`` is None, and
    ``not_counted`` says why); ``unexplained_at``: SAFE episodes whose cause the wire
    does not give (:class:`WireEpisodes`).  Neither makes a run INVALID: they are
    listed in the figures' ``not_counted``, so that a VALID verdict says what it could
    not check.
    """
    b = bounds or Bounds()
    windows = [(a, e + b.fault_recovery_s) for a, e in fault_windows]
    reasons: list[str] = []
    shares = {name: skipped_share(c, s) for name, (c, s) in loops.items()}
    for name, share in shares.items():
        if share > b.max_skipped_share:
            c, s = loops[name]
            reasons.append(
                f"the {name} skipped {share:.0%} of its cycles ({s} skipped, {c} run; "
                f"bound {b.max_skipped_share:.0%}): the machine did not keep real time"
            )
    stale = [t for t in stale_at if t is None or not _inside(t, windows)]
    if len(stale) > b.max_stale_episodes:
        reasons.append(
            f"{len(stale)} stale-data (SAFE) episode(s) outside the injected faults "
            f"(bound {b.max_stale_episodes})"
        )
    end = math.inf if control_end is None else control_end
    trips = [t for t in trips_at if t is None or (not _inside(t, windows) and t < end)]
    if len(trips) > b.max_watchdog_trips:
        reasons.append(
            f"{len(trips)} plant watchdog trip(s) outside the injected faults and the "
            f"controller's stop (bound {b.max_watchdog_trips})"
        )
    reasons.extend(extra)
    notes = list(not_counted)
    unexplained = [t for t in unexplained_at if t is None or (not _inside(t, windows) and t < end)]
    if unexplained:
        notes.append(
            f"{len(unexplained)} SAFE episode(s) outside the injected faults whose cause the "
            "wire does not say (no FaultCode in a CtrlStatus frame): not counted as stale-data "
            "episodes"
        )
    figures = {
        "skipped_share": {k: round(v, 4) for k, v in shares.items()},
        "stale_episodes": len(stale) if stale_counted else None,
        **({"stale_from": stale_from} if stale_from is not None else {}),
        "not_counted": notes,
        "watchdog_trips": len(trips),
        "bounds": {
            "max_skipped_share": b.max_skipped_share,
            "max_stale_episodes": b.max_stale_episodes,
            "max_watchdog_trips": b.max_watchdog_trips,
        },
    }
    return Verdict(INVALID if reasons else VALID, tuple(reasons), figures)


@dataclass(frozen=True)
class Pace:
    """The first seconds of a run, from its frames on the wire."""

    ok: bool
    share: float  # of the loop's cycles that ran (worst of the loops counted)
    sustainable: float  # the speed-up this machine sustains by that count
    message: str = ""


def pace(
    *,
    speed: float,
    counted: Mapping[str, tuple[int, float]],
    period_s: Mapping[str, float],
    max_skipped_share: float,
) -> Pace:
    """Judge a speed-up by the frames counted in its first wall seconds.

    ``counted``: per frame, (frames seen, wall seconds counted); ``period_s``: each
    frame's sim period (one per loop cycle).  A loop that ran fewer than
    ``1 - max_skipped_share`` of its cycles cannot sustain ``speed``.
    """
    shares: dict[str, float] = {}
    for name, (n, wall) in counted.items():
        if wall <= 0:
            continue
        due = wall * speed / period_s[name]
        shares[name] = min(1.0, n / due) if due > 0 else 1.0
    if not shares:
        return Pace(True, 1.0, speed)
    worst_name = min(shares, key=lambda k: shares[k])
    share = shares[worst_name]
    top = sustainable_speed(speed, share)
    if share >= 1.0 - max_skipped_share:
        return Pace(True, share, top)
    return Pace(
        False,
        share,
        top,
        f"this machine cannot sustain --speed {speed:g}: in its first "
        f"{counted[worst_name][1]:.1f} s the loop ran {share:.0%} of its cycles "
        f"({counted[worst_name][0]} {worst_name} frames, "
        f"{counted[worst_name][1] * speed / period_s[worst_name]:.0f} due); it sustains "
        f"about {top:g}x (--speed auto picks it)",
    )


def sustainable_speed(speed: float, share: float, *, margin: float = AUTO_MARGIN) -> float:
    """The speed-up a loop that ran ``share`` of its cycles at ``speed`` sustains, with
    ``margin`` of headroom, rounded down to two significant digits (at least 0.1)."""
    if share >= 0.99:  # it kept up: no measure of how much more it could take
        return speed
    raw = speed * max(share, 0.0) * margin
    if raw <= 0.1:
        return 0.1
    digits = 1 - math.floor(math.log10(raw))
    step = 10.0**-digits
    return round(math.floor(raw / step) * step, max(digits, 0))
