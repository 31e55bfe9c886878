"""No ghosts: children die with a SIGKILLed supervisor (the UML guest too), the emulator
refuses a bus where another plant broadcasts, a held Zenoh port names its holder."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import can
import pytest

from hil.cli._daemon import refuse_other_plant
from hil.errors import BusError
from hil.protocol.codec import Codec
from hil.rig.uml import find_uml
from hil.runtime.pdeath import pdeath_signal
from hil.runtime.ports import explain_in_use, port_holder

PY = sys.executable
ROOT = Path(__file__).resolve().parents[2]
CODEC = Codec()


def alive(pid: int) -> bool:
    """A process that exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def wait_gone(pids: list[int], timeout: float) -> list[int]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        left = [p for p in pids if alive(p)]
        if not left:
            return []
        time.sleep(0.1)
    return [p for p in pids if alive(p)]


def wait_file(path: Path, timeout: float, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"{proc.args} exited with {proc.returncode}")
        assert time.monotonic() < deadline, f"{path} did not appear in {timeout} s"
        time.sleep(0.05)


SUPERVISE = """
import json, sys, time
from pathlib import Path
from hil.rig.supervisor import Child, Supervisor
tmp = Path(sys.argv[1])
serve = (
    "import pathlib, signal, sys, time\\n"
    "from hil.runtime.pdeath import pdeath_signal\\n"
    "signal.signal(signal.SIGTERM, lambda *a: (pathlib.Path(sys.argv[2]).write_text('term'),"
    " sys.exit(143)))\\n"
    "pathlib.Path(sys.argv[1]).write_text(str(pdeath_signal()))\\n"
    "while True: time.sleep(0.05)\\n"
)
sup = Supervisor(tmp)
kids = [Child(n, [sys.executable, "-c", serve, str(tmp / f"{n}.ready"), str(tmp / f"{n}.term")],
              tmp, nice=5 if n == "b" else 0) for n in ("a", "b")]
sup.start_all(kids, ready_timeout=30)
(tmp / "pids.json").write_text(json.dumps([c.proc.pid for c in kids]))
time.sleep(600)
"""


def test_the_children_of_a_killed_supervisor_die_with_it(tmp_path: Path) -> None:
    sup = subprocess.Popen([PY, "-c", SUPERVISE, str(tmp_path)], cwd=ROOT)
    try:
        wait_file(tmp_path / "pids.json", 60, sup)
        pids = json.loads((tmp_path / "pids.json").read_text())
        assert (tmp_path / "a.ready").read_text() == str(int(signal.SIGTERM))
        assert all(alive(p) for p in pids)
        sup.kill()  # SIGKILL: no handler, no finally
        sup.wait()
        assert wait_gone(pids, 20) == [], "children outlived their SIGKILLed supervisor"
        # they were told (SIGTERM), so they ended cleanly, each with its own exit path
        assert (tmp_path / "a.term").exists() and (tmp_path / "b.term").exists()
    finally:
        sup.kill()
        for f in [tmp_path / "pids.json"]:
            if f.exists():
                for p in json.loads(f.read_text()):
                    if alive(p):
                        os.kill(p, signal.SIGKILL)


def test_this_process_has_no_parent_death_signal_of_its_own() -> None:
    assert pdeath_signal() in (0, int(signal.SIGTERM))


UML_CALLER = """
import sys
from pathlib import Path
from hil.rig.sandbox import run_in_sandbox
run_in_sandbox(["/bin/bash", "-c", f"echo up > {sys.argv[1]}; sleep 300"], cwd=Path.cwd(),
               timeout=400)
"""


def uml_processes(caller: int) -> list[int]:
    """Host processes of the guest that ``caller`` booted (its umid names the caller)."""
    out: list[int] = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if f"umid=kiln-hil-{caller}-" in cmd and alive(int(d.name)):
            out.append(int(d.name))
    return out


@pytest.mark.timeout(120)
def test_the_uml_guest_dies_with_the_process_that_booted_it(tmp_path: Path) -> None:
    find_uml()  # a missing UML is a SandboxError: this test needs it, as the others do
    up = tmp_path / "up"
    caller = subprocess.Popen([PY, "-c", UML_CALLER, str(up)], cwd=ROOT)
    try:
        wait_file(up, 90, caller)
        before = uml_processes(caller.pid)
        assert before, "no UML process found for the caller"
        caller.kill()
        caller.wait()
        assert wait_gone(before, 30) == [], "UML outlived the SIGKILLed process that booted it"
    finally:
        caller.kill()
        for p in uml_processes(caller.pid):
            os.kill(p, signal.SIGKILL)


def _plant_temps() -> can.Message:
    return CODEC.encoder("PlantTemps").encode(SensorStatus=0, dT1=10.0, dT2=20.0)


def test_the_emulator_refuses_a_bus_where_another_plant_broadcasts() -> None:
    channel = f"ghost-{uuid.uuid4().hex}"
    with (
        can.Bus(interface="virtual", channel=channel) as other,
        can.Bus(interface="virtual", channel=channel) as ours,
    ):
        for _ in range(3):
            other.send(_plant_temps())
        with pytest.raises(BusError, match=r"another plant is broadcasting on vcan9: 3 PlantTemps"):
            refuse_other_plant(ours, CODEC, listen_s=0.2, channel="vcan9")


def test_a_quiet_bus_or_a_controllers_frames_are_no_other_plant() -> None:
    channel = f"quiet-{uuid.uuid4().hex}"
    with (
        can.Bus(interface="virtual", channel=channel) as other,
        can.Bus(interface="virtual", channel=channel) as ours,
    ):
        refuse_other_plant(ours, CODEC, listen_s=0.05)
        other.send(CODEC.encoder("HeatCmd").encode(CtrlState=1, Tf1_cmd=0.0, Tf2_cmd=0.0))
        refuse_other_plant(ours, CODEC, listen_s=0.05)


HOLD = """
import socket, sys, time
s = socket.socket()
s.bind(("127.0.0.1", 0))
s.listen()
print(s.getsockname()[1], flush=True)
time.sleep(60)
"""


def test_a_port_held_by_another_process_names_it() -> None:
    holder = subprocess.Popen(
        [PY, "-c", HOLD, "ghost-recorder-marker"], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout is not None
        port = int(holder.stdout.readline())
        assert port_holder(port) is not None
        assert f"pid {holder.pid} (" in (port_holder(port) or "")
        # the message Zenoh gives when its listener's port is taken
        zenoh = (
            f"Can not create a new TCP listener bound to tcp/127.0.0.1:{port}: "
            f"[127.0.0.1:{port}: Address already in use (os error 98) at tcp.rs:61.]"
        )
        why = explain_in_use(zenoh)
        assert why is not None and f"port {port} is held by pid {holder.pid}" in why
        assert "ghost-recorder-marker" in why
    finally:
        holder.kill()
        holder.wait()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    assert port_holder(free) is None
    assert explain_in_use("some other error") is None
