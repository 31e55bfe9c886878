"""The machine's faults as data (``clock_step``, ``iface_down``, ``disk_full``, ``kill_up``,
``second_rig``), what ``hil up`` refuses before it starts, and frame arrival times that
a step of the wall clock does not move."""

from __future__ import annotations

import math
from pathlib import Path

import can
import pytest

from hil.errors import ConfigError
from hil.faults.spec import KINDS, MACHINE_KINDS, SUPERVISOR_KINDS, parse_fault
from hil.protocol.codec import Codec
from hil.rig import machine_faults
from hil.runtime.bus import EpochOffset, LatestFrames, Received, drain
from hil.runtime.inject import babble_frames

CODEC = Codec()


# ----------------------------------------------------------------------------- parsing


@pytest.mark.parametrize(
    "text",
    [
        "clock_step:8:3:step_s=-0.5",
        "clock_step:8:3:step_s=2,host=true",
        "iface_down:20:3",
        "disk_full:30:5:max_free_MB=32",
        "kill_up:10:1",
        "second_rig:28:4",
    ],
)
def test_machine_kinds_parse_and_their_labels_parse_back(text: str) -> None:
    f = parse_fault(text)
    assert f.kind == text.split(":")[0] and f.kind in MACHINE_KINDS
    assert parse_fault(f.label()) == f


def test_machine_kinds_are_hil_ups_own() -> None:
    assert set(MACHINE_KINDS) <= set(SUPERVISOR_KINDS) and set(MACHINE_KINDS) <= set(KINDS)
    assert parse_fault("clock_step:1:1").host is False
    assert parse_fault("clock_step:1:1:host=true").host is True
    assert parse_fault("disk_full:1:1").max_free_MB == 256


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ("clock_step:1:2:step_s=0", "key 'step_s': Value error, a step of 0 s"),
        ("clock_step:1:2:step_s=3601", "key 'step_s'"),
        ("clock_step:1:2:step_s=-4000", "key 'step_s'"),
        ("clock_step:1:2:step_s=nan", "key 'step_s'"),
        ("clock_step:1:2:step_s=inf", "key 'step_s'"),
        ("clock_step:1:2:host=maybe", "key 'host'"),
        ("clock_step:1:2:steps=1", "key 'steps': unknown parameter"),
        ("iface_down:1:2:channel=vcan1", "key 'channel': unknown parameter"),
        ("disk_full:1:2:max_free_MB=0", "key 'max_free_MB'"),
        ("disk_full:1:2:max_free_MB=-5", "key 'max_free_MB'"),
        ("kill_up:1:2:now=1", "key 'now': unknown parameter"),
        ("second_rig:1:0", "key 'duration_s'"),
    ],
)
def test_bad_params_of_machine_kinds_are_named(text: str, named: str) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_fault(text)
    assert named in str(exc.value) and repr(text) in str(exc.value)


# ----------------------------------------------------------------------------- refused at the start


def test_clock_step_outside_the_guest_is_refused_unless_host_true(tmp_path: Path) -> None:
    f = parse_fault("clock_step:1:2:step_s=-0.5")
    with pytest.raises(ConfigError, match="clock_step moves this host's wall clock") as exc:
        machine_faults.check([f], record=None, guest=False)
    assert "host=true" in str(exc.value) and "clock_step:1:2" in str(exc.value)


def test_disk_full_needs_a_recording_and_a_small_filesystem(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="disk_full fills the recording's filesystem: give"):
        machine_faults.check([parse_fault("disk_full:1:2")], record=None, guest=True)
    tiny = parse_fault("disk_full:1:2:max_free_MB=0.001")  # any real filesystem has more
    with pytest.raises(ConfigError, match=r"MB free, more than max_free_MB=0\.001") as exc:
        machine_faults.check([tiny], record=tmp_path / "no" / "such" / "r.rrd", guest=True)
    assert str(tmp_path) in str(exc.value)


def test_the_second_rig_gets_the_emulators_command_without_its_files() -> None:
    argv = [
        "py",
        "-m",
        "hil.cli",
        "emulator",
        "--scenario",
        "s.toml",
        "--channel",
        "vcan0",
        "--ready-file",
        "run/emulator.ready",
        "--summary=run/emulator.json",
        "--trace",
        "run/t.npz",
        "--events",
        "run/e.jsonl",
        "--standby",
        "--fault",
        "second_rig:1:2",
    ]
    out = machine_faults.second_rig_argv(argv, Path("run/second_rig-1.ready"))
    assert out == [
        "py",
        "-m",
        "hil.cli",
        "emulator",
        "--scenario",
        "s.toml",
        "--channel",
        "vcan0",
        "--fault",
        "second_rig:1:2",
        "--no-telemetry",
        "--ready-file",
        "run/second_rig-1.ready",
        "--standby",
        "--listen-first",
    ]


# ----------------------------------------------------------------------------- arrival times


ENC = CODEC.encoder("PlantTemps")  # one sender: its counter runs on


def _temps(ts: float) -> can.Message:
    msg = ENC.encode(SensorStatus=0, dT1=10.0, dT2=10.0)
    msg.timestamp = ts
    return msg


