"""The vcan sandbox, for real: each test that boots spends about 3 s in a UML guest.

Boots are shared where one run can answer several questions (status, output,
cwd and env come from a single run).  Skipped with the install command where
User-Mode Linux is missing, and inside the sandbox itself (no UML in UML).
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from hil.errors import SandboxError
from hil.rig.cpu import guest_cpu
from hil.rig.cpu import guests_per_cpu as sandbox_guests_per_cpu
from hil.rig.sandbox import run_in_sandbox
from hil.rig.uml import INSTALL_HINT, find_uml
from tests.support.uml import require_uml

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable
TRICKY = "a 'b' \"c\" $HOME `x` \\ \nline two"


@pytest.fixture(scope="module", autouse=True)
def _uml() -> None:
    require_uml()


@dataclass(frozen=True)
class Run:
    status: int
    stdout: str
    stderr: str


def run_captured(cmd: list[str], **kwargs: object) -> Run:
    """Run in the sandbox with stdout/stderr redirected to strings."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = run_in_sandbox(cmd, **kwargs)  # type: ignore[arg-type]
    return Run(status, out.getvalue(), err.getvalue())


@pytest.fixture(scope="module")
def shell_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Run, Path]:
    """One boot: a shell payload reporting its cwd and env, writing both streams, exit 7."""
    cwd = tmp_path_factory.mktemp("cwd")
    env = {"PATH": os.environ["PATH"], "KILN_TEST_VALUE": TRICKY}
    script = 'pwd; printf "%s" "$KILN_TEST_VALUE"; echo; env | sort; echo to-stderr >&2; exit 7'
    return run_captured(["sh", "-c", script], cwd=cwd, env=env), cwd


def test_exit_status_is_the_payloads(shell_run: tuple[Run, Path]) -> None:
    assert shell_run[0].status == 7


def test_stdout_and_stderr_carried_back(shell_run: tuple[Run, Path]) -> None:
    run, _ = shell_run
    assert "to-stderr" in run.stderr
    assert "to-stderr" not in run.stdout


def test_cwd_honoured(shell_run: tuple[Run, Path]) -> None:
    run, cwd = shell_run
    assert run.stdout.splitlines()[0] == str(cwd.resolve())


def test_env_honoured_exactly_plus_sandbox_flags(shell_run: tuple[Run, Path]) -> None:
    run, _ = shell_run
    assert TRICKY in run.stdout
    names = {line.split("=", 1)[0] for line in run.stdout.splitlines() if "=" in line}
    assert {"KILN_HIL_SANDBOX=1", "KILN_HIL_REQUIRE_VCAN=1"} <= set(run.stdout.splitlines())
    assert "HOME" not in names  # not passed in, so not there: env -i


VCAN_PAYLOAD = textwrap.dedent("""
    import time
    import can
    from hil.rig.vcan import ensure_vcan, kernel_has_vcan, remove_vcan, vcan_available

    with can.Bus(interface="socketcan", channel="vcan0") as tx, \\
            can.Bus(interface="socketcan", channel="vcan0") as rx:
        tx.send(can.Message(arbitration_id=0x123, data=b"kiln", is_extended_id=False))
        got = rx.recv(2.0)
        assert got is not None and got.arbitration_id == 0x123 and bytes(got.data) == b"kiln"
        task = tx.send_periodic(can.Message(arbitration_id=0x124, is_extended_id=False), 0.01)
        deadline, n = time.monotonic() + 0.5, 0
        while time.monotonic() < deadline:
            n += rx.recv(0.1) is not None
        task.stop()
        assert n >= 20, n
    assert kernel_has_vcan()
    ensure_vcan("vcan1")
    assert vcan_available("vcan1")
    remove_vcan("vcan1")
    assert not vcan_available("vcan1")
    print("vcan-ok")
""")


def test_python_can_on_vcan0_inside(tmp_path: Path) -> None:
    script = tmp_path / "payload.py"
    script.write_text(VCAN_PAYLOAD)
    run = run_captured([PY, str(script)], cwd=ROOT)
    assert (run.status, run.stdout.strip()) == (0, "vcan-ok"), run.stderr


def test_missing_uml_names_the_install_command(tmp_path: Path) -> None:
    with pytest.raises(SandboxError, match=re.escape(INSTALL_HINT)):
        find_uml(tmp_path / "linux.uml")
    with pytest.raises(SandboxError, match=re.escape(INSTALL_HINT)):
        run_in_sandbox(["true"], uml=tmp_path / "linux.uml")


def test_missing_modules_name_the_install_command(tmp_path: Path) -> None:
    with pytest.raises(SandboxError, match=re.escape(INSTALL_HINT)):
        find_uml(modules_root=tmp_path)


