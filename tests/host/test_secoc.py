"""The privileged frames at the daemons, cycle by cycle on python-can's virtual bus.

With a key in the rig's ``[security]`` the controller takes SetPoints, and the
emulator PlantCommand, only with a valid authenticator frame: a frame whose
authenticator is wrong, missing, or carries an old freshness value is rejected and
counted by kind, a right one accepted.  Without a key and without
``allow_unauthenticated`` both are refused and counted.  A set-point override lapses
after ``setpoint_lifetime_s``.  ``hil send --key`` sends the secured pair the daemons
take, and refuses a key file that others could read.
"""

from __future__ import annotations

import logging
import os
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from controller.daemon import Controller
from hil.analysis import build
from hil.cli import main
from hil.config.schema import load_rig, load_scenario
from hil.config.security import SecuritySection
from hil.errors import ConfigError
from hil.protocol.codec import Codec
from hil.protocol.enums import CtrlState, PlantCommandCode, PlantMode, SensorStatus
from hil.protocol.secoc import SIG_FRESHNESS, SIG_MAC, SecuredRx
from hil.runtime.loop import Tick
from hil.runtime.secure import Mac, Signer, read_key, secured_pdus
from plant_emulator.daemon import Emulator
from plant_emulator.model.kiln import steady_state_input
from tests.support.stepping import FakeClock

CODEC = Codec()
RIG = load_rig()
SC = load_scenario("paper-set2")
T = 1.0 / SC.design.rate_hz
PDUS = secured_pdus(CODEC)
PLANT = ("PlantTemps", "PlantStatus", "PlantClock", "PlantSession")


def key_file(path: Path, mode: int = 0o600) -> Path:
    path.write_bytes(os.urandom(16))
    path.chmod(mode)
    return path


def rig_with(**security: Any) -> Any:
    return RIG.model_copy(update={"security": SecuritySection(**security)})


@pytest.fixture
def buses() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    channel = f"secoc-{uuid.uuid4().hex[:8]}"
    pair = [can.Bus(interface="virtual", channel=channel, preserve_timestamps=True) for _ in "ab"]
    yield pair[0], pair[1]
    for b in pair:
        b.shutdown()


class Operator:
    """The test's operator node: a privileged frame, then (or not) its authenticator."""

    def __init__(self, bus: can.BusABC, frame: str, key: bytes) -> None:
        self.bus = bus
        self.enc = CODEC.encoder(frame)
        self.auth = CODEC.encoder(PDUS[frame].auth)
        self.signer = Signer(key, PDUS[frame])
        self.last: tuple[can.Message, can.Message] | None = None

    def send(self, wall: float, *, auth: bool = True, mac_xor: int = 0, **signals: Any) -> None:
        msg = self.enc.encode(**signals)
        self.bus.send(msg)
        if auth:
            sig = self.signer.signals(bytes(msg.data), wall)
            sig[SIG_MAC] ^= mac_xor
            a = self.auth.encode(**sig)
            self.bus.send(a)
            self.last = (msg, a)


# ----------------------------------------------------------------------------- controller


