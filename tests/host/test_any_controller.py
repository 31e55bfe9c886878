"""Any controller on the rig, judged from the wire: the parts that need no CAN.

The options and their bad input, a controller of the user's that exits at once
(stand-in processes), the tap's log and the tap's own on-wire timing on synthetic
frames, the review of a recording without the built-in controller's telemetry, and the
campaign's handling of faults the built-in controller injects itself.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from hil.analysis.metrics import METRIC_KEYS, compute_metrics
from hil.analysis.wire import wire_timing
from hil.config.schema import load_scenario
from hil.errors import ConfigError, HilError
from hil.protocol.codec import Codec
from hil.protocol.enums import CtrlState, FaultCode, PlantMode
from hil.recording.buslog import read_bus_log
from hil.rig.commands import CONTROLLER_ENV, controller_cmd_argv, controller_env
from hil.rig.supervisor import Child, ChildFailed, Supervisor
from hil.rig.up import start_foreign
from hil.runtime.tap import Tap
from hil.studies.campaign.detect import controller_changes
from hil.studies.campaign.runner import controller_faults

PY = sys.executable
PERIOD = 0.005  # 100 Hz at 2x, wall s


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["up", "--controller-cmd", "no-such-ctl --x"], "no program 'no-such-ctl' on PATH"),
        (["up", "--controller-cmd", "./no/such/ctl"], "no program ./no/such/ctl"),
        (["up", "--controller-cmd", "true", "--controller", "none"], "give one of them"),
        (["up", "--controller", "none", "--fault", "kill_controller:5:1"], "no controller to kill"),
        (["campaign", "--controller", "none", "--no-bad-input"], "needs a controller"),
        (["soak", "--controller-cmd", "no-such-ctl"], "no program 'no-such-ctl'"),
    ],
)
def test_bad_controller_options_are_refused_before_anything_starts(
    argv: list[str], says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from hil.cli import main

    assert main(argv) == 3
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith("error: ") and says in last


def test_the_controller_environment_and_command(tmp_path: Path) -> None:
    prog = tmp_path / "ctl.sh"
    prog.write_text("#!/bin/sh\nexit 0\n")
    with pytest.raises(ConfigError, match="not executable"):
        controller_cmd_argv(str(prog))
    prog.chmod(0o755)
    assert controller_cmd_argv(f"'{prog}' --gain 2") == [str(prog.absolute()), "--gain", "2"]
    link = tmp_path / "venv-python"
    link.symlink_to(sys.executable)
    assert controller_cmd_argv(f"{link} -V") == [str(link), "-V"]  # a venv's link kept
    assert controller_cmd_argv("python3 -c pass")[0].endswith("python3")
    env = controller_env(
        channel="vcan0",
        interface="socketcan",
        speed=2.0,
        scenario=Path("config/scenarios/paper-set2.toml"),
        dbc=Path("dbc/kiln_hil.dbc"),
        rig_file=Path("config/rig.toml"),
        duration=30.0,
        ready_file=tmp_path / "controller.ready",
    )
    assert set(CONTROLLER_ENV) <= set(env)
    assert env["KILN_HIL_SPEED"] == "2" and env["KILN_HIL_DURATION_S"] == "30"
    for k in ("KILN_HIL_SCENARIO", "KILN_HIL_DBC", "KILN_HIL_RIG"):
        assert Path(env[k]).is_absolute() and Path(env[k]).exists(), k


SERVE = (
    "import pathlib, signal, sys, time\n"
    "signal.signal(signal.SIGTERM, lambda *a: sys.exit(143))\n"
    "pathlib.Path(READY).write_text('x')\n"
    "while True: time.sleep(0.05)\n"
)


def stand_in(tmp: Path, name: str, code: str) -> Child:
    return Child(name, [PY, "-c", code.replace("READY", repr(str(tmp / f"{name}.ready")))], tmp)


def test_a_controller_that_exits_at_once_is_named_and_one_that_lives_is_started(
    tmp_path: Path,
) -> None:
    sup = Supervisor(tmp_path, grace=5)
    em = stand_in(tmp_path, "emulator", SERVE)
    dead = Child("controller", [PY, "-c", "print('no bus here'); raise SystemExit(7)"], tmp_path)
    with pytest.raises(
        ChildFailed,
        match=r"(?s)--controller-cmd 'ctl'\) exited with status 7 as it started.*no bus",
    ):
        start_foreign(sup, em, dead, label="the controller (--controller-cmd 'ctl')")
    sup.stop_all()
    sup = Supervisor(tmp_path, grace=5)
    em = stand_in(tmp_path, "emulator", SERVE)
    live = Child("controller", [PY, "-c", "import time; time.sleep(30)"], tmp_path)
    start_foreign(sup, em, live, label="x")  # no ready file of its own: hil up writes it
    assert live.ready_file.exists() and live.returncode is None
    assert sup.stop_all(order=["controller", "emulator"])["emulator"] == 143


def synthetic_log(path: Path, codec: Codec) -> dict[str, np.ndarray]:
    """A tap log: PlantTemps every PERIOD, a HeatCmd 300 us after each (WAITING, then
    RUNNING, a SAFE episode), PlantClock every 10th tick, CtrlStatus with a fault."""
    enc = {n: codec.encoder(n) for n in ("PlantTemps", "HeatCmd", "PlantClock", "CtrlStatus")}
    t0 = 1000.0
    temps, cmds = [], []
    with can.Logger(str(path)) as log:
        for i in range(400):
            t = t0 + i * PERIOD
            msgs = []
            if i % 10 == 0:
                msgs.append(
                    (t, enc["PlantClock"].encode(ClockFlags=0, SimTime=i * 0.01, RxRejected=0))
                )
            msgs.append((t, enc["PlantTemps"].encode(SensorStatus=0, dT1=500.0, dT2=700.0)))
            temps.append(t)
            state = (
                CtrlState.WAITING
                if i < 50
                else CtrlState.SAFE
                if 200 <= i < 220
                else CtrlState.RUNNING
            )
            if i != 300:  # one cycle without a command
                tc = t + 300e-6
                msgs.append(
                    (tc, enc["HeatCmd"].encode(CtrlState=int(state), Tf1_cmd=1e3, Tf2_cmd=0.0))
                )
                cmds.append(tc)
            if i % 10 == 5:
                fault = FaultCode.SENSOR_STALE if state is CtrlState.SAFE else FaultCode.NONE
                msgs.append(
                    (
                        t + 400e-6,
                        enc["CtrlStatus"].encode(
                            State=int(state),
                            Flags=0,
                            FaultCode=int(fault),
                            FeasMargin=0.0,
                            Sigma=1.0,
                            Eps=0.0,
                        ),
                    )
                )
            for ts, m in msgs:
                m.timestamp = ts
                log.on_message_received(m)
        bad = enc["HeatCmd"].encode(CtrlState=1, Tf1_cmd=0.0, Tf2_cmd=0.0)
        bad.data[0] ^= 0xFF  # a wrong CRC: not the controller's
        bad.timestamp = t0 + 0.1001
        log.on_message_received(bad)
    return {"temps": np.array(temps), "cmds": np.array(cmds)}


def test_the_taps_log_gives_the_wire_timing_and_the_controllers_decisions(tmp_path: Path) -> None:
    codec = Codec()
    truth = synthetic_log(tmp_path / "bus.log", codec)
    wl = read_bus_log([tmp_path / "bus.log", tmp_path / "bus.2.log"], codec)
    assert wl.cmd_ts.size == truth["cmds"].size  # the bad-CRC frame is not counted
    lo, hi = wl.controlled() or (0.0, 0.0)
    w = wl.timing(PERIOD)
    want = wire_timing(truth["cmds"], truth["temps"], period_s=PERIOD, window=(lo, hi))
    assert w == want
    assert w.skipped == 1 and w.latency.max == pytest.approx(300e-6, abs=2e-6)
    trans = wl.transitions()
    states = [(s, f) for _, s, f in trans]
    assert states[:2] == [("WAITING", "NONE"), ("RUNNING", "NONE")]
    # the HeatCmd that went SAFE and the CtrlStatus saying why just after it: one change
    assert ("SAFE", "SENSOR_STALE") in states and ("SAFE", "NONE") not in states
    t_safe = next(t for t, s, _ in trans if s == "SAFE")
    assert t_safe == pytest.approx(200 * 0.01 * 0 + 200 * PERIOD * 2, abs=0.011)  # plant clock
    (tmp_path / "report.json").write_text("{}")
    assert controller_changes({"controller_kind": "cmd"}, tmp_path, codec) == trans


class Sink:
    def __init__(self) -> None:
        self.samples: list[tuple[str, float, dict]] = []

    def publish(self, stream: str, t: float, **fields: object) -> None:
        self.samples.append((stream, t, fields))


def test_the_tap_measures_the_wire_itself(tmp_path: Path) -> None:
    codec = Codec()
    truth = synthetic_log(tmp_path / "bus.log", codec)
    sink = Sink()
    tap = Tap(codec, sink, speed=2.0, cmd_period_s=0.01)
    for msg in can.LogReader(str(tmp_path / "bus.log")):
        tap.on_message_received(msg)
    tap.publish_wire()
    s = tap.summary()["wire"]
    assert isinstance(s, dict)
    run = truth["cmds"][50:]  # from the first RUNNING command on
    want = wire_timing(run, truth["temps"], period_s=PERIOD).as_dict()
    assert s["commands"] == want["commands"] == run.size
    assert s["jitter_max_s"] == pytest.approx(want["jitter_max_s"])
    assert s["latency_p99_s"] == pytest.approx(want["latency_p99_s"])
    wire = [f for stream, _, f in sink.samples if stream == "wire"]
    assert wire and wire[-1]["commands"] == run.size


@pytest.fixture(scope="module")
def plant_only_rrd(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, np.ndarray]]:
    """A recording of a run by some other controller: plant, tap and wire, nothing of
    the built-in controller."""
    from hil.recording.recorder import Recorder
    from hil.recording.run import open_recording

    path = tmp_path_factory.mktemp("plant_only") / "run.rrd"
    dt, hold_s, run_s = 0.02, 2.0, 40.0
    t = np.round(np.arange(0.0, hold_s + run_s, dt), 9)
    tau = np.clip(t - hold_s, 0.0, None)
    x1 = np.where(tau >= 10.0, 500.0 + 150.0 * (1 - np.exp(-(tau - 10.0) / 4.0)), 500.0)
    x2 = 700.0 + 0.5 * np.sin(t)
    w1, w2 = 7e4 + 100 * x1 - 5e4, 3e4 + 0 * x2
    mode = np.where(t >= hold_s, int(PlantMode.RUNNING), int(PlantMode.HOLDING))
    rec = open_recording(path)
    r = Recorder(rec, rig="kiln")
    for i, ti in enumerate(t):
        fields = {
            "dT1": x1[i],
            "dT2": x2[i],
            "Tf1": w1[i],
            "Tf2": w2[i],
            "Tf1_cmd": w1[i],
            "Tf2_cmd": w2[i],
            "mode": int(mode[i]),
        }
        r.on_sample("kiln-hil/kiln/plant/state", json.dumps({"t": ti, "seq": i, **fields}).encode())
        if i % 5 == 0:
            st = int(CtrlState.RUNNING if ti >= hold_s else CtrlState.WAITING)
            r.on_sample(
                "kiln-hil/kiln/bus/HeatCmd",
                json.dumps({"t": ti, "seq": i // 5, "CtrlState": st}).encode(),
            )
    wire = {
        "commands": 4000,
        "jitter_p99_s": 2e-4,
        "latency_p99_s": 5e-4,
        "period_s": PERIOD,
        "skipped": 0,
    }
    r.on_sample("kiln-hil/kiln/bus/wire", json.dumps({"t": t[-1], "seq": 0, **wire}).encode())
    r.finish()
    rec.flush()
    rec.disconnect()
    keep = (t >= hold_s) & (t <= t[::5][-1])  # to the last RUNNING HeatCmd the tap published
    return path, {"t": t[keep], "x1": x1[keep], "x2": x2[keep], "w1": w1[keep], "w2": w2[keep]}


def test_a_recording_without_controller_telemetry_is_reviewed_from_the_bus_and_the_plant(
    plant_only_rrd: tuple[Path, dict[str, np.ndarray]], capsys: pytest.CaptureFixture[str]
) -> None:
    from hil.cli import review as review_cli
    from hil.recording.review import review_recording

    path, a = plant_only_rrd
    with pytest.raises(HilError, match="give --scenario"):
        review_recording(path)
    sc = load_scenario("paper-set2")  # initial (500, 700), a 150 K step on kiln 1 at 10 s
    got = review_recording(path, sc)
    r1 = np.where(a["t"] - a["t"][0] >= 10.0, 650.0, 500.0)
    want = compute_metrics(a["t"], a["x1"], a["x2"], r1, np.full_like(r1, 700.0), a["w1"], a["w2"])
    assert want["dT1_rise_time_s"] is not None
    for k in METRIC_KEYS:
        if isinstance(want[k], float):
            assert got[k] == pytest.approx(want[k], rel=1e-9, abs=1e-9), k
    assert got["references"] == "scenario"
    assert isinstance(got["wire"], dict) and got["wire"]["latency_p99_s"] == pytest.approx(5e-4)
    assert "controller_timing" not in got
    assert not any(e.startswith("/controller/") for e in got["samples"])  # type: ignore[union-attr]
    import argparse

    parser = argparse.ArgumentParser()
    review_cli.add_parser(parser.add_subparsers())
    args = parser.parse_args(["review", str(path), "--scenario", "paper-set2"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "on the wire" in out and "sensor-to-command -/500/-" in out


def test_the_campaign_skips_faults_only_the_builtin_controller_injects() -> None:
    faults = ["silence:30:10", "silence:30:10:target=controller", "kill_controller:30:10"]
    assert controller_faults(faults, ()) == (faults, [])
    assert controller_faults(faults, ("--controller", "builtin")) == (faults, [])
    keep, skipped = controller_faults(faults, ("--controller-cmd", "x"))
    assert keep == ["silence:30:10", "kill_controller:30:10"]
    assert skipped == ["silence:30:10:target=controller"]
