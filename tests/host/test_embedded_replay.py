"""On-bus equivalence: one recorded plant-frame sequence replayed into both controllers.

The recording is made in closed loop with the built-in controller (its ``step`` on a
fake clock over python-can's virtual bus, the plant model integrating its commands),
with a stale episode, invalid temperatures, a corrupt frame and an operator override
in it.  The same frames and cycle times then go into the C controller through its
``--replay`` entry point (the cycle it runs on the bus), and every HeatCmd frame of the
two must agree to the DBC's resolution; the status frames must be the same bytes.
"""

from __future__ import annotations

import subprocess
import uuid
from collections.abc import Iterator
from typing import Any

import can
import pytest

from controller.daemon import Controller
from hil.analysis import build
from hil.config.schema import load_rig, load_scenario
from hil.protocol.codec import Codec
from hil.protocol.enums import CtrlState, PlantMode, SensorStatus
from hil.rig.embedded import params_text
from hil.runtime.loop import Tick
from hil.runtime.node import Clock
from tests.support import embedded as emb

CODEC = Codec()
RIG = load_rig()
SC = load_scenario("paper-set2")
T = 1.0 / SC.design.rate_hz
CYCLES = 2500  # 25 s: waiting, takeover, the 150 K step at 10 s, faults
STALE = range(1400, 1480)  # no PlantTemps for 0.8 s: SAFE (stale), then recovery
INVALID = range(1700, 1710)  # SensorStatus out of range: SAFE (invalid)
CORRUPT = 1800  # a PlantTemps frame with a broken CRC (rejected by both)
OVERRIDE = range(2000, 2200)  # the operator's set-points


class FakeClock:
    def __init__(self) -> None:
        self.now = 50.0

    def clock(self) -> Clock:
        return Clock(lambda: self.now, lambda: 1.7e9 + self.now, lambda dt: None)


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("replay")
    channel = f"replay-{uuid.uuid4().hex[:8]}"
    ctl_bus, bus = (
        can.Bus(interface="virtual", channel=channel, preserve_timestamps=True) for _ in range(2)
    )
    fc = FakeClock()
    ctl = Controller(
        scenario=SC,
        rig=RIG,
        bus=ctl_bus,
        codec=CODEC,
        telemetry=None,
        speed=1.0,
        clock=fc.clock(),
    )
    plant = build.true_plant(SC)
    enc = {
        n: CODEC.encoder(n)
        for n in ("PlantTemps", "PlantStatus", "PlantClock", "PlantSession", "SetPoints")
    }
    lines: list[str] = []
    py_sent: list[tuple[int, int, bytes]] = []
    control_start: float | None = None

    def send(msg: can.Message) -> None:
        bus.send(msg)
        lines.append(f"F {msg.arbitration_id:03X} {bytes(msg.data).hex().upper()}")

    for k in range(CYCLES):
        t = k * T
        fc.now = 50.0 + t
        s = plant.state
        if k not in STALE and k > 0:
            status = SensorStatus.OUT_OF_RANGE if k in INVALID else SensorStatus.OK
            msg = enc["PlantTemps"].encode(SensorStatus=int(status), dT1=s.x1, dT2=s.x2)
            if k == CORRUPT:
                msg.data[0] ^= 0x5A
            send(msg)
        if k % 10 == 5:
            running = control_start is not None
            send(enc["PlantClock"].encode(ClockFlags=0, SimTime=100.0 + t, RxRejected=0))
            send(
                enc["PlantSession"].encode(
                    SessionFlags=int(running), ControlStart=control_start or 0.0
                )
            )
            mode = PlantMode.RUNNING if running else PlantMode.HOLDING
            send(enc["PlantStatus"].encode(PlantMode=int(mode), Tf1_act=s.w1, Tf2_act=s.w2))
        if k in (OVERRIDE.start, OVERRIDE.stop):
            on = k == OVERRIDE.start
            send(enc["SetPoints"].encode(Override=int(on), dT1_ref=640.0, dT2_ref=705.0))
        lines.append(f"T {k} {fc.now!r}")
        ctl.step(Tick(index=k, deadline=fc.now, wake=fc.now))
        cmd = None
        while (m := bus.recv(timeout=0.0)) is not None:
            py_sent.append((k, m.arbitration_id, bytes(m.data)))
            if m.arbitration_id == CODEC.frame_id("HeatCmd"):
                cmd = CODEC.decode_unchecked(m).signals
        assert cmd is not None
        if cmd["CtrlState"] == CtrlState.RUNNING and control_start is None:
            control_start = 100.0 + t
        plant.step(T, float(cmd["Tf1_cmd"]), float(cmd["Tf2_cmd"]))
    for b in (ctl_bus, bus):
        b.shutdown()
    rec = tmp / "frames.replay"
    rec.write_text("\n".join(lines) + "\n")
    params = tmp / "paper-set2.params"
    params.write_text(params_text(SC, RIG))
    res = subprocess.run(
        [str(emb.built().program), "--params", str(params), "--replay", str(rec)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    c_sent = []
    for line in res.stdout.splitlines():
        _, k, fid, data = line.split()
        c_sent.append((int(k), int(fid, 16), bytes.fromhex(data)))
    yield {"py": py_sent, "c": c_sent, "stderr": res.stderr, "x_end": plant.state}


def _heat(sent: list[tuple[int, int, bytes]]) -> list[tuple[int, dict[str, Any]]]:
    hid = CODEC.frame_id("HeatCmd")
    return [
        (
            k,
            CODEC.decode_unchecked(
                can.Message(arbitration_id=fid, is_extended_id=False, data=d)
            ).signals,
        )
        for k, fid, d in sent
        if fid == hid
    ]


def test_every_heat_command_agrees_to_the_dbc_resolution(recording: dict[str, Any]) -> None:
    py, c = _heat(recording["py"]), _heat(recording["c"])
    assert len(py) == len(c) == CYCLES
    lsb = CODEC.frame("HeatCmd").signals[1].factor
    for (kp, p), (kc, q) in zip(py, c, strict=True):
        assert kp == kc
        assert p["CtrlState"] == q["CtrlState"], kp
        assert abs(p["Tf1_cmd"] - q["Tf1_cmd"]) <= lsb, kp
        assert abs(p["Tf2_cmd"] - q["Tf2_cmd"]) <= lsb, kp


def test_the_run_covers_every_state_and_the_step(recording: dict[str, Any]) -> None:
    states = [s["CtrlState"] for _, s in _heat(recording["c"])]
    assert {CtrlState.WAITING, CtrlState.RUNNING, CtrlState.SAFE} <= set(states)
    assert states[-1] == CtrlState.RUNNING
    assert recording["x_end"].x1 > 530.0  # heating towards the 650 K step under control
    assert "SENSOR_STALE" in recording["stderr"] and "SENSOR_INVALID" in recording["stderr"]


def test_every_frame_is_the_same_bytes(recording: dict[str, Any]) -> None:
    """Same law, same rounding, same counters and CRCs: the wire cannot tell them apart."""
    assert recording["c"] == recording["py"]