class Rig:
    """A controller on a fake clock, RUNNING on the test's plant frames."""

    def __init__(self, tmp_path: Path, bus_pair: tuple[can.BusABC, can.BusABC], rig: Any):
        self.fc = FakeClock()
        ctl_bus, self.bus = bus_pair
        self.ctl = Controller(
            scenario=SC,
            rig=rig,
            bus=ctl_bus,
            codec=CODEC,
            telemetry=None,
            speed=1.0,
            ready_file=tmp_path / "ready",
            clock=self.fc.clock(),
        )
        self.enc = {n: CODEC.encoder(n) for n in PLANT}
        self.hold = steady_state_input(build.true_plant(SC).coeffs, SC.initial.dT1, SC.initial.dT2)
        self.k = 0
        for _ in range(40):
            self.cycle()
        assert self.ctl.state is CtrlState.RUNNING

    def cycle(self, n: int = 1) -> None:
        for _ in range(n):
            k = self.k
            self.fc.now = 50.0 + k * T
            self.bus.send(
                self.enc["PlantTemps"].encode(
                    SensorStatus=int(SensorStatus.OK), dT1=SC.initial.dT1, dT2=SC.initial.dT2
                )
            )
            if k % 10 == 0:
                self.bus.send(
                    self.enc["PlantClock"].encode(ClockFlags=0, SimTime=100 + k * T, RxRejected=0)
                )
                self.bus.send(self.enc["PlantSession"].encode(SessionFlags=0, ControlStart=0.0))
                self.bus.send(
                    self.enc["PlantStatus"].encode(
                        PlantMode=int(PlantMode.RUNNING), Tf1_act=self.hold[0], Tf2_act=self.hold[1]
                    )
                )
            self.ctl.step(Tick(index=k, deadline=self.fc.now, wake=self.fc.now))
            while self.bus.recv(timeout=0.0) is not None:
                pass
            self.k += 1

    def counts(self) -> dict[str, int]:
        return self.ctl.summary()["privileged"]["SetPoints"]  # type: ignore[index]


SP = {"Override": 1, "dT1_ref": 612.5, "dT2_ref": 701.25}


@pytest.fixture
def secured(tmp_path: Path, buses: tuple[can.BusABC, can.BusABC]) -> tuple[Rig, Operator]:
    kf = key_file(tmp_path / "op.key")
    r = Rig(tmp_path, buses, rig_with(key_file=str(kf)))
    return r, Operator(r.bus, "SetPoints", read_key(kf))


def test_a_right_authenticator_is_accepted(secured: tuple[Rig, Operator]) -> None:
    r, op = secured
    op.send(r.fc.wall(), **SP)
    r.cycle()
    assert r.ctl.modes.override and r.counts() == {"accepted": 1}
    assert r.ctl.summary()["privileged"]["mode"] == "authenticated"  # type: ignore[index]


@pytest.mark.parametrize(
    ("how", "kind"),
    [
        ("wrong MAC", "bad_mac"),
        ("another key", "bad_mac"),
        ("no authenticator", "missing"),
        ("sender clock 10 s behind", "stale"),
    ],
)
def test_a_wrong_or_missing_or_stale_authenticator_is_rejected_and_counted(
    secured: tuple[Rig, Operator], how: str, kind: str
) -> None:
    r, op = secured
    wall = r.fc.wall()
    if how == "wrong MAC":
        op.send(wall, mac_xor=1, **SP)
    elif how == "another key":
        other = Operator(r.bus, "SetPoints", os.urandom(16))
        other.enc, other.auth = op.enc, op.auth  # the E2E counters go on: only the key differs
        other.send(wall, **SP)
    elif how == "no authenticator":
        op.send(wall, auth=False, **SP)
    else:
        op.send(wall - 10.0, **SP)
    r.cycle(40)  # longer than authenticator_wait_s
    assert not r.ctl.modes.override, how
    assert r.counts() == {kind: 1}, how
    # The genuine operator still gets through afterwards.
    op.send(r.fc.wall(), **SP)
    r.cycle()
    assert r.ctl.modes.override and r.counts() == {kind: 1, "accepted": 1}