def uml_processes(umid: str) -> list[int]:
    """PIDs of live processes whose command line names ``umid``."""
    pids = []
    for proc in Path("/proc").iterdir():
        with contextlib.suppress(OSError):
            if proc.name.isdigit() and f"umid={umid}".encode() in (proc / "cmdline").read_bytes():
                pids.append(int(proc.name))
    return pids


def test_timeout_kills_the_guest() -> None:
    with pytest.raises(SandboxError, match=r"timed out after 4 s") as info:
        run_captured(["sleep", "60"], timeout=4)
    umid = re.search(r"sandbox (\S+) timed out", str(info.value)).group(1)  # type: ignore[union-attr]
    assert uml_processes(umid) == []


def test_guest_dying_without_status_reports_kernel_log() -> None:
    with pytest.raises(SandboxError, match=r"without reporting(.|\n)*kernel log"):
        run_captured(["poweroff", "-f"])


def test_guest_cpu_choice() -> None:
    assert guest_cpu(None, {0, 1}, {}) == 1 and guest_cpu(None, {3}, {3: 2}) == 3
    assert guest_cpu(None, {0, 1}, {1: 1}) == 0  # the CPU another sandbox is not on
    assert guest_cpu(None, {0, 1, 2}, {0: 1, 1: 1, 2: 2}) == 1
    assert guest_cpu(0, {0, 1}) == 0 and guest_cpu(-1, {0, 1}) is None
    with pytest.raises(SandboxError, match=r"--cpu 5: not one of this process's CPUs \(0, 1\)"):
        guest_cpu(5, {0, 1})


def test_the_guest_runs_pinned_to_its_cpu() -> None:
    cpu = min(os.sched_getaffinity(0))
    result: list[int] = []
    t = threading.Thread(
        target=lambda: result.append(run_in_sandbox(["sleep", "6"], timeout=60, cpu=cpu))
    )
    t.start()
    mine = f"umid=kiln-hil-{os.getpid()}-".encode()
    seen: dict[int, str] = {}
    deadline = time.monotonic() + 30
    while t.is_alive() and time.monotonic() < deadline and len(seen) < 2:
        for proc in Path("/proc").iterdir():
            try:
                if proc.name.isdigit() and mine in (proc / "cmdline").read_bytes():
                    status = (proc / "status").read_text()
                    seen[int(proc.name)] = re.search(r"Cpus_allowed_list:\s*(\S+)", status).group(1)  # type: ignore[union-attr]
            except OSError:
                continue
        time.sleep(0.2)
    t.join()
    assert result == [0]
    assert seen and set(seen.values()) == {str(cpu)}, seen


def test_two_sandboxes_at_once_each_with_its_vcan0_on_different_cpus() -> None:
    """Two guests at once: each has a vcan0 of its own that carries a frame, both exit 0,
    and (on a machine with two CPUs, as this one and CI are) the second goes to the CPU
    the first is not on."""
    payload = (
        "import can, time\n"
        "with can.Bus(interface='socketcan', channel='vcan0', receive_own_messages=True)"
        " as b:\n"
        "    b.send(can.Message(arbitration_id=1)); assert b.recv(2.0) is not None\n"
        "time.sleep(6)\n"
    )
    results: list[int] = []

    def one() -> None:
        results.append(run_in_sandbox([PY, "-c", payload], timeout=60))

    def ours() -> dict[int, int]:
        """The guest processes per CPU beyond those of sandboxes already running."""
        now = sandbox_guests_per_cpu()
        return {c: n - others.get(c, 0) for c, n in now.items() if n > others.get(c, 0)}

    others = sandbox_guests_per_cpu()  # other jobs' sandboxes on this machine
    threads = [threading.Thread(target=one) for _ in range(2)]
    threads[0].start()
    deadline = time.monotonic() + 20
    while not ours() and time.monotonic() < deadline:
        time.sleep(0.1)
    first = ours()
    threads[1].start()
    time.sleep(3)
    both = ours()
    for t in threads:
        t.join()
    assert results == [0, 0]
    if len(os.sched_getaffinity(0)) >= 2:  # one CPU: nothing to choose
        assert len(first) == 1 and len(both) == 2, (first, both)


def test_cli_streams_live_and_forwards_sigterm() -> None:
    """Output arrives while the guest runs; SIGTERM stops the payload (status 143)."""
    hil = "import sys; from hil.cli import main; sys.exit(main(sys.argv[1:]))"
    cmd = [
        PY,
        "-c",
        hil,
        "sandbox",
        "--timeout",
        "60",
        "--",
        PY,
        "-c",
        "import time; print('ready'); time.sleep(60)",
    ]
    with subprocess.Popen(
        cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    ) as proc:
        assert proc.stdout is not None
        assert proc.stdout.readline() == "ready\n"  # while the payload still sleeps
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 143
