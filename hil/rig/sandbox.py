"""The vcan sandbox: run a command inside a User-Mode Linux guest that has vcan0.

Many kernels (containers, CI runners, this project's own machines) have no CAN
support at all.  Debian's ``linux.uml`` is a Linux kernel that runs as an ordinary
process; booted with the host's root as ``hostfs`` it sees the host's files (the
venv, the project, the output folder) and has a real SocketCAN stack, so
``run_in_sandbox(["python", "-m", "pytest", "-m", "vcan"])`` runs the vcan tests
for real without touching the host's network configuration.

How one run works:

* A private run directory (on the host, under the temp dir) holds the generated
  init script, the payload's ``stdout``/``stderr`` files, its ``status`` and the
  kernel console log.  The guest writes those through hostfs; the host tails the
  output files while the guest runs, so output streams live.
* Inside the guest ``/proc``, ``/sys``, a tmpfs on ``/dev/shm`` (Zenoh's
  shared-memory transport) and on ``/run`` are mounted; ``/dev`` is the guest's own
  devtmpfs.  ``/tmp`` is deliberately *not* replaced: it is the host's ``/tmp``,
  so files a test writes there (``tmp_path``) are visible on both sides.  The
  flip side: paths under ``/run`` or ``/dev/shm`` are the guest's own.
* The guest has loopback (IPv4 only) and the vcan channels asked for; no other
  network, unless the caller gives it a point-to-point link to the host
  (:mod:`hil.rig.hostlink`, its ``eth0``), which goes nowhere else.  ``veth`` is
  loaded too, so a payload (root in the guest) can make
  network namespaces joined by veth pairs (``ip netns add``; see
  tests/vcan/test_multihost.py); they exist only inside the guest.
* The payload's exit status, not the guest's, is returned.  SIGINT/SIGTERM to the
  host process are forwarded to the payload; if it does not exit within a grace
  period, or on a second signal, the guest is killed.  No UML process outlives
  the call, nor the caller: UML gets SIGTERM when its parent dies (its own handler
  then kills its helper processes and the guest with them), so a SIGKILLed
  ``hil up`` leaves no guest running its rig.
"""

from __future__ import annotations

import contextlib
import logging
import os
import secrets
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from hil.errors import SandboxError
from hil.rig.cpu import guest_cpu
from hil.rig.guest import GuestPlan, check_command, payload_env, render_init, run_dir_base
from hil.rig.hostlink import HostLink
from hil.rig.uml import OPTIONAL_MODULES, REQUIRED_MODULES, find_uml, modules_dir
from hil.runtime.pdeath import preexec

log = logging.getLogger(__name__)

POLL_S = 0.05
#: Wall s a payload has after SIGINT/SIGTERM before the guest is killed, unless the
#: caller gives its own (``hil up`` gives the time its own shutdown takes).
GRACE_S = 10.0
KILL_WAIT_S = 5.0
LOG_TAIL_LINES = 30


@dataclass
class _Tail:
    """Copies what is appended to ``path`` onto ``sink`` (the caller's stream)."""

    path: Path
    sink: IO[Any]
    _file: IO[bytes] | None = field(default=None, repr=False)

    def pump(self) -> None:
        if self._file is None:
            try:
                self._file = self.path.open("rb")
            except FileNotFoundError:
                return
        data = self._file.read()
        if data:
            _write_bytes(self.sink, data)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()


def _write_bytes(sink: IO[Any], data: bytes) -> None:
    buffer = getattr(sink, "buffer", None)
    if buffer is not None:
        sink.flush()
        buffer.write(data)
        buffer.flush()
    else:
        sink.write(data.decode(errors="replace"))
        sink.flush()


class _Signals:
    """Records SIGINT/SIGTERM while a sandbox runs (handlers only set a flag)."""

    def __init__(self) -> None:
        self.received: list[signal.Signals] = []
        self._previous: dict[signal.Signals, Any] = {}

    def _handler(self, signum: int, _frame: object) -> None:
        self.received.append(signal.Signals(signum))

    @contextlib.contextmanager
    def installed(self) -> Iterator[_Signals]:
        """Install the handlers if on the main thread (elsewhere signals can't be set)."""
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handler)
        try:
            yield self
        finally:
            for sig, previous in self._previous.items():
                signal.signal(sig, previous)


def _kernel_log_tail(path: Path, lines: int = LOG_TAIL_LINES) -> str:
    try:
        text = path.read_text(errors="replace")
    except FileNotFoundError:
        return "(no kernel log)"
    return "\n".join(text.splitlines()[-lines:])