def test_a_replayed_freshness_value_is_rejected_and_counted(
    secured: tuple[Rig, Operator],
) -> None:
    """A new payload frame (the next E2E counter, so E2E passes) with an authenticator
    copied from the accepted one: its freshness value is not newer, so it is stale."""
    r, op = secured
    op.send(r.fc.wall(), **SP)
    r.cycle()
    assert op.last is not None and r.counts() == {"accepted": 1}
    old_auth = CODEC.decode_unchecked(op.last[1]).signals
    release = op.enc.encode(Override=0, dT1_ref=0.0, dT2_ref=0.0)
    r.bus.send(release)
    forged = dict(old_auth)
    forged["MessageLink"] = bytes(release.data)[1] & 0x0F
    r.bus.send(op.auth.encode(**forged))
    r.cycle(40)
    assert r.ctl.modes.override  # not released by the replay
    assert r.counts() == {"accepted": 1, "stale": 1}
    # A copy with a freshness value just ahead of the last one but its old MAC: bad MAC.
    release = op.enc.encode(Override=0, dT1_ref=0.0, dT2_ref=0.0)
    r.bus.send(release)
    forged["MessageLink"] = bytes(release.data)[1] & 0x0F
    forged[SIG_FRESHNESS] = (int(old_auth[SIG_FRESHNESS]) + 5) & 0xFFFF
    r.bus.send(op.auth.encode(**forged))
    r.cycle()
    assert r.ctl.modes.override and r.counts() == {"accepted": 1, "stale": 1, "bad_mac": 1}


def test_without_a_key_or_a_lab_bench_privileged_frames_are_refused(
    tmp_path: Path, buses: tuple[can.BusABC, can.BusABC]
) -> None:
    r = Rig(tmp_path, buses, rig_with())
    r.bus.send(CODEC.encoder("SetPoints").encode(**SP))
    r.cycle()
    assert not r.ctl.modes.override
    assert r.ctl.summary()["privileged"] == {"mode": "off", "SetPoints": {"refused": 1}}


def test_a_set_point_override_lapses_after_its_lifetime(
    tmp_path: Path, buses: tuple[can.BusABC, can.BusABC]
) -> None:
    r = Rig(tmp_path, buses, rig_with(allow_unauthenticated=True, setpoint_lifetime_s=0.2))
    r.bus.send(CODEC.encoder("SetPoints").encode(**SP))
    r.cycle()
    assert r.ctl.modes.override and r.counts() == {"unauthenticated": 1}
    r.cycle(19)  # 0.2 s after it arrived: still on
    assert r.ctl.modes.override
    r.cycle(2)
    assert not r.ctl.modes.override


# ----------------------------------------------------------------------------- emulator


def test_the_plant_takes_plant_command_only_authenticated(
    tmp_path: Path, buses: tuple[can.BusABC, can.BusABC], caplog: pytest.LogCaptureFixture
) -> None:
    kf = key_file(tmp_path / "op.key")
    fc = FakeClock()
    emu_bus, bus = buses
    emu = Emulator(
        scenario=SC,
        rig=rig_with(key_file=str(kf)),
        plant=build.true_plant(SC),
        bus=emu_bus,
        codec=CODEC,
        telemetry=None,
        speed=1.0,
        clock=fc.clock(),
    )
    op = Operator(bus, "PlantCommand", read_key(kf))
    step = RIG.emulator.step_s
    k = 0

    def ticks(n: int) -> None:
        nonlocal k
        for _ in range(n):
            fc.now = emu.sim_clock.start + k * step
            emu.step(Tick(index=k, deadline=fc.now, wake=fc.now))
            k += 1

    reset = {"Command": int(PlantCommandCode.RESET_WATCHDOG)}
    with caplog.at_level(logging.INFO, logger="plant_emulator"):
        ticks(2)
        op.send(fc.wall(), auth=False, **reset)  # no authenticator
        ticks(40)
        op.send(fc.wall(), mac_xor=0x80000000, **reset)  # a forged one
        ticks(2)
        assert "PlantCommand reset_watchdog received" not in caplog.text
        op.send(fc.wall(), **reset)
        ticks(2)
    assert caplog.text.count("PlantCommand reset_watchdog received") == 1
    s = emu.summary()
    assert s["privileged"] == {
        "mode": "authenticated",
        "PlantCommand": {"missing": 1, "bad_mac": 1, "accepted": 1},
    }
    assert emu.safety.mode is PlantMode.HOLDING  # no heat command: untouched


# ----------------------------------------------------------------------------- hil send, keys


