"""Authenticated privileged frames on vcan0, end to end, against the two daemons started
with a key in the rig file's ``[security]``: a bare SetPoints (no authenticator) and
one authenticated with another key are rejected and counted; ``hil send`` with the
rig's key gets the override and a PlantCommand through; the counts are the daemons'
summaries after SIGTERM."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from hil.protocol.codec import Codec
from hil.protocol.enums import CtrlState
from hil.resources import CONFIG_DIR
from hil.runtime.secure import Signer, read_key, secured_pdus
from tests.support import rigproc

SPEED = 1.0  # timing is not what this test is about: leave the single CPU to hil send
LOG_TIMEOUT_S = 20.0
CODEC = Codec()


def rig_file(tmp_path: Path, name: str, security: str) -> Path:
    """The shipped rig file with its [security] replaced, and no SCHED_FIFO: on a loaded
    single-CPU guest the daemons' real-time loops would starve ``hil send``."""
    text = (CONFIG_DIR / "rig.toml").read_text()
    assert "sched_fifo_priority = 20 " in text
    text = text.replace("sched_fifo_priority = 20 ", "sched_fifo_priority = 0  ")
    head, _, tail = text.partition("[security]")
    p = tmp_path / name
    p.write_text(f"{head}[security]\n{security}\n\n{tail[tail.index('[realtime]') :]}")
    return p


def key(path: Path) -> Path:
    path.write_bytes(os.urandom(16))
    path.chmod(0o600)
    return path


def hil_send(rig: Path, state: Path, channel: str, *argv: str) -> str:
    bus = ["--interface", "socketcan", "--channel", channel, "--state", str(state)]
    r = subprocess.run(
        [sys.executable, "-m", "hil.cli", "send", *argv, "--config", str(rig), *bus],
        cwd=rigproc.ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    return r.stdout


def wait_log(d: rigproc.Daemon, text: str) -> None:
    deadline = time.monotonic() + LOG_TIMEOUT_S
    while text not in d.log_text():
        if time.monotonic() > deadline:
            pytest.fail(f"no {text!r} in the {d.role}'s log:\n{d.log_tail()}", pytrace=False)
        time.sleep(0.1)


def test_only_the_rigs_key_gets_privileged_frames_through(
    tmp_path: Path, vcan_channel: str
) -> None:
    k = key(tmp_path / "rig.key")
    secured = rig_file(tmp_path, "secured.toml", f'key_file = "{k}"')
    other = key(tmp_path / "other.key")
    state = tmp_path / "counters.json"
    common = ("--scenario", "paper-set2", "--speed", str(SPEED), "--config", str(secured))
    bus = rigproc.BusRecorder(vcan_channel, ("CtrlStatus", "SetPointsAuth"))
    try:
        with (
            rigproc.running("emulator", tmp_path, *common, channel=vcan_channel) as emu,
            rigproc.running("controller", tmp_path, *common, channel=vcan_channel) as ctl,
        ):
            bus.wait_for("CtrlStatus", lambda s: s["State"] == CtrlState.RUNNING, 0.0, 60.0)
            # From this process (a process start costs seconds in the guest): a bare
            # SetPoints, then one authenticated with another key; E2E counters 0 and 1.
            sp = {"Override": 1, "dT1_ref": 600.0, "dT2_ref": 650.0}
            enc, auth = CODEC.encoder("SetPoints"), CODEC.encoder("SetPointsAuth")
            signer = Signer(read_key(other), secured_pdus(CODEC)["SetPoints"])
            with can.Bus(interface="socketcan", channel=vcan_channel) as tx:
                tx.send(enc.encode(**sp))
                wait_log(ctl, "SetPoints frame rejected (missing, 1 so far)")
                msg = enc.encode(**sp)
                tx.send(msg)
                tx.send(auth.encode(**signer.signals(bytes(msg.data), time.time())))
                wait_log(ctl, "SetPoints frame rejected (bad_mac, 1 so far)")
            assert not ctl.events("override")
            # hil send goes on with both frames' E2E counters where this process left them.
            counters = {"SetPoints": 2, "SetPointsAuth": 1}
            state.write_text(json.dumps({f"socketcan:{vcan_channel}": counters}))
            argv = ("SetPoints", "dT1_ref=600", "dT2_ref=650")
            out = hil_send(secured, state, vcan_channel, *argv)  # the rig file's key
            assert "+ SetPointsAuth 202#" in out, out
            deadline = time.monotonic() + LOG_TIMEOUT_S
            while not ctl.events("override") and time.monotonic() < deadline:
                time.sleep(0.1)
            (ev,) = ctl.events("override")
            assert ev["on"] and ev["dT1_ref"] == pytest.approx(600.0, abs=1e-3)
            hil_send(secured, state, vcan_channel, "ResetWatchdog")
            wait_log(emu, "PlantCommand reset_watchdog received")
            assert len(bus.decoded("SetPointsAuth")) == 2  # the wrong key's and the right one
            c, e = ctl.stop(), emu.stop()
    finally:
        bus.close()
    assert c["privileged"] == {
        "mode": "authenticated",
        "SetPoints": {"missing": 1, "bad_mac": 1, "accepted": 1},
    }
    assert e["privileged"] == {"mode": "authenticated", "PlantCommand": {"accepted": 1}}