class _Clocks:
    """A wall clock that can be stepped, a monotonic one that cannot."""

    def __init__(self) -> None:
        self.mono = 100.0
        self.wall = 1_000_100.0  # epoch offset 1e6

    def step(self, s: float) -> None:
        self.wall += s

    def advance(self, s: float) -> None:
        self.mono += s
        self.wall += s


class _Queue:
    """A bus whose receive queue the test fills."""

    def __init__(self) -> None:
        self.queue: list[can.Message] = []

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.queue.pop(0) if self.queue else None


@pytest.mark.parametrize("step", [-0.5, 2.0, -30.0])
def test_a_wall_clock_step_does_not_age_or_rejuvenate_a_frame(step: float) -> None:
    c = _Clocks()
    off = EpochOffset(lambda: c.wall, lambda: c.mono)
    latest = LatestFrames(CODEC.decoder(("PlantTemps",)), clock=lambda: c.mono)
    bus = _Queue()
    for _ in range(3):  # cycles before the step: arrivals as stamped
        c.advance(0.004)
        bus.queue.append(_temps(c.wall))
        c.advance(0.006)
        drain(bus, latest)  # type: ignore[arg-type]
        rec = latest.get("PlantTemps")
        assert rec is not None and off.arrival(rec, c.mono) == pytest.approx(c.mono - 0.006)
    c.advance(0.1)  # within the second the offset is held
    c.step(step)
    c.advance(0.004)
    bus.queue.append(_temps(c.wall))  # stamped on the stepped wall clock
    c.advance(0.006)
    drain(bus, latest)  # type: ignore[arg-type]
    rec = latest.get("PlantTemps")
    assert rec is not None
    assert not rec.plausible(off.value)  # the held offset would misplace it by `step`
    assert off.arrival(rec, c.mono) == pytest.approx(c.mono - 0.006)
    assert off.rereads == 1


def test_a_frame_stamped_before_a_forward_step_is_not_seen_as_old() -> None:
    """Queued before the step, read after it with the new offset: no older than the
    drain before it began, however far the clock went."""
    c = _Clocks()
    off = EpochOffset(lambda: c.wall, lambda: c.mono)
    latest = LatestFrames(CODEC.decoder(("PlantTemps",)), clock=lambda: c.mono)
    bus = _Queue()
    drain(bus, latest)  # type: ignore[arg-type]
    began = c.mono
    c.advance(0.01)
    bus.queue.append(_temps(c.wall))  # arrives, then the clock is stepped 2 s forward
    c.step(2.0)
    off.refresh(c.mono, force=True)  # the new offset already read
    c.advance(0.01)
    drain(bus, latest)  # type: ignore[arg-type]
    rec = latest.get("PlantTemps")
    assert rec is not None and rec.not_before == began
    assert off.arrival(rec, c.mono) >= began and c.mono - off.arrival(rec, c.mono) < 0.03


def test_a_stalled_reader_still_sees_old_frames_as_old() -> None:
    """Not a clock step: a frame that waited 0.4 s in the queue of a stalled process."""
    c = _Clocks()
    off = EpochOffset(lambda: c.wall, lambda: c.mono)
    latest = LatestFrames(CODEC.decoder(("PlantTemps",)), clock=lambda: c.mono)
    bus = _Queue()
    drain(bus, latest)  # type: ignore[arg-type]
    c.advance(0.1)
    bus.queue.append(_temps(c.wall))
    c.advance(0.4)
    drain(bus, latest)  # type: ignore[arg-type]
    rec = latest.get("PlantTemps")
    assert rec is not None and rec.plausible(off.value)
    assert c.mono - off.arrival(rec, c.mono) == pytest.approx(0.4)
    assert off.rereads == 0


def test_arrival_bounds_and_no_timestamp() -> None:
    frame = CODEC.decoder(("PlantTemps",)).decode(_temps(0.0))
    assert Received(frame, 5.0).arrived(0.0) == 5.0  # no timestamp: when it was read
    stamped = CODEC.decoder(("PlantTemps",)).decode(_temps(1004.0))
    assert Received(stamped, 5.0, not_before=4.5).arrived(1000.0) == 4.5
    assert Received(stamped, 5.0).arrived(1000.0) == 4.0
    assert Received(stamped, 3.0).arrived(1000.0) == 3.0  # after it was read: not sane
    assert Received(stamped, 5.0).not_before == -math.inf


# ----------------------------------------------------------------------------- set-point injection


def test_set_point_babble_is_a_valid_override_below_the_interlock() -> None:
    frames = babble_frames(
        CODEC,
        "SetPoints",
        "valid",
        seed=3,
        fixed={"Override": 1},
        bounds={"dT1_ref": (0.0, 1350.0), "dT2_ref": (0.0, 1350.0)},
    )
    dec = CODEC.decoder(("SetPoints",))
    for _ in range(300):  # every one passes CRC and counter checks
        s = dec.decode(next(frames)).signals
        assert int(s["Override"]) == 1
        assert 0.0 <= float(s["dT1_ref"]) <= 1350.0 and 0.0 <= float(s["dT2_ref"]) <= 1350.0