def test_a_key_file_others_can_read_is_refused_by_name(tmp_path: Path) -> None:
    kf = key_file(tmp_path / "op.key", 0o644)
    with pytest.raises(ConfigError) as ei:
        read_key(kf)
    assert str(kf) in str(ei.value) and "0644" in str(ei.value) and "chmod 600" in str(ei.value)
    (tmp_path / "link.key").symlink_to(key_file(tmp_path / "ok.key"))
    with pytest.raises(ConfigError, match=r"link\.key"):
        read_key(tmp_path / "link.key")  # a symlink could be swapped: not followed
    (tmp_path / "hex.key").write_text(os.urandom(16).hex() + "\n")
    (tmp_path / "hex.key").chmod(0o400)
    assert len(read_key(tmp_path / "hex.key")) == 16


def _rig_file(tmp_path: Path, security: str, name: str = "rig.toml") -> Path:
    p = tmp_path / name
    text = (Path(__file__).parents[2] / "config" / "rig.toml").read_text()
    head, _, tail = text.partition("[security]")
    tail = tail[tail.index("[realtime]") :]
    p.write_text(f"{head}[security]\n{security}\n\n{tail}")
    return p


def test_hil_send_key_sends_the_pair_the_daemons_take(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    kf = key_file(tmp_path / "op.key")
    rig = _rig_file(tmp_path, f'key_file = "{kf}"')
    channel = f"send-{uuid.uuid4().hex[:8]}"
    rx = can.Bus(interface="virtual", channel=channel)
    argv = ["--config", str(rig), "--interface", "virtual", "--channel", channel]
    argv += ["--state", str(tmp_path / "c.json")]
    try:
        assert main(["send", "ResetInterlock", *argv]) == 0
        msgs = []
        while (m := rx.recv(timeout=1.0)) is not None:
            msgs.append(m)
    finally:
        rx.shutdown()
    assert [m.arbitration_id for m in msgs] == [0x201, 0x203]
    out = capsys.readouterr().out
    assert "sent PlantCommand 201#" in out and "+ PlantCommandAuth 203#" in out
    v: SecuredRx[str] = SecuredRx(Mac(read_key(kf), PDUS["PlantCommand"]), window_s=2, wait_s=1)
    dec = CODEC.decoder(["PlantCommand", "PlantCommandAuth"])
    pay, auth = dec.decode(msgs[0]), dec.decode(msgs[1])
    v.payload("reset", pay.raw, pay.counter, 0.0)
    s = auth.signals
    verdict, item = v.authenticator(
        int(s["MessageLink"]), int(s[SIG_FRESHNESS]), int(s[SIG_MAC]), 0.0, msgs[1].timestamp
    )
    assert (verdict.value, item) == ("accepted", "reset")
    # Without the key the rig's receivers would take nothing: refused before the bus.
    assert main(["send", "ResetInterlock", *argv[:2], "--dry-run"]) == 0  # the rig's key
    off = _rig_file(tmp_path, "", "off.toml")
    assert main(["send", "ResetInterlock", "--config", str(off), *argv[2:]]) == 3
    err = capsys.readouterr().err
    assert "privileged frame" in err and "--key FILE" in err
    assert main(["send", "PlantCommandAuth", *argv]) == 3  # filled in, never sent by name
    assert "the authenticator of PlantCommand" in capsys.readouterr().err
    kf.chmod(0o640)
    assert main(["send", "ResetInterlock", *argv]) == 3
    assert f"{kf}: key file mode 0640" in capsys.readouterr().err


def test_both_a_key_and_unauthenticated_is_a_config_error(tmp_path: Path) -> None:
    rig = _rig_file(tmp_path, 'key_file = "/k"\nallow_unauthenticated = true')
    with pytest.raises(ConfigError) as ei:
        load_rig(rig)
    assert str(rig) in str(ei.value) and "key_file and allow_unauthenticated" in str(ei.value)
