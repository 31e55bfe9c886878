"""hil.runtime.validity: the verdict on a run and the early speed check (pure)."""

from __future__ import annotations

import numpy as np
import pytest

from hil.runtime.validity import INVALID, VALID, Bounds, judge, pace, sustainable_speed


def test_the_over_speed_run_of_the_paper_scenario_is_invalid_with_its_reason() -> None:
    # paper-set2 at --speed 20 in the sandbox: 13,832 cycles skipped against 6,450 run
    v = judge(loops={"emulator": (6450, 13832), "controller": (6400, 13800)})
    assert v.verdict == INVALID and not v.valid
    assert any("emulator skipped 68% of its cycles" in r for r in v.reasons), v.reasons
    assert v.figures["skipped_share"]["emulator"] == pytest.approx(13832 / 20282, abs=1e-4)


def test_a_quiet_run_is_valid() -> None:
    v = judge(
        loops={"emulator": (20000, 300), "controller": (19990, 250)},
        trips_at=[201.0],
        control_end=200.5,
    )
    assert v.verdict == VALID and v.reasons == ()
    assert v.as_dict()["verdict"] == "VALID"


def test_stale_episodes_and_trips_count_outside_the_faults_only() -> None:
    loops = {"emulator": (1000, 0)}
    windows = [(50.0, 55.0)]  # a fault from 50 s to 55 s; recovery 3 s by default
    inside = judge(loops=loops, stale_at=[50.4, 57.9], trips_at=[51.0], fault_windows=windows)
    assert inside.valid, inside.reasons
    outside = judge(loops=loops, stale_at=[58.5], trips_at=[20.0], fault_windows=windows)
    assert not outside.valid
    assert any("1 stale-data (SAFE) episode" in r for r in outside.reasons)
    assert any("1 plant watchdog trip" in r for r in outside.reasons)


def test_the_watchdog_trip_after_the_controllers_stop_is_the_stops_own() -> None:
    assert judge(loops={}, trips_at=[100.2], control_end=100.0).valid
    assert not judge(loops={}, trips_at=[99.0], control_end=100.0).valid
    assert not judge(loops={}, trips_at=[None]).valid  # no time: it counts


def test_bounds_are_the_rig_files_and_extra_reasons_invalidate() -> None:
    loose = Bounds(max_skipped_share=0.9, max_stale_episodes=2)
    assert judge(loops={"emulator": (100, 200)}, stale_at=[1.0, 2.0], bounds=loose).valid
    v = judge(loops={}, extra=["the recorder counted 3 samples lost"])
    assert v.reasons == ("the recorder counted 3 samples lost",)

    class Section:
        max_skipped_share = 0.05
        max_stale_episodes = 1
        max_watchdog_trips = 4
        fault_recovery_s = 1.0
        check_s = 5.0

    assert Bounds.of(Section()) == Bounds(0.05, 1, 4, 1.0)


def test_pace_stops_a_speed_up_the_loops_cannot_keep() -> None:
    periods = {"PlantTemps": 0.01, "HeatCmd": 0.01}
    # at 20x, 5 s: 10,000 cycles due; the plant ran 3,200 of them
    p = pace(
        speed=20.0,
        counted={"PlantTemps": (3200, 5.0), "HeatCmd": (3150, 5.0)},
        period_s=periods,
        max_skipped_share=0.2,
    )
    assert not p.ok
    assert "cannot sustain --speed 20" in p.message and "HeatCmd" in p.message
    assert p.share == pytest.approx(0.315)
    assert p.sustainable == pytest.approx(4.4)  # 20 x 0.315 x 0.7, rounded down
    ok = pace(
        speed=2.0,
        counted={"PlantTemps": (985, 5.0), "HeatCmd": (990, 5.0)},
        period_s=periods,
        max_skipped_share=0.2,
    )
    assert ok.ok and ok.message == ""
    assert pace(speed=2.0, counted={}, period_s=periods, max_skipped_share=0.2).ok


@pytest.mark.parametrize(
    ("speed", "share", "expected"),
    [(10.0, 0.5, 3.5), (50.0, 0.123, 4.3), (8.0, 1.0, 8.0), (2.0, 0.01, 0.1), (40.0, 0.9, 25.0)],
)
def test_sustainable_speed(speed: float, share: float, expected: float) -> None:
    assert sustainable_speed(speed, share) == pytest.approx(expected)


class _Traces:
    """A recording's traces as :mod:`hil.recording.verdict` reads them."""

    def __init__(self, t: np.ndarray, signals: dict[str, np.ndarray], timing: dict | None) -> None:
        self.t, self.signals, self.controller_timing = t, signals, timing

    def get(self, path: str) -> np.ndarray | None:
        return self.signals.get(path)


def _recording(*, drop: float = 0.0, safe_at: float | None = None) -> _Traces:
    t = np.arange(0.0, 100.0, 0.02)  # plant/state at 50 Hz
    if drop:
        t = t[np.random.default_rng(0).random(t.size) >= drop]
    state = np.ones(t.size)
    if safe_at is not None:
        state[(t >= safe_at) & (t < safe_at + 1.0)] = 2  # SAFE for 1 s
    mode = np.ones(t.size)
    return _Traces(
        t,
        {"/controller/state/state": state, "/plant/state/mode": mode},
        {"cycles": 9990.0, "overruns": 10.0},
    )


def test_a_recordings_own_verdict() -> None:
    from hil.faults.spec import parse_faults
    from hil.recording.verdict import recording_validity

    b = Bounds()
    quiet = recording_validity(_recording(), bounds=b, state_rate_hz=50.0)
    assert quiet["verdict"] == VALID, quiet
    starved = recording_validity(_recording(drop=0.5), bounds=b, state_rate_hz=50.0)
    assert starved["verdict"] == INVALID
    assert any("plant skipped" in r for r in starved["reasons"]), starved
    stale = recording_validity(_recording(safe_at=40.0), bounds=b, state_rate_hz=50.0)
    assert stale["verdict"] == INVALID and stale["stale_episodes"] == 1
    injected = recording_validity(
        _recording(safe_at=40.0),
        bounds=b,
        state_rate_hz=50.0,
        faults=parse_faults(["sensor_stuck:39:2"]),
    )
    assert injected["verdict"] == VALID, injected


def test_speed_argument_takes_a_number_or_auto() -> None:
    import argparse

    from hil.rig.pace import AUTO, speed_arg

    assert speed_arg("2.5") == 2.5 and speed_arg("auto") == AUTO and speed_arg(" AUTO") == AUTO
    with pytest.raises(argparse.ArgumentTypeError, match="not a number nor 'auto'"):
        speed_arg("fast")
