"""A controller's SAFE episodes from its changes on the wire (hil.runtime.validity), and
what a verdict (``hil up``'s, a recording's) says it did not count; pure."""

from __future__ import annotations

import math

import numpy as np

from hil.runtime.validity import Bounds, judge, wire_episodes


def test_a_safe_stretch_is_one_episode_whatever_its_codes() -> None:
    # the HeatCmd goes SAFE first; its CtrlStatus says why a status period later
    changes = [
        (0.0, "WAITING", "NONE"),
        (1.0, "RUNNING", "NONE"),
        (10.0, "SAFE", "NONE"),
        (10.2, "SAFE", "SENSOR_STALE"),
        (10.6, "RUNNING", "NONE"),
        (20.0, "SAFE", "SENSOR_INVALID"),
        (21.0, "RUNNING", "COMMAND_SATURATED"),
        (30.0, "SAFE", "SENSOR_STALE"),
        (30.5, "RUNNING", "NONE"),
    ]
    ep = wire_episodes(changes)
    assert ep.stale_at == (10.0, 30.0)  # each at the time it went SAFE
    assert ep.unexplained_at == ()  # the SENSOR_INVALID one has its cause


def test_without_fault_codes_safe_is_unexplained_but_the_stop_is_not() -> None:
    changes = [
        (1.0, "RUNNING", "NONE"),
        (10.0, "SAFE", "NONE"),
        (10.5, "RUNNING", "NONE"),
        (math.nan, "SAFE", "NONE"),  # no PlantClock to time it
        (12.0, "RUNNING", "NONE"),
        (60.0, "SAFE", "NONE"),  # the stop: the log ends in it
    ]
    ep = wire_episodes(changes)
    assert ep.stale_at == ()
    assert ep.unexplained_at == (10.0, None)


def test_the_verdict_says_what_it_did_not_count() -> None:
    v = judge(loops={}, stale_counted=False, not_counted=["no tap log"])
    assert v.valid and v.figures["stale_episodes"] is None
    assert v.figures["not_counted"] == ["no tap log"]
    w = judge(loops={}, unexplained_at=[10.0, 51.0, 99.0], fault_windows=[(50.0, 52.0)])
    assert w.valid and len(w.figures["not_counted"]) == 1
    assert w.figures["not_counted"][0].startswith("2 SAFE episode(s) outside the injected")
    assert judge(loops={}).figures["not_counted"] == []
    assert "stale_from" not in judge(loops={}).figures
    assert judge(loops={}, stale_from="x").figures["stale_from"] == "x"


class _NoController:
    """A recording without the built-in controller's telemetry (another controller's)."""

    t = np.arange(0.0, 10.0, 0.02)
    controller_timing = None

    def get(self, path: str) -> np.ndarray | None:
        return np.ones(self.t.size) if path == "/plant/state/mode" else None


def test_a_recording_without_the_controllers_state_says_it_did_not_count_them() -> None:
    from hil.recording.verdict import recording_validity

    v = recording_validity(_NoController(), bounds=Bounds(), state_rate_hz=50.0)
    assert v["verdict"] == "VALID" and v["stale_episodes"] is None
    (note,) = v["not_counted"]
    assert "the recording has no /controller/state/state" in note
