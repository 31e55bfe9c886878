"""Review: a synthetic recording of a known step gives compute_metrics' answer."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest

from hil.analysis.metrics import METRIC_KEYS, compute_metrics
from hil.cli import review as review_cli
from hil.errors import HilError
from hil.recording.recorder import Recorder
from hil.recording.review import hold, review_recording
from hil.recording.run import open_recording

PLANT_DT = 0.01
CTRL_DT = 0.1
CTRL_OFFSET = 0.003  # the controller's samples fall between the plant's
STEP_T = 5.0
DURATION = 30.0


@pytest.fixture(autouse=True)
def _no_rerun_analytics(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CI", "1")


def ref1_at(t: np.ndarray) -> np.ndarray:
    first_after = CTRL_OFFSET + CTRL_DT * math.ceil((STEP_T - CTRL_OFFSET) / CTRL_DT - 1e-9)
    return np.where(t >= first_after - 1e-9, 10.0, 0.0)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, np.ndarray]]:
    """A recording of a first-order step response plus the true arrays behind it."""
    path = tmp_path_factory.mktemp("review") / "step.rrd"
    t = np.round(np.arange(0.0, DURATION, PLANT_DT), 9)
    tc = np.round(np.arange(CTRL_OFFSET, DURATION, CTRL_DT), 9)
    r1 = ref1_at(t)
    tau = 3.0
    x1 = np.where(t >= STEP_T, 10.0 * 1.08 * (1 - np.exp(-(t - STEP_T) / tau)), 0.0)
    x1 = np.where(t >= STEP_T + 12, 10.0 + 0.8 * np.exp(-(t - STEP_T - 12)), x1)
    x2 = 0.3 * np.sin(t / 4.0)
    tf1, tf2 = 100.0 + 5.0 * x1, 50.0 + x2
    rec = open_recording(path)
    r = Recorder(rec, rig="kiln")
    for i, ti in enumerate(t):
        r.on_sample(
            "kiln-hil/kiln/plant/state",
            json.dumps(
                {
                    "t": ti,
                    "seq": i,
                    "dT1": x1[i],
                    "dT2": x2[i],
                    "Tf1": tf1[i],
                    "Tf2": tf2[i],
                    "Tf1_cmd": tf1[i],
                    "Tf2_cmd": tf2[i],
                }
            ).encode(),
        )
    for i, ti in enumerate(tc):
        r.on_sample(
            "kiln-hil/kiln/controller/state",
            json.dumps(
                {
                    "t": ti,
                    "seq": i,
                    "ref1": float(ref1_at(np.array([ti]))[0]),
                    "ref2": 0.0,
                    "k1": 1.0,
                    "k2": 1.0,
                    "k1_min": 0.5,
                    "k1_max": 2.0,
                    "k20": 1.0,
                }
            ).encode(),
        )
        if i % 100 == 0:
            r.pump()
            r.flush()
    r.finish()
    rec.flush()
    rec.disconnect()
    truth = {
        "t": t,
        "x1": x1,
        "x2": x2,
        "r1": r1,
        "r2": np.zeros_like(t),
        "tf1": tf1,
        "tf2": tf2,
        "n_ctrl": np.array(tc.size),
    }
    return path, truth


def test_review_matches_compute_metrics(synthetic: tuple[Path, dict[str, np.ndarray]]) -> None:
    path, a = synthetic
    expected = compute_metrics(a["t"], a["x1"], a["x2"], a["r1"], a["r2"], a["tf1"], a["tf2"])
    got = review_recording(path)
    assert set(METRIC_KEYS) <= set(got)
    assert expected["dT1_rise_time_s"] is not None and expected["dT1_settling_time_s"] is not None
    for k in METRIC_KEYS:
        if isinstance(expected[k], float):
            assert got[k] == pytest.approx(expected[k], rel=1e-9, abs=1e-9), k
        else:
            assert got[k] == expected[k], k
    assert got["samples"]["/plant/state/dT1"] == a["t"].size
    assert got["samples"]["/controller/state/ref1"] == int(a["n_ctrl"])
    assert got["duration_s"] == pytest.approx(a["t"][-1])


def test_hold_is_zero_order() -> None:
    src = (np.array([1.0, 2.0, 3.0]), np.array([10.0, 20.0, 30.0]))
    assert list(hold(src, np.array([0.0, 1.0, 1.5, 2.0, 9.0]))) == [10, 10, 10, 20, 30]


def run_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    review_cli.add_parser(parser.add_subparsers())
    args = parser.parse_args(["review", *argv])
    return args.func(args)


def test_cli_json_and_plot(
    synthetic: tuple[Path, dict[str, np.ndarray]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    path, _ = synthetic
    png = tmp_path / "review.png"
    assert run_cli([str(path), "--json", "--plot", str(png)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {*METRIC_KEYS, "samples", "duration_s", "validity"}
    assert out["validity"]["verdict"] == "VALID", out["validity"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert run_cli([str(path)]) == 0
    assert "dT1_rise_time_s" in capsys.readouterr().out


def test_review_of_missing_or_empty_recording(tmp_path: Path) -> None:
    with pytest.raises(HilError, match="no such recording"):
        review_recording(tmp_path / "nope.rrd")
    empty = tmp_path / "empty.rrd"
    rec = open_recording(empty)
    rec.flush()
    rec.disconnect()
    with pytest.raises(HilError, match=r"no samples|sim_time"):
        review_recording(empty)
