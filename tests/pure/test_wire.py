"""On-wire controller timing (hil.analysis.wire) on synthetic timestamps with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from hil.analysis.wire import command_jitter, sensor_to_command, wire_timing

T = 0.005  # a 100 Hz loop at 2x: 5 ms wall


def test_a_perfect_loop_has_no_jitter_and_a_constant_latency() -> None:
    temps = 1000.0 + T * np.arange(200)
    cmds = temps + 300e-6
    w = wire_timing(cmds, temps, period_s=T)
    assert w.commands == 200 and w.sensors == 200 and w.skipped == 0 and w.stale_commands == 0
    assert w.jitter.max is not None and w.jitter.max < 1e-9
    assert w.latency.p50 == pytest.approx(300e-6, abs=1e-9)
    assert w.latency.max == pytest.approx(300e-6, abs=1e-9)
    assert w.interval_p50_s == pytest.approx(T)


def test_jitter_is_the_deviation_from_the_nominal_period_and_gaps_are_skipped_cycles() -> None:
    cmds = list(T * np.arange(100))
    cmds[50] += 0.001  # one late command: two intervals off by 1 ms
    del cmds[80:83]  # three cycles without a command
    sp, skipped, _ = command_jitter(np.array(cmds), T)
    assert skipped == 3
    assert sp.max == pytest.approx(3 * T, rel=1e-9)  # the gap's interval is 4 T
    assert sp.p50 is not None and sp.p50 < 1e-9
    # p99 over 96 intervals: between the 1 ms deviations and the 15 ms gap
    assert sp.p99 is not None and 0.001 - 1e-9 <= sp.p99 <= 3 * T


def test_latency_is_against_the_newest_sensor_frame_and_silence_is_stale() -> None:
    temps = np.array([0.0, 0.010, 0.020, 0.100])
    cmds = np.array([0.002, 0.013, 0.021, 0.050, 0.0999, 0.101, -0.001])
    sp, stale = sensor_to_command(temps, cmds, stale_after_s=0.02)
    # 0.050 and 0.0999 are 30 ms / 80 ms after the last frame; -0.001 precedes every frame
    assert stale == 3
    assert sp.n == 4
    assert sp.max == pytest.approx(0.003)
    assert sp.p50 == pytest.approx(0.0015)


def test_window_and_order_and_bad_values() -> None:
    rng = np.random.default_rng(1)
    temps = T * np.arange(1000)
    cmds = temps + 200e-6 + rng.uniform(0, 100e-6, temps.size)
    shuffled = rng.permutation(np.concatenate([cmds, [np.nan]]))
    w = wire_timing(shuffled, temps, period_s=T, window=(1.0, 2.0))
    assert w.commands == 200
    assert w.latency.p50 is not None and 200e-6 <= w.latency.p50 <= 300e-6
    assert w.jitter.max is not None and w.jitter.max <= 100e-6 + 1e-9
    d = w.as_dict()
    assert {"jitter_p99_s", "latency_max_s", "skipped", "period_s"} <= set(d)
    with pytest.raises(ValueError, match="period_s"):
        wire_timing(cmds, temps, period_s=0.0)


def test_no_frames_gives_empty_spreads() -> None:
    w = wire_timing([], [], period_s=T)
    assert w.commands == 0 and w.jitter.p99 is None and w.latency.max is None
    assert w.as_dict()["latency_p99_s"] is None
