"""The exported kiln FMU as the plant of ``hil up`` on vcan0.

One run: ``hil fmu export`` of paper-set2 (here, in the guest), a scenario that names
the FMU, ``hil up --bus native --speed 2 --duration 60``.  The emulator steps the FMU
(fmpy, pythonfmu) at its tick behind the bus; the metrics of the run (rise time, ΔT2
deviation, final heat) are the built-in plant's offline twin's within the HIL-vs-offline
tolerances of tests/support/closed_loop.py.  ~45 s in the sandbox.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.errors import EXIT_INVALID
from hil.protocol.enums import PlantMode
from tests.support import rigproc
from tests.support.uprun import UpRun, hil_up, need_vcan

ROOT = rigproc.ROOT
SPEED = 2.0  # the sandbox's single CPU (tests/vcan/test_rig.py)
SPAN = 60.0  # s of control: the 150 K step at 10 s, its rise (~19 s) and settling
# HIL vs offline, as in tests/support/closed_loop.py and for its reasons (1 mK quantisation,
# the controller's phase against the plant's tick, the odd overrun); the final heat at
# 60 s is on the transient's tail, so 5 % as in tests/vcan/test_telemetry_isolation.py.
RISE_TOL_S = 0.5
DT2_DEV_TOL_K = 0.05
HEAT_TOL = 0.05


def health(r: UpRun) -> str | None:
    """Why the run says nothing about the plant FMU because the guest was starved."""
    if r.rc == EXIT_INVALID:  # hil up's own verdict: the pace check, or an INVALID run
        report = r.run_dir / "report.json"
        validity = json.loads(report.read_text()).get("validity", {}) if report.exists() else {}
        errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
        reasons = validity.get("reasons") or errors[-1:] or ["exit 6"]
        return "hil up: INVALID: " + "; ".join(reasons)
    if not (r.run_dir / "controller.json").exists():
        return None  # failed otherwise: the test says how
    return rigproc.starved(
        r.summary("emulator"), r.summary("controller"), r.run_dir / "controller.events.jsonl"
    )


@pytest.fixture(scope="module")
def fmu_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[UpRun, str, Path]:
    need_vcan()
    tmp = tmp_path_factory.mktemp("fmu")
    fmu = tmp / "plant" / "kiln.fmu"
    fmu.parent.mkdir()
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "fmu",
            "export",
            "--scenario",
            "paper-set2",
            "-o",
            str(fmu),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    text = (ROOT / "config" / "scenarios" / "paper-set2.toml").read_text()
    scenario = tmp / "scenarios" / "paper-set2-fmu.toml"
    scenario.parent.mkdir()
    scenario.write_text(text.replace("[plant]", '[plant]\nfmu = "../plant/kiln.fmu"', 1))

    def attempt(n: int) -> UpRun:
        return hil_up(
            tmp / f"run{n}", "--scenario", str(scenario), "--no-review", duration=SPAN, speed=SPEED
        )

    up, earlier = rigproc.unstarved(
        attempt, health, "hil up with the plant FMU", lambda r: str(health(r))
    )
    return up, earlier, scenario


@pytest.mark.vcan
def test_hil_up_with_the_exported_fmu_matches_the_built_in_plant(
    fmu_run: tuple[UpRun, str, Path],
) -> None:
    r, earlier, scenario = fmu_run
    es, cs, tr = r.summary("emulator"), r.summary("controller"), r.trace()
    log = (r.run_dir / "emulator.log").read_text()
    assert "plant FMU" in log and "kiln.fmu" in log, log[-2000:]  # the FMU was the plant
    assert "model_error" not in es, es["model_error"]
    origin = rigproc.control_origin(cs)
    window = (tr["t"] >= tr["control_start"]) & (tr["t"] <= origin + SPAN)
    assert np.all(tr["mode"][window] == PlantMode.RUNNING) and es["interlocks"] == 0
    hil = rigproc.trace_metrics(tr, str(scenario), SPAN, origin=origin)
    off = rigproc.offline_metrics("paper-set2", SPAN)  # the built-in plant, one sample late
    keys = ("dT1_rise_time_s", "dT2_max_dev_K", "Tf1_final_W", "Tf2_final_W", "dT1_final_error_K")
    diff = {k: math.nan if hil[k] is None else hil[k] - off[k] for k in keys}
    load = (
        f"emulator skipped {rigproc.skipped_share(es):.0%}, controller "
        f"{rigproc.skipped_share(cs):.0%} of their cycles (other sandboxes running at the "
        f"same time overload the guest CPU){earlier}"
    )
    why = f"FMU plant - built-in offline: {diff}; {load}"
    print(f"\nhil up with the exported FMU, {SPAN:.0f} s: {hil}\n  offline {off}\n  {why}")
    assert not hil["diverged"] and hil["dT1_final_error_K"] < 1.0, why
    assert abs(diff["dT1_rise_time_s"]) <= RISE_TOL_S, why
    assert abs(diff["dT2_max_dev_K"]) <= DT2_DEV_TOL_K, why
    for ch in ("Tf1_final_W", "Tf2_final_W"):
        assert abs(diff[ch]) <= HEAT_TOL * abs(off[ch]), f"{ch}: {why}"
    # Last: hil up's own verdict, that the run was valid (the machine kept real time).
    assert r.rc == 0, f"{health(r) or ''}; {why}; {r.why()}"