def _stop_uml(proc: subprocess.Popen[bytes]) -> None:
    """Terminate UML (it cleans up its helper processes), then kill the whole group."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(KILL_WAIT_S)
        except subprocess.TimeoutExpired:
            log.warning("UML %d ignored SIGTERM; killing its process group", proc.pid)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def _uml_argv(
    uml: Path, *, mem: str, init: Path, umid: str, uml_dir: Path, link: HostLink | None = None
) -> list[str]:
    return [
        str(uml),
        f"mem={mem}",
        "rootfstype=hostfs",
        "rootflags=/",
        "rw",
        f"init={init}",
        "con=null",
        "con0=null,fd:1",
        f"umid={umid}",
        f"uml_dir={uml_dir}",
        *([link.uml_arg()] if link is not None else []),
    ]


def _supervise(
    proc: subprocess.Popen[bytes],
    run_dir: Path,
    tails: list[_Tail],
    deadline: float | None,
    signals: _Signals,
    grace: float = GRACE_S,
) -> str | None:
    """Pump output until UML exits; return why it was stopped early, or None."""
    forwarded = 0
    grace_until: float | None = None
    while proc.poll() is None:
        for tail in tails:
            tail.pump()
        now = time.monotonic()
        if len(signals.received) > forwarded:
            if forwarded:  # a second signal: stop waiting
                return f"stopped by a second {signals.received[-1].name}"
            sig = signals.received[0]
            (run_dir / "stop").write_text(sig.name.removeprefix("SIG"))
            log.info("forwarding %s to the sandbox payload", sig.name)
            forwarded = len(signals.received)
            grace_until = now + grace
        if grace_until is not None and now > grace_until:
            return f"payload did not exit within {grace:g} s of {signals.received[0].name}"
        if deadline is not None and now > deadline:
            return "timeout"
        time.sleep(POLL_S)
    return None


def run_in_sandbox(
    cmd: list[str],
    *,
    cwd: Path | None = None,
    env: dict[str, str] | None = None,
    timeout: float | None = None,
    mem: str = "1500M",
    channels: tuple[str, ...] = ("vcan0",),
    uml: str | Path | None = None,
    cpu: int | None = None,
    link: HostLink | None = None,
    grace: float = GRACE_S,
) -> int:
    """Run ``cmd`` inside a UML guest with vcan ``channels`` up; return its exit status.

    The guest is pinned to one host CPU (:func:`guest_cpu`).  With ``link``
    (:func:`hil.rig.hostlink.host_link`) its ``eth0`` is the guest's end of that link.

    ``cwd`` defaults to the current directory and ``env`` to ``os.environ`` (so a
    venv's python works inside), plus ``KILN_HIL_SANDBOX=1`` and
    ``KILN_HIL_REQUIRE_VCAN=1``.  The payload's stdout/stderr stream live to
    ``sys.stdout``/``sys.stderr``.  ``timeout`` (seconds, boot included) kills the
    guest and raises :class:`SandboxError`, as does a guest that dies without
    reporting a status.  ``grace``: wall s the payload has to exit after a forwarded
    SIGINT/SIGTERM before the guest is killed (a payload that stops children one after
    another, each with a grace of its own, needs their sum).
    """
    binary = find_uml(uml)
    kernel = modules_dir(binary)
    work_dir = Path.cwd() if cwd is None else Path(cwd)
    merged_env = payload_env(env)
    check_command(cmd, merged_env, work_dir)
    pin = guest_cpu(cpu)
    run_dir = Path(tempfile.mkdtemp(prefix="kiln-hil-sandbox-", dir=run_dir_base()))
    try:
        plan = GuestPlan(
            run_dir=run_dir,
            modules=tuple(kernel / m for m in REQUIRED_MODULES),
            optional_modules=tuple(kernel / m for m in OPTIONAL_MODULES),
            channels=tuple(channels),
            cwd=work_dir.resolve(),
            env=merged_env,
            cmd=tuple(cmd),
            eth0=None if link is None else f"{link.guest}/{link.prefix}",
        )
        return _boot(binary, plan, mem=mem, timeout=timeout, cpu=pin, link=link, grace=grace)
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)


def _boot(
    binary: Path,
    plan: GuestPlan,
    *,
    mem: str,
    timeout: float | None,
    cpu: int | None = None,
    link: HostLink | None = None,
    grace: float = GRACE_S,
) -> int:
    run_dir = plan.run_dir
    init = run_dir / "init.sh"
    init.write_text(render_init(plan))
    init.chmod(0o755)
    umid = f"kiln-hil-{os.getpid()}-{secrets.token_hex(4)}"
    argv = _uml_argv(binary, mem=mem, init=init, umid=umid, uml_dir=run_dir / "uml", link=link)
    console = run_dir / "console.log"
    tails = [_Tail(run_dir / "stdout", sys.stdout), _Tail(run_dir / "stderr", sys.stderr)]
    deadline = None if timeout is None else time.monotonic() + timeout
    log.debug("booting sandbox %s on CPU %s: %s", umid, cpu, shlex.join(argv))
    with console.open("wb") as log_file, _Signals().installed() as signals:
        proc = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=log_file,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=preexec(
                signal.SIGTERM,
                then=None if cpu is None else (lambda: os.sched_setaffinity(0, {cpu})),
            ),
        )
        try:
            stopped = _supervise(proc, run_dir, tails, deadline, signals, grace)
        finally:
            _stop_uml(proc)
            for tail in tails:
                tail.pump()
                tail.close()
    try:
        return _result(run_dir, umid, stopped, timeout, proc.returncode)
    except SandboxError as exc:
        if signals.received:  # killed after a signal: exit like the shell would
            exc.exit_code = 128 + signals.received[0].value
        raise


def _result(
    run_dir: Path, umid: str, stopped: str | None, timeout: float | None, uml_rc: int | None
) -> int:
    """The payload's status, or the SandboxError saying why there is none."""
    status = run_dir / "status"
    if status.is_file() and status.read_text().strip():
        return int(status.read_text().strip())
    if stopped == "timeout":
        raise SandboxError(f"sandbox {umid} timed out after {timeout:g} s and was killed")
    if stopped is not None:
        raise SandboxError(f"sandbox {umid} killed: {stopped}")
    tail = _kernel_log_tail(run_dir / "console.log")
    setup = run_dir / "setup-error"
    if setup.is_file():
        raise SandboxError(
            f"sandbox {umid} set-up failed: {setup.read_text().strip()}\nkernel log (tail):\n{tail}"
        )
    raise SandboxError(
        f"sandbox {umid} exited (UML status {uml_rc}) without reporting the "
        f"payload's status; kernel log (tail):\n{tail}"
    )
