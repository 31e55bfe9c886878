"""The verdict on a run whose controller is not the built-in one: its stale-data
episodes counted from the tap's log, or said not to be counted.

Expected behaviour (docs/controllers.md, "How it is judged"): a controller started with
``--controller embedded`` or ``--controller-cmd`` writes no events, so ``hil up``'s
verdict reads its (state, fault code) changes from the tap's ``bus.log``; a SAFE with
FaultCode SENSOR_STALE outside the fault windows makes the run INVALID as the built-in
controller's would.  A run without a tap log is VALID only with a ``not_counted`` note
saying the episodes were not counted, and a SAFE whose cause the wire does not give (a
controller that sends no CtrlStatus) is listed there too.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import can
import pytest

from hil.config.schema import load_rig
from hil.faults.spec import parse_faults
from hil.protocol.codec import Codec
from hil.protocol.enums import CtrlState, FaultCode
from hil.rig.report import judge_run, render_report

CODEC = Codec()
T0_WALL = 1000.0  # the log's first kernel timestamp; the plant's clock is wall - T0_WALL
PERIOD = 0.01  # HeatCmd and PlantTemps, sim s (speed 1)
CONTROL_START = 0.5
SAFE_FROM, SAFE_TO = 10.0, 10.5  # the SAFE episode (sim s)
STATUS_REST = {"Flags": 0, "FeasMargin": 0.0, "Sigma": 1.0, "Eps": 0.0}  # CtrlStatus' others
END = 20.0  # the log's last frame: the controller's SAFE at its stop from END - 0.05


def _state(t: float, safe: bool, kill: tuple[float, float] | None) -> CtrlState:
    if t < CONTROL_START:
        return CtrlState.WAITING
    if (safe and SAFE_FROM <= t < SAFE_TO) or t >= END - 0.05:
        return CtrlState.SAFE
    if kill is not None and kill[0] + 0.3 <= t < kill[1] + 0.2:  # stale 0.3 s after it died
        return CtrlState.SAFE
    return CtrlState.RUNNING


def write_log(
    path: Path, *, status: bool = True, safe: bool = True, kill: tuple[float, float] | None = None
) -> None:
    """A tap log of a controller: PlantClock and (with ``status``) CtrlStatus every 10th
    period, HeatCmd 300 us after each PlantTemps; with ``safe``, SAFE on stale data from
    SAFE_FROM.  ``kill`` (from, to): the plant is silent then, and its replacement's
    clock starts from 0; the controller is SAFE on stale data meanwhile."""
    enc = {n: CODEC.encoder(n) for n in ("PlantTemps", "HeatCmd", "PlantClock", "CtrlStatus")}
    with can.Logger(str(path)) as log:
        for i in range(round(END / PERIOD) + 1):
            t = i * PERIOD
            st = _state(t, safe, kill)
            msgs = []
            if kill is None or not kill[0] <= t < kill[1]:
                sim = t if kill is None or t < kill[0] else t - kill[1]
                msgs.append((t, enc["PlantTemps"].encode(SensorStatus=0, dT1=500.0, dT2=700.0)))
                if i % 10 == 0:
                    msgs.append(
                        (t, enc["PlantClock"].encode(ClockFlags=0, SimTime=sim, RxRejected=0))
                    )
            msgs.append(
                (t + 3e-4, enc["HeatCmd"].encode(CtrlState=int(st), Tf1_cmd=1e3, Tf2_cmd=0.0))
            )
            if status and i % 10 == 5:
                stale = st is CtrlState.SAFE and t < END - 0.05
                code = FaultCode.SENSOR_STALE if stale else FaultCode.NONE
                sigs = {"State": int(st), "FaultCode": int(code), **STATUS_REST}
                msgs.append((t + 4e-4, enc["CtrlStatus"].encode(**sigs)))
            for ts, m in msgs:
                m.timestamp = T0_WALL + ts
                log.on_message_received(m)


def report_of(kind: str) -> dict[str, Any]:
    """What ``hil up`` leaves for the judge of a quiet run of controller ``kind``."""
    return {
        "controller_kind": kind,
        "emulator": {"cycles": 2000, "overruns": 0, "control_start": CONTROL_START},
        "exit_codes": {"emulator": 0, "controller": 0, "tap": 0},
    }


def verdict(run_dir: Path, kind: str, faults: str = "") -> tuple[dict[str, Any], dict[str, Any]]:
    report = report_of(kind)
    v = judge_run(
        report,
        run_dir,
        bounds=load_rig().validity,
        faults=parse_faults([faults] if faults else []),
        duration=END - CONTROL_START,
        dbc="dbc/kiln_hil.dbc",
    )
    return v, report


@pytest.fixture(scope="module")
def with_status(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("with-status")
    write_log(d / "bus.log")
    return d


@pytest.mark.parametrize("kind", ["cmd", "embedded"])
def test_a_stale_episode_on_the_wire_makes_the_run_invalid(with_status: Path, kind: str) -> None:
    v, report = verdict(with_status, kind)
    assert v["verdict"] == "INVALID", v
    assert v["stale_episodes"] == 1 and v["stale_from"] == "the tap's log (bus.log)"
    assert "1 stale-data (SAFE) episode(s) outside the injected faults" in v["reasons"][0]
    assert v["not_counted"] == []  # the stop's SAFE is not an episode
    assert render_report(report, as_json=False).startswith("run INVALID: 1 stale-data")


def test_the_same_episode_inside_a_fault_is_the_faults_own(with_status: Path) -> None:
    # 9 s after the control start for 1 s: 9.5 s to 10.5 s, plus the recovery
    v, _ = verdict(with_status, "cmd", "sensor_stuck:9:1")
    assert v["verdict"] == "VALID" and v["stale_episodes"] == 0, v


def test_the_builtin_controller_is_still_judged_by_its_events(with_status: Path) -> None:
    # no controller.events.jsonl here: the built-in controller's episodes are its events
    v, _ = verdict(with_status, "builtin")
    assert v["verdict"] == "VALID" and v["stale_from"] == "controller events", v


def test_without_a_tap_log_the_verdict_says_they_were_not_counted(tmp_path: Path) -> None:
    v, report = verdict(tmp_path, "embedded")
    assert v["verdict"] == "VALID" and v["stale_episodes"] is None and "stale_from" not in v
    (note,) = v["not_counted"]
    assert note.startswith("stale-data episodes of the C controller (--controller embedded)")
    assert "no tap log" in note
    assert f"  not counted: {note}" in render_report(report, as_json=False).splitlines()


def test_a_safe_without_a_fault_code_is_said_not_to_be_counted(tmp_path: Path) -> None:
    write_log(tmp_path / "bus.log", status=False)
    v, _ = verdict(tmp_path, "cmd")
    assert v["verdict"] == "VALID" and v["stale_episodes"] == 0, v
    (note,) = v["not_counted"]
    assert note.startswith("1 SAFE episode(s) outside the injected faults whose cause")


def test_a_restarted_plants_new_clock_does_not_move_the_episode_out_of_its_fault(
    tmp_path: Path,
) -> None:
    # the plant killed at 10 s for 5 s: the controller's SAFE at 10.3 s (wall) lies in
    # the fault's window on the old clock, not between the old clock and the new one
    write_log(tmp_path / "bus.log", safe=False, kill=(10.0, 15.0))
    v, _ = verdict(tmp_path, "embedded", "kill_emulator:9.5:5")
    assert v["verdict"] == "VALID" and v["stale_episodes"] == 0, v
    v, _ = verdict(tmp_path, "embedded")
    assert v["verdict"] == "INVALID" and v["stale_episodes"] == 1, v
