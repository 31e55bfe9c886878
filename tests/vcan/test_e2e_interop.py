"""E2E interoperability on vcan0: the rig's frames against an independent AUTOSAR E2E
Profile 1 implementation (``autosar-e2e``), configured from the DBC alone.

A node that is not ours reads each message's ``E2E_*`` attributes with cantools
(nothing from our codec), and then

- (a) checks every protected frame a running emulator and controller put on the bus
  with ``e2e_p01_check`` and their counters as a Profile 1 receiver with the DBC's
  MaxDeltaCounterInit would;
- (b) builds frames with cantools and ``e2e_p01_protect``: HeatCmd into a running
  emulator (its summary counts every one as received and valid, and it leaves
  HOLDING), and the plant's four frames into a running controller (it leaves WAITING
  and controls: its events and its HeatCmd say so, and it rejects none).
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass
from pathlib import Path

import can
import cantools
import e2e.p01
from e2e.p01 import e2e_p01_check, e2e_p01_protect

from hil.resources import DBC_PATH
from tests.support import rigproc

DB = cantools.database.load_file(DBC_PATH, strict=True)
EMULATOR_SENDS = ("PlantTemps", "PlantStatus", "PlantClock", "PlantSession")
CONTROLLER_SENDS = ("HeatCmd", "CtrlStatus", "CtrlGains", "CtrlSliding")


@dataclass(frozen=True)
class P01Config:
    """A third party's E2E_P01 configuration of one message, from the DBC's attributes."""

    name: str
    frame_id: int
    data_id: int
    data_id_mode: int  # autosar-e2e's E2E_P01_DATAID_* constant
    offset: int  # autosar-e2e's header offset, bytes (CRC there, counter after it)
    length: int  # bytes under the CRC
    counter_max: int
    max_delta: int

    @classmethod
    def of(cls, msg: cantools.database.can.Message) -> P01Config:
        def attr(name: str) -> int | str:
            a = msg.dbc.attributes[name]
            return a.definition.choices[a.value] if a.definition.type_name == "ENUM" else a.value

        assert attr("E2E_Profile") == "PROFILE_01", msg.name
        crc_offset, counter_offset = int(attr("E2E_CRCOffset")), int(attr("E2E_CounterOffset"))
        # autosar-e2e's layout: the counter in the low nibble right after the CRC byte.
        assert crc_offset % 8 == 0 and counter_offset == crc_offset + 8, msg.name
        return cls(
            name=msg.name,
            frame_id=msg.frame_id,
            data_id=int(attr("E2E_DataID")),
            data_id_mode=getattr(e2e.p01, str(attr("E2E_DataIDMode"))),
            offset=crc_offset // 8,
            length=int(attr("E2E_DataLength")) // 8,
            counter_max=int(attr("E2E_CounterMax")),
            max_delta=int(attr("E2E_MaxDeltaCounterInit")),
        )

    def check(self, data: bytes) -> bool:
        return e2e_p01_check(
            bytearray(data),
            self.data_id,
            data_id_mode=self.data_id_mode,
            length=self.length,
            offset=self.offset,
        )

    def counter(self, data: bytes) -> int:
        return data[self.offset + 1] & 0x0F


CONFIG = {m.frame_id: P01Config.of(m) for m in DB.messages}
BY_NAME = {c.name: c for c in CONFIG.values()}


class Sender:
    """A third-party node: cantools packs the signals, autosar-e2e adds CRC and counter."""

    def __init__(self, bus: can.BusABC, name: str) -> None:
        self.bus = bus
        self.cfg = BY_NAME[name]
        self.msg = DB.get_message_by_name(name)
        self.counter = self.cfg.counter_max  # protect increments first: the first sent is 0
        self.sent = 0

    def send(self, **signals: float | int) -> bytes:
        cfg = self.cfg
        values = {**signals, f"{cfg.name}_CRC": 0, f"{cfg.name}_Counter": self.counter}
        data = bytearray(self.msg.encode(values, strict=True))
        e2e_p01_protect(
            data, cfg.data_id, data_id_mode=cfg.data_id_mode, length=cfg.length, offset=cfg.offset
        )
        self.counter = cfg.counter(bytes(data))
        self.bus.send(can.Message(arbitration_id=cfg.frame_id, is_extended_id=False, data=data))
        self.sent += 1
        return bytes(data)


def capture(bus: can.BusABC, seconds: float) -> list[can.Message]:
    frames = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        msg = bus.recv(0.05)
        if msg is not None:
            frames.append(msg)
    return frames


# ----------------------------------------------------------------------------- (a)


def test_every_frame_of_the_running_rig_passes_autosar_e2e_p01_check(
    tmp_path: Path, vcan_channel: str
) -> None:
    common = ("--scenario", "paper-set2", "--speed", "1")
    with (
        rigproc.running("emulator", tmp_path, *common, channel=vcan_channel) as emu,
        rigproc.running("controller", tmp_path, *common, channel=vcan_channel) as ctl,
    ):
        # Opened once both run: a socket opened before would hold the emulator's frames
        # of the controller's start-up (tens of s in the guest) and drop what follows.
        bus = can.Bus(interface="socketcan", channel=vcan_channel)
        try:
            capture(bus, 1.0)  # both up and talking
            frames = capture(bus, 4.0)
        finally:
            bus.shutdown()
        ctl_summary, emu_summary = ctl.stop(), emu.stop()
    seen: dict[str, list[bytes]] = {}
    for msg in frames:
        assert not msg.is_extended_id and msg.dlc == 8, msg
        cfg = CONFIG.get(msg.arbitration_id)
        assert cfg is not None, f"frame 0x{msg.arbitration_id:03X} is not in the DBC"
        seen.setdefault(cfg.name, []).append(bytes(msg.data))
    assert set(seen) == set(EMULATOR_SENDS + CONTROLLER_SENDS), sorted(seen)
    assert len(seen["PlantTemps"]) > 100 and len(seen["HeatCmd"]) > 100  # 10 ms cycles
    # The controller controlled during the capture (so HeatCmd carried real commands).
    states = {str(DB.decode_message("HeatCmd", d)["CtrlState"]) for d in seen["HeatCmd"]}
    assert "running" in states, states
    total = 0
    for name, datas in seen.items():
        cfg = BY_NAME[name]
        for data in datas:
            assert cfg.check(data), f"{name}: {data.hex()} fails E2E_P01 check"
            total += 1
        counters = [cfg.counter(d) for d in datas]
        assert max(counters) <= cfg.counter_max, (name, counters)
        # What a P01 receiver with MaxDeltaCounterInit accepts: no repeats, no jumps.
        deltas = [(b - a) % (cfg.counter_max + 1) for a, b in itertools.pairwise(counters)]
        assert all(1 <= d <= cfg.max_delta for d in deltas), (name, deltas)
    # The check can fail here: one flipped bit and the same frame is refused.
    bad = bytearray(seen["HeatCmd"][0])
    bad[4] ^= 0x10
    assert not BY_NAME["HeatCmd"].check(bytes(bad))
    print(f"\n{total} frames on {len(seen)} IDs passed autosar-e2e's P01 check")
    # ... and the daemons took each other's frames as valid too.  The one rejection
    # allowed is EARLY: a frame a loaded guest sent right behind the one before it (the
    # emulator catching up after a late wake) looks like a replay 14 cycles old, which is
    # what the arrival-time check drops; it is counted, never judged, and the next is used.
    e2e = ctl_summary["e2e"]
    early = sum(int(rx.get("n_early", 0)) for rx in e2e.values())
    assert ctl_summary["rx_rejected"] == early, (ctl_summary["rejects"], e2e)
    assert all(rx["state"] == "VALID" and rx["invalid_episodes"] == 0 for rx in e2e.values()), e2e
    assert emu_summary["rx_bad_crc"] == emu_summary["rx_bad_counter"] == 0, emu_summary


# ----------------------------------------------------------------------------- (b)


def test_heatcmd_protected_by_autosar_e2e_is_accepted_by_the_emulator(
    tmp_path: Path, vcan_channel: str
) -> None:
    n = 25
    bus = can.Bus(interface="socketcan", channel=vcan_channel)
    try:
        with rigproc.running("emulator", tmp_path, "--speed", "1", channel=vcan_channel) as emu:
            heat = Sender(bus, "HeatCmd")
            for _ in range(n):
                heat.send(CtrlState="running", Tf1_cmd=150000.0, Tf2_cmd=20000.0)
                time.sleep(0.02)
            time.sleep(0.3)  # the emulator's next ticks
            summary = emu.stop()
            modes = [(e["from"], e["to"]) for e in emu.events("mode")]
    finally:
        bus.shutdown()
    # The first two confirm the sequence (the E2E state machine's start-up): not used.
    assert (summary["rx_ok"], summary["rx_ignored"]) == (n - 2, 2), summary
    assert summary["rx_bad_crc"] == summary["rx_bad_counter"] == 0, summary
    assert modes and modes[0] == ("HOLDING", "RUNNING"), modes


def test_plant_frames_protected_by_autosar_e2e_take_the_controller_out_of_waiting(
    tmp_path: Path, vcan_channel: str
) -> None:
    bus = can.Bus(interface="socketcan", channel=vcan_channel)
    try:
        with rigproc.running(
            "controller", tmp_path, "--scenario", "paper-set2", "--speed", "1", channel=vcan_channel
        ) as ctl:
            temps, status, clock, session = (
                Sender(bus, n) for n in ("PlantTemps", "PlantStatus", "PlantClock", "PlantSession")
            )
            t0 = time.monotonic()
            heat: list[can.Message] = []
            for i in range(300):  # 3 s of a plant at 10 ms, holding 500 / 700 K
                temps.send(SensorStatus="ok", dT1=500.0, dT2=700.0)
                if i % 10 == 0:
                    t = time.monotonic() - t0
                    status.send(PlantMode="holding", Tf1_act=0.0, Tf2_act=0.0)
                    clock.send(ClockFlags=0, SimTime=t, RxRejected=0)
                    session.send(SessionFlags=0, ControlStart=0.0)
                while (msg := bus.recv(0.0)) is not None:
                    if msg.arbitration_id == BY_NAME["HeatCmd"].frame_id:
                        heat.append(msg)
                # at least 2 ms apart: a burst to catch up would be EARLY (hil.protocol.e2e_sm)
                time.sleep(max(0.002, t0 + 0.01 * (i + 1) - time.monotonic()))
            summary = ctl.stop()
            states = [(e["from"], e["to"]) for e in ctl.events("state")]
    finally:
        bus.shutdown()
    sent = temps.sent + status.sent + clock.sent + session.sent
    assert ("WAITING", "RUNNING") in states, (states, summary)
    assert summary["rx_rejected"] == 0, summary["rejects"]
    assert summary["rx_ok"] >= 0.95 * sent, (summary["rx_ok"], sent)
    # Its commands, checked the same way, say it controls.
    cfg = BY_NAME["HeatCmd"]
    assert heat and all(cfg.check(bytes(m.data)) for m in heat)
    running = [
        m for m in heat if str(DB.decode_message("HeatCmd", m.data)["CtrlState"]) == "running"
    ]
    assert running, "no HeatCmd with CtrlState running"
