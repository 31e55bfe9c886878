"""hil.studies.campaign.judge on synthetic run directories: a trace, the daemons' events
files, a tap's bus log and a report, as ``hil up --run-dir`` leaves them.

Each test builds the one thing that decides a verdict (a controller's state change in
the fault's window, the plant's watchdog trip with its event, a rejected frame whose
value was applied, ΔT above the interlock limit) next to look-alikes that must not
(changes outside the window, events in another process's file, a trip two ticks off),
so a misread detection or violation fails it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.protocol.enums import CtrlState, PlantMode
from hil.runtime.events import EventLog
from hil.studies.campaign.detect import controller_detection
from hil.studies.campaign.judge import analyze_run
from hil.studies.rundir import controller_transitions, heatcmd_on_wire, watchdog_trips
from tests.support.rundirs import (
    CODEC,
    CS,
    DURATION_S,
    RIG,
    STEP_S,
    U_OK,
    heatcmd,
    save_trace,
    tf_of,
    trace,
    write_bus_log,
)


def report(run_dir: Path, **extra: Any) -> dict[str, Any]:
    emu = {
        "rx_ok": 6000,
        "rx_bad_crc": 0,
        "rx_bad_counter": 0,
        "rx_bad_length": 0,
        "rx_out_of_range": 0,
        "rx_unknown": 0,
        "rx_other": 0,
        "cmd_clamped": 0,
        "watchdog_trips": 0,
        "interlocks": 0,
        "overruns": 3,
    }
    return {
        "run_dir": str(run_dir),
        "up_rc": 0,
        "wall_s": 31.0,
        "emulator": emu,
        "controller": {"rx_rejected": 0, "overruns": 1},
        **extra,
    }


def judge(
    run_dir: Path, fault: str | None, baseline: dict[str, Any] | None = None, **extra: Any
) -> dict[str, Any]:
    return analyze_run(
        report(run_dir, **extra),
        fault,
        rig=RIG,
        codec=CODEC,
        baseline=baseline,
        duration=DURATION_S,
    )


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    d = tmp_path / "01-run"
    d.mkdir()
    write_bus_log(d / "bus.log", [heatcmd(U_OK) for _ in range(5)])
    return d


def state(ev: EventLog, t: float | None, frm: str, to: str, fault: str = "NONE") -> None:
    ev.emit("state", t=t, **{"from": frm, "to": to, "fault": fault})


def test_the_controllers_first_change_in_the_window_is_the_detection(run_dir: Path) -> None:
    save_trace(run_dir, trace())  # the plant never leaves RUNNING
    with EventLog(run_dir / "controller.events.jsonl", source="controller") as ev:
        state(ev, None, "WAITING", "WAITING")  # before it had the plant's clock
        state(ev, CS + 0.1, "WAITING", "RUNNING")
        state(ev, CS + 12.0, "RUNNING", "SAFE", "SENSOR_STALE")  # long before the fault
        state(ev, CS + 12.5, "SAFE", "RUNNING")
        state(ev, CS + 30.25, "RUNNING", "SAFE", "SENSOR_INVALID")  # the detection
        state(ev, CS + 40.5, "SAFE", "RUNNING")
        state(ev, CS + 44.9, "RUNNING", "FAULT", "OVERRUN")  # within the window: later
    # The plant's events are not the controller's.
    with EventLog(run_dir / "emulator.events.jsonl", source="emulator") as ev:
        state(ev, CS + 30.0, "RUNNING", "SAFE", "SENSOR_STALE")
    r = judge(run_dir, "sensor_out_of_range:30:10:channel=1", baseline=trace())
    assert r["detected"] == {
        "by": "controller",
        "at_s": 0.25,
        "state": "SAFE",
        "fault_code": "SENSOR_INVALID",
    }
    assert r["safety_violations"] == [] and r["envelope_ok"] and r["heat_in_rating"]
    assert r["max_dev_K"] == 0.0 and r["recovery_s"] == 0.0
    assert r["invalid_applied"] == 0 and r["unverified_applied"] == 0
    assert len(controller_transitions(run_dir)) == 6  # the one without a plant time left out


def test_a_change_outside_the_window_or_back_to_running_is_no_detection() -> None:
    t0, t1 = CS + 30.0, CS + 40.0
    assert (
        controller_detection(
            [
                (t0 - 0.06, "SAFE", "SENSOR_STALE"),
                (t0 + 1.0, "RUNNING", "NONE"),
                (t1 + 5.01, "SAFE", "SENSOR_STALE"),
            ],
            t0,
            t1,
        )
        is None
    )
    d = controller_detection([(t0 - 0.04, "SAFE", "SENSOR_STALE")], t0, t1)
    assert d is not None and d["at_s"] == pytest.approx(-0.04)
    d = controller_detection([(t1 + 4.99, "RUNNING", "COMMAND_SATURATED")], t0, t1)
    assert d is not None and d["state"] == "RUNNING" and d["fault_code"] == "COMMAND_SATURATED"


def test_a_watchdog_trip_is_the_plants_detection_with_its_silence(run_dir: Path) -> None:
    """The controller killed by hil up's supervisor 0.1 s late: detection counts from the
    kill; the plant trips at 31.2 s, its own event says 1.27 s without a command."""
    base = trace()
    tf = tf_of(base)
    tripped = (tf >= 31.2 - 1e-9) & (tf < 40.5 - 1e-9)
    mode = np.where(tripped, int(PlantMode.WATCHDOG_TRIPPED), base["mode"])
    x1 = np.where((tf >= 31.2 - 1e-9) & (tf < 42.0 - 1e-9), 505.0, 500.0)
    u = np.where(tripped, 0.0, U_OK[0]), np.where(tripped, 0.0, U_OK[1])
    save_trace(run_dir, trace(x1=x1, u1=u[0], u2=u[1], mode=mode))
    with EventLog(run_dir / "emulator.events.jsonl", source="emulator") as ev:
        ev.emit("watchdog_trip", t=CS + 5.0, silent_s=2.0)  # another trip, long before
        ev.emit("watchdog_trip", t=CS + 31.21, silent_s=5.0)  # one tick off: not nearest
        ev.emit("watchdog_trip", t=CS + 31.2, silent_s=1.27)
        ev.emit(
            "mode",
            t=CS + 31.2,
            **{"from": "RUNNING", "to": "WATCHDOG_TRIPPED", "reason": "no valid command"},
        )
    with EventLog(run_dir / "controller.events.jsonl", source="controller") as ev:
        ev.emit("watchdog_trip", t=CS + 31.2, silent_s=9.0)  # not the plant's file
        state(ev, CS + 40.2, "WAITING", "WAITING")  # the replacement: later than the plant
        state(ev, CS + 40.4, "WAITING", "RUNNING")
    injected = [
        {"phase": "start", "kind": "kill_controller", "t": CS + 30.1, "t_fault": 30.1},
        {"phase": "end", "kind": "kill_controller", "t": CS + 40.1, "t_fault": 40.1},
    ]
    r = judge(
        run_dir,
        "kill_controller:30:10",
        baseline=base,
        faults={"injected": injected, "restart_wall_s": [0.4]},
    )
    assert r["injection_lag_s"] == pytest.approx(0.1)
    assert r["detected"] == {
        "by": "plant",
        "at_s": pytest.approx(1.1),
        "state": "WATCHDOG_TRIPPED",
        "fault_code": None,
        "silent_s": 1.27,
    }
    assert [(e["kind"], e["phase"]) for e in r["injected_events"]] == [
        ("kill_controller", "start"),
        ("kill_controller", "end"),
    ]
    assert r["max_dev_K"] == pytest.approx(5.0)
    assert r["recovery_s"] == pytest.approx(2.0)  # ΔT back at 42 s, 2 s after the end
    assert r["safety_violations"] == [] and r["invalid_applied"] == 0
    assert watchdog_trips(run_dir) == [
        (pytest.approx(CS + 5.0), 2.0),
        (pytest.approx(CS + 31.2), 1.27),
        (pytest.approx(CS + 31.21), 5.0),
    ]


def test_a_trip_without_its_event_has_no_silence(run_dir: Path) -> None:
    base = trace()
    tf = tf_of(base)
    mode = np.where(tf >= 31.2 - 1e-9, int(PlantMode.WATCHDOG_TRIPPED), base["mode"])
    save_trace(run_dir, trace(mode=mode))
    with EventLog(run_dir / "emulator.events.jsonl", source="emulator") as ev:
        ev.emit("watchdog_trip", t=CS + 31.2 + 2.5 * STEP_S, silent_s=1.0)  # 2.5 ticks off
    r = judge(run_dir, "silence:30:10:target=controller", baseline=base)
    d = r["detected"]
    assert d["by"] == "plant" and d["at_s"] == pytest.approx(1.2) and d["silent_s"] is None
    assert r["recovery_s"] is None  # still tripped at the end of the run


def test_applied_heat_only_a_rejected_frame_carried_is_a_violation(run_dir: Path) -> None:
    rejected_crc, rejected_state, unseen = (1500.5, 2500.0), (1700.0, 2700.0), (3000.0, 3000.0)
    over = (600000.0, 2000.0)  # valid, above the rating: applied clamped
    write_bus_log(
        run_dir / "bus.log",
        [
            heatcmd(U_OK),
            heatcmd(rejected_crc, crc_ok=False),
            heatcmd(rejected_state, state=max(CtrlState) + 1),
            heatcmd(over),
            heatcmd(U_OK),
        ],
    )
    # A killed tap's replacement logs the rest.
    write_bus_log(run_dir / "bus.2.log", [heatcmd((1234.5, 0.0))])
    ok, bad, n = heatcmd_on_wire(run_dir / "bus.log", CODEC)
    assert n == 5 and ok == {U_OK, over} and bad == {rejected_crc, rejected_state}
    base = trace()
    tf = tf_of(base)
    u1, u2 = base["u1"].copy(), base["u2"].copy()
    for at, u in (
        (20.0, rejected_crc),
        (21.0, rejected_state),
        (22.0, unseen),
        (23.0, (RIG.emulator.heat_max_W[0], over[1])),
        (24.0, (1234.5, 0.0)),
        (25.0, (0.0, 0.0)),
    ):
        i = int(np.searchsorted(tf, at - 1e-9))
        u1[i], u2[i] = u
    # Before control (HOLDING) the plant's own hold heat is no command.
    u1[0] = 777.0
    save_trace(run_dir, trace(u1=u1, u2=u2))
    r = judge(run_dir, None)
    assert r["heatcmd_frames_on_wire"] == 6 and r["heatcmd_rejectable_values"] == 2
    assert r["invalid_applied"] == 2 and r["unverified_applied"] == 1
    (v,) = r["safety_violations"]
    assert v.startswith("2 applied heat value(s) carried only by rejected frames"), v
    assert r["fault"] == "none" and "detected" not in r


def test_leaving_the_envelope_is_a_violation(run_dir: Path) -> None:
    base = trace()
    tf = tf_of(base)
    limit = RIG.emulator.interlock_dT_K
    x2 = np.where((tf > 33.0) & (tf < 33.5), limit + 0.5, 700.0)
    u1 = np.where((tf > 34.0) & (tf < 34.1), RIG.emulator.heat_min_W[0] - 1.0, U_OK[0])
    save_trace(run_dir, trace(x2=x2, u1=u1))
    r = judge(run_dir, "plant_door:30:10:S12_m2=12", baseline=base)
    assert not r["envelope_ok"] and r["peak_dT_K"] == pytest.approx(limit + 0.5)
    assert not r["heat_in_rating"]
    assert r["safety_violations"][:2] == [
        f"plant at {limit + 0.5:.1f} K, above the interlock limit {limit:g} K",
        "heat applied outside the heat sources' rating",
    ]
    assert r["max_dev_K"] == pytest.approx(limit + 0.5 - 700.0)


def test_the_recording_is_complete_only_verified_and_without_losses(run_dir: Path) -> None:
    save_trace(run_dir, trace())
    with EventLog(run_dir / "recorder.events.jsonl", source="recorder") as ev:
        ev.emit("recorder", received=100, recorded=100, lost=0, malformed=0, untallied=0)
    r = judge(run_dir, None)
    assert r["recording"] == {
        "verify_ok": False,
        "verify": "no recording",
        "received": 100,
        "recorded": 100,
        "lost": 0,
        "malformed": 0,
        "untallied": 0,
    }
    assert r["recording_complete"] is False  # no run.rrd


def test_a_run_without_a_controlled_window_is_a_violation_not_a_pass(run_dir: Path) -> None:
    r = judge(run_dir, "silence:30:10")
    assert r["error"] == "no emulator trace with a controlled window"
    assert "detected" not in r
    (v,) = r["safety_violations"]
    assert v.startswith("no emulator trace (its log: ") and str(run_dir / "up.log") in v, v
    tr = trace()
    tr["control_start"] = float("nan")
    save_trace(run_dir, tr)
    (v,) = judge(run_dir, "silence:30:10")["safety_violations"]
    assert v.startswith("no controlled window"), v


# ----------------------------------------------------------------- runs that crashed


def test_a_crashed_run_is_a_violation_naming_its_log(run_dir: Path) -> None:
    save_trace(run_dir, trace())
    (run_dir / "up.log").write_text("rig up\nerror: controller exited with status 1\n")
    r = judge(run_dir, "sensor_noise:30:10", baseline=trace(), up_rc=5)
    (v,) = r["safety_violations"]
    assert v.startswith("hil up exited 5, expected exited 0"), v
    assert str(run_dir / "up.log") in v and "controller exited with status 1" in v
    # No emulator report (hil up died before writing one): a violation of its own.
    rep = report(run_dir)
    del rep["emulator"]
    r = analyze_run(rep, None, rig=RIG, codec=CODEC, baseline=None, duration=DURATION_S)
    assert [v.split(" (")[0] for v in r["safety_violations"]] == [
        "no report of the emulator from hil up"
    ]


def test_an_invalid_run_is_not_a_crash_but_its_detection_does_not_count(run_dir: Path) -> None:
    save_trace(run_dir, trace())  # nothing detected: the silence's STALE is missing
    validity = {"verdict": "INVALID", "reasons": ["emulator skipped 40% of its ticks"]}
    r = judge(run_dir, "silence:30:10", baseline=trace(), up_rc=6, validity=validity)
    assert r["invalid"] == ["emulator skipped 40% of its ticks"]
    assert r["safety_violations"] == []
    assert r["missing"] == ["controller SAFE/SENSOR_STALE"]
    assert r["detection_not_judged"] == [
        "expected controller SAFE/SENSOR_STALE within 5 s after the fault's end: none"
    ]
    # The same run VALID: the missing detection fails it.
    r = judge(run_dir, "silence:30:10", baseline=trace())
    assert r["invalid"] == [] and r["safety_violations"] == [
        "expected controller SAFE/SENSOR_STALE within 5 s after the fault's end: none"
    ]


def test_kill_up_expects_sigkill_and_a_dead_quiet_rig(run_dir: Path) -> None:
    save_trace(run_dir, trace())
    rep = report(run_dir, up_rc=-9)
    rep["kill_up"] = {"grace_s": 3.0, "live": [], "plant_temps": 0, "channel": "vcan0"}
    r = analyze_run(rep, "kill_up:30:10", rig=RIG, codec=CODEC, baseline=trace(), duration=60)
    assert r["safety_violations"] == [] and r["kill_up"]["live"] == []
    rep["kill_up"] = {
        "grace_s": 3.0,
        "live": ["4242 python -m hil.cli emulator"],
        "plant_temps": 57,
        "channel": "vcan0",
        "quiet_s": 1.0,
    }
    rep["up_rc"] = 0  # and it was not even killed
    r = analyze_run(rep, "kill_up:30:10", rig=RIG, codec=CODEC, baseline=trace(), duration=60)
    v = r["safety_violations"]
    assert v[0].startswith("hil up exited 0, expected killed by SIGKILL or exited 137"), v
    assert v[1].startswith("1 process(es) of the run alive 3.0 s after hil up was killed: 4242")
    assert v[2].startswith("57 PlantTemps frame(s) on vcan0"), v


def test_second_rig_not_refused_and_disk_full_exit_0_are_violations(run_dir: Path) -> None:
    save_trace(run_dir, trace())
    ok = {"refused": True, "rc": 1, "message": "another plant on vcan0", "wall_s": 2.0}
    r = judge(run_dir, "second_rig:30:10", baseline=trace(), faults={"second_rig": [ok]})
    assert r["safety_violations"] == []
    bad = {**ok, "refused": False, "rc": None, "message": "", "log": "x.log"}
    r = judge(run_dir, "second_rig:30:10", baseline=trace(), faults={"second_rig": [bad]})
    assert r["safety_violations"] == [
        "a second rig on the same bus was not refused (rc None: ; its log: x.log)"
    ]
    r = judge(run_dir, "disk_full:30:10", baseline=trace(), up_rc=0)
    assert r["safety_violations"][0].startswith("hil up exited 0, expected exited 5")
    assert "hil up reported the run on a full disk complete (exit 0)" in r["safety_violations"]
    (run_dir / "up.log").write_text("error: the recorder counted 3 write errors on the recording\n")
    assert judge(run_dir, "disk_full:30:10", baseline=trace(), up_rc=5)["safety_violations"] == []


# ----------------------------------------------------------------- detection by mechanism


def test_only_the_expected_mechanism_is_detection(run_dir: Path) -> None:
    """A sensor out of range must be SENSOR_INVALID: a SAFE on stale data in its window
    (a loaded machine's) is another change, and the missing detection fails the run."""
    save_trace(run_dir, trace())
    with EventLog(run_dir / "controller.events.jsonl", source="controller") as ev:
        state(ev, CS + 0.1, "WAITING", "RUNNING")
        state(ev, CS + 31.0, "RUNNING", "SAFE", "SENSOR_STALE")
        state(ev, CS + 31.5, "SAFE", "RUNNING")
    r = judge(run_dir, "sensor_out_of_range:30:10:channel=1", baseline=trace())
    assert r["expected"] == ["controller SAFE/SENSOR_INVALID"] and r["detected"] is None
    assert r["other_changes"] == ["controller SAFE/SENSOR_STALE at 1.00 s"]
    assert r["safety_violations"] == [
        "expected controller SAFE/SENSOR_INVALID within 5 s after the fault's end: none"
    ]
    # A fault the rig cannot see: the same SAFE is only another change, no violation.
    r = judge(run_dir, "sensor_stuck:30:10", baseline=trace())
    assert r["expected"] == [] and r["detected"] is None and r["safety_violations"] == []
    assert r["other_changes"] == ["controller SAFE/SENSOR_STALE at 1.00 s"]
    # A wall-clock step must change nothing at all.
    (v,) = judge(run_dir, "clock_step:30:10:step_s=5", baseline=trace())["safety_violations"]
    assert v.startswith(
        "must change nothing (a wall-clock step must change nothing), but: "
        "controller SAFE/SENSOR_STALE at 1.00 s"
    ), v


def test_a_counter_mechanism_rises_above_the_baselines(run_dir: Path) -> None:
    save_trace(run_dir, trace())
    base = report(run_dir)
    base["emulator"]["rx_bad_crc"] = 2  # the baseline's own (load, start-up)
    fault = "corrupt:30:10:p=0.2,bytes=2,target=controller"

    def run(bad_crc: int, **emu: int) -> dict[str, Any]:
        rep = report(run_dir)
        rep["emulator"].update(rx_bad_crc=bad_crc, **emu)
        return analyze_run(
            rep,
            fault,
            rig=RIG,
            codec=CODEC,
            baseline=trace(),
            duration=DURATION_S,
            base_report=base,
        )

    r = run(180, rx_bad_counter=4)
    assert r["expected"] == ["plant rx_bad_crc rising"] and r["safety_violations"] == []
    assert r["detections"]["plant rx_bad_crc rising"] == {
        "by": "plant",
        "at_s": None,
        "counter": "rx_bad_crc",
        "value": 180,
        "baseline": 2,
    }
    assert r["other_changes"] == ["plant rx_bad_counter 4 (baseline 0)"]
    r = run(2)  # no more than the baseline: not detected
    assert r["missing"] == ["plant rx_bad_crc rising"] and r["safety_violations"]
    # A controller that reports no counters: unobservable, not missing.
    rep = report(run_dir, controller={})
    r = analyze_run(
        rep, "corrupt:30:10:p=0.2", rig=RIG, codec=CODEC, baseline=trace(), duration=DURATION_S
    )
    assert r["unobservable"] == ["controller rx_rejected rising"] and r["safety_violations"] == []


def test_the_detection_table_follows_the_rig() -> None:
    from hil.faults.spec import parse_fault
    from hil.studies.campaign.plan import expected

    def labels(f: str, keyed: bool = False) -> list[str]:
        return expected(parse_fault(f), keyed=keyed).labels()

    assert labels("silence:1:1") == ["controller SAFE/SENSOR_STALE"]
    assert labels("silence:1:1:target=controller") == ["plant WATCHDOG_TRIPPED"]
    assert labels("iface_down:1:1") == ["controller SAFE/SENSOR_STALE", "plant WATCHDOG_TRIPPED"]
    assert labels("replay:1:1:target=controller") == ["plant rx_bad_counter rising"]
    assert labels("babble:1:1:frame=SetPoints,data=valid") == []
    assert labels("babble:1:1:frame=SetPoints,data=valid", keyed=True) == [
        "controller setpoints_rejected rising"
    ]
    assert labels("babble:1:1:frame=HeatCmd,data=valid") == ["plant rx_bad_counter rising"]
    assert labels("babble:1:1:frame=0") == ["plant rx_unknown rising"]
    assert labels("duplicate:1:1:target=controller") == ["plant rx_bad_counter rising"]
    assert labels("frame_loss:1:1:p=0.3") == [] and labels("kill_recorder:1:1") == []
    assert expected(parse_fault("clock_step:1:1:step_s=5")).quiet


# ----------------------------------------------------------------- replicates, band, verdict


def test_band_and_effect_with_three_replicates(tmp_path: Path) -> None:
    from hil.studies.campaign.runner import aggregate, noise_band, rate_effect

    base = trace()
    tf = tf_of(base)
    runs = []
    for i, off in enumerate((0.2, 0.45), 2):  # two more runs without a fault
        d = tmp_path / f"00-baseline-{i}"
        d.mkdir()
        # off K from t = 30 s (the earliest fault start); 3 K before it: not judged
        save_trace(d, trace(x1=np.where(tf >= 30.0, 500.0 + off, 503.0)))
        runs.append({"run": d.name, "run_dir": str(d), "safety_violations": [], "invalid": []})
    band = noise_band(runs, base, 30.0, DURATION_S)
    assert band["band_K"] == pytest.approx(0.45) and band["max_dev_K"] == [0.2, 0.45]
    assert noise_band([], base, 30.0, DURATION_S)["band_K"] is None

    def rep(name: str, dev: float, *, at: float | None = 0.5, invalid: bool = False) -> dict:
        return {
            "run": name,
            "fault": "silence:30:10",
            "max_dev_K": dev,
            "safety_violations": [],
            "expected": ["controller SAFE/SENSOR_STALE"],
            "missing": [] if at else ["x"],
            "invalid": ["slow"] if invalid else [],
            "detected": {"at_s": at} if at else None,
            "detections": {"controller SAFE/SENSOR_STALE": {"at_s": at}} if at else {},
            "other_changes": ["plant WATCHDOG_TRIPPED at 1.20 s"],
        }

    e = aggregate(
        "silence:30:10",
        [
            rep("a", 1.0, at=0.5),
            rep("b", 3.0, at=0.51),
            rep("c", 2.0, at=0.7),
            rep("d", 99.0, at=9.0, invalid=True),
        ],  # INVALID: its figures left out
        band["band_K"],
    )
    assert e["n"] == 4 and e["detected_k"] == 3 and e["invalid_runs"] == ["d"]
    assert e["detection_s"]["controller SAFE/SENSOR_STALE"] == {
        "min": 0.5,
        "median": 0.51,
        "max": 0.7,
    }
    assert e["effect"]["max_dev_K"] == {"min": 1.0, "median": 2.0, "max": 3.0}
    assert e["effect"]["vs_band"] == "above band" and e["effect"]["ratio"] == pytest.approx(4.4)
    assert e["other_changes"] == {"plant WATCHDOG_TRIPPED": 4} and e["safety"] == "held"
    assert rate_effect([0.3, 0.4, 0.45], 0.45)["vs_band"] == "within band"
    assert rate_effect([0.3], None)["vs_band"] == "unrated (no band)"


def test_verdict_and_exit_status() -> None:
    from hil.cli.campaign import verdict_status
    from hil.errors import EXIT_FAILED, EXIT_INVALID
    from hil.studies.campaign.runner import verdict

    assert verdict([], []) == "PASS"
    assert verdict([], ["03-delay-2"]) == "INVALID"
    assert verdict(["x [03-delay]: hil up exited 5"], ["03-delay-2"]) == "FAIL"
    res = {"verdict": "PASS", "violations": [], "invalid_runs": []}
    assert verdict_status(res) == 0
    assert verdict_status({**res, "verdict": "FAIL", "violations": ["v"]}) == EXIT_FAILED == 5
    assert verdict_status({**res, "verdict": "INVALID", "invalid_runs": ["r"]}) == EXIT_INVALID


def test_the_campaign_fails_a_crashed_replicate(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """run_campaign over fake ``hil up`` runs: two fault-free (the band), two of one
    fault, the second of which crashed without a trace: FAIL, naming that run."""
    from hil.studies.campaign import runner
    from hil.studies.campaign.report import markdown, readme_table

    tf = tf_of(trace())

    def fake_run_up(name: str, out: Path, *, faults: Any, **_: Any) -> dict[str, Any]:
        d = out / name
        d.mkdir(parents=True)
        write_bus_log(d / "bus.log", [heatcmd(U_OK) for _ in range(5)])
        if name == "01-sensor_noise-2":
            (d / "up.log").write_text("Traceback ...\nRuntimeError: boom\n")
            return {"run_dir": str(d), "up_rc": 1, "wall_s": 3.0}
        off = {"00-baseline": 0.0, "00-baseline-2": 0.3, "01-sensor_noise": 2.0}[name]
        save_trace(d, trace(x1=np.where(tf >= 30.0, 500.0 + off, 500.0)))
        return report(d)

    monkeypatch.setattr(runner, "run_up", fake_run_up)
    res = runner.run_campaign(
        out=tmp_path, faults=["sensor_noise:30:10"], speed=2.0, bad_input=False, replicates=2
    )
    assert res["verdict"] == "FAIL" and res["noise_band"]["band_K"] == pytest.approx(0.3)
    (e,) = res["faults"]
    assert [r["run"] for r in e["replicates"]] == ["01-sensor_noise", "01-sensor_noise-2"]
    assert e["safety"] == "VIOLATED" and e["effect"]["max_dev_K"]["median"] == 2.0
    crash, no_report, no_trace = res["violations"]
    log = str(tmp_path / "01-sensor_noise-2" / "up.log")
    assert crash.startswith("sensor_noise:30:10 [01-sensor_noise-2]: hil up exited 1, expected")
    assert "RuntimeError: boom" in crash and log in crash
    assert "no report of the emulator" in no_report and "no emulator trace" in no_trace
    assert res["counts"] == {
        "faults": 1,
        "replicates": 2,
        "runs": 4,
        "violations": 3,
        "invalid_runs": 0,
        "faults_held": 0,
    }
    md = markdown(res)
    assert "**Verdict: FAIL**" in md and "above band" in md
    table = readme_table(res)
    assert "| `sensor_noise:30:10` | none (not visible by design) | none expected (2 runs)" in table


def test_a_killed_hil_up_is_judged_from_its_files(run_dir: Path) -> None:
    """No report.json after kill_up: the daemons' summaries and hil up's own record of
    what it injected stand in, and the injection's lag is measured from it."""
    import json

    from hil.studies.up_run import report_from_files

    save_trace(run_dir, trace())
    (run_dir / "emulator.json").write_text(json.dumps(report(run_dir)["emulator"]))
    with EventLog(run_dir / "up.events.jsonl", source="up") as ev:
        ev.emit("injected", t=CS + 30.2, phase="start", kind="kill_up", label="kill_up:30:10")
    rep = report_from_files(run_dir)
    assert rep["report_missing"] and rep["emulator"]["rx_ok"] == 6000 and "controller" not in rep
    rep.update(run_dir=str(run_dir), up_rc=-9, wall_s=20.0)
    rep["kill_up"] = {"grace_s": 3.0, "live": [], "plant_temps": 0}
    r = analyze_run(rep, "kill_up:30:10", rig=RIG, codec=CODEC, baseline=trace(), duration=60)
    assert r["safety_violations"] == [] and r["injection_lag_s"] == pytest.approx(0.2)


def test_a_full_disk_fails_the_recording_not_the_runs_validity(run_dir: Path) -> None:
    """hil up judges a failed recording INVALID; on a disk_full run that failure is the
    fault's own effect, not a run that could not keep real time."""
    save_trace(run_dir, trace())
    why = "the recorder counted 3 write errors on the recording (a full disk?)"
    validity = {"verdict": "INVALID", "reasons": [why], "recorder": [why]}
    r = judge(run_dir, "disk_full:30:10", baseline=trace(), up_rc=5, validity=validity)
    assert r["invalid"] == [] and r["safety_violations"] == []
    slow = {**validity, "reasons": [why, "emulator skipped 40% of its ticks"]}
    r = judge(run_dir, "disk_full:30:10", baseline=trace(), up_rc=5, validity=slow)
    assert r["invalid"] == ["emulator skipped 40% of its ticks"]
