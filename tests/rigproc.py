"""Start and stop the rig's daemons as real processes, for the vcan tests (not a test).

``start("emulator", tmp_path, "--speed", "4", ...)`` runs
``python -m hil.cli --log-level INFO emulator --interface socketcan --channel vcan0
--ready-file ... --summary ... --no-telemetry [--trace ...] ARGS`` with every file in a
private folder under ``tmp_path``, stdout and stderr to one log file there.
:meth:`Daemon.wait_ready` waits for the ready file (and fails with the log tail if
the process dies first or the timeout passes); :meth:`Daemon.stop` sends SIGTERM,
waits and returns the summary JSON; :meth:`Daemon.kill` is SIGKILL.  ``running()``
is the context manager: whatever happens in its body, the process is gone after it.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Startup in the UML guest takes ~5 s (imports at ~20 µs a syscall); give it room.
READY_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 30.0
EXIT_SIGTERM = 128 + signal.SIGTERM  # 143: the daemons' exit code after SIGTERM

_serial = itertools.count()


class Daemon:
    """One daemon process and its files."""

    def __init__(self, role: str, workdir: Path, argv: list[str], *, trace: bool) -> None:
        self.role = role
        self.dir = workdir
        self.ready_file = workdir / "ready"
        self.summary_file = workdir / "summary.json"
        self.trace_file = workdir / "trace.npz" if trace else None
        self.log_file = workdir / "log.txt"
        self.argv = argv
        self._log = self.log_file.open("wb")
        self.started = time.monotonic()
        self.proc = subprocess.Popen(argv, cwd=ROOT, stdin=subprocess.DEVNULL,
                                     stdout=self._log, stderr=subprocess.STDOUT)
        self.ready_at: float | None = None  # time.monotonic() when the ready file appeared

    # ------------------------------------------------------------------ state
    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        return self.proc.poll()

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log_text(self) -> str:
        self._log.flush()
        return self.log_file.read_text(errors="replace") if self.log_file.exists() else ""

    def log_tail(self, lines: int = 40) -> str:
        return "\n".join(self.log_text().splitlines()[-lines:])

    def _fail(self, why: str) -> None:
        pytest.fail(f"{self.role} (pid {self.pid}): {why}\n"
                    f"command: {' '.join(self.argv)}\n--- log tail ---\n{self.log_tail()}",
                    pytrace=False)

    # ------------------------------------------------------------------ lifecycle
    def wait_ready(self, timeout: float = READY_TIMEOUT_S) -> Daemon:
        deadline = time.monotonic() + timeout
        while not self.ready_file.exists():
            if not self.alive():
                self._fail(f"exited with {self.returncode} before it was ready")
            if time.monotonic() > deadline:
                self._fail(f"not ready after {timeout:.0f} s")
            time.sleep(0.05)
        self.ready_at = time.monotonic()
        return self

    def wait(self, timeout: float) -> int:
        """Wait for the process to end by itself; fail with the log tail if it does not."""
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self._fail(f"still running after {timeout:.0f} s")
            raise  # unreachable: pytest.fail raises

    def signal(self, sig: int) -> None:
        if self.alive():
            os.kill(self.pid, sig)

    def stop(self, timeout: float = STOP_TIMEOUT_S, *, expect_rc: int | None = EXIT_SIGTERM
             ) -> dict[str, Any]:
        """SIGTERM, wait for the exit, check the exit code, return the summary JSON."""
        self.signal(signal.SIGTERM)
        rc = self.wait(timeout)
        if expect_rc is not None and rc != expect_rc:
            self._fail(f"exit code {rc} after SIGTERM, expected {expect_rc}")
        return self.summary()

    def kill(self) -> int:
        """SIGKILL (no summary, no trace, no last words on the bus); returns the exit code."""
        self.signal(signal.SIGKILL)
        return self.proc.wait(STOP_TIMEOUT_S)

    def summary(self) -> dict[str, Any]:
        if not self.summary_file.exists():
            self._fail(f"no summary file {self.summary_file}")
        return json.loads(self.summary_file.read_text())

    def trace(self) -> dict[str, Any]:
        """The emulator's --trace arrays (t, x1, x2, w1, w2, u1, u2, m1, m2, mode,
        control_start) as numpy arrays / a float."""
        import numpy as np

        if self.trace_file is None or not self.trace_file.exists():
            self._fail(f"no trace file {self.trace_file}")
        assert self.trace_file is not None
        with np.load(self.trace_file) as z:
            out = {k: z[k] for k in z.files}
        out["control_start"] = float(out["control_start"])
        return out

    def cleanup(self) -> None:
        if self.alive():
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(STOP_TIMEOUT_S)
        self._log.close()


def start(role: str, tmp_path: Path, *args: str, channel: str = "vcan0", trace: bool = False,
          name: str | None = None, telemetry: bool = False,
          netns: str | None = None) -> Daemon:
    """Start ``hil emulator`` or ``hil controller`` (not waiting for it to be ready).

    ``telemetry``: publish over Zenoh (default ``--no-telemetry``); ``netns``: run in
    that network namespace (``ip netns exec NAME ...``, which execs: same pid).
    """
    if role not in ("emulator", "controller"):
        raise ValueError(f"role must be emulator or controller, not {role!r}")
    workdir = tmp_path / f"{name or role}-{next(_serial)}"
    workdir.mkdir(parents=True)
    argv = [] if netns is None else ["ip", "netns", "exec", netns]
    argv += [sys.executable, "-m", "hil.cli", "--log-level", "INFO", role,
             "--interface", "socketcan", "--channel", channel,
             "--ready-file", str(workdir / "ready"), "--summary", str(workdir / "summary.json")]
    if not telemetry:
        argv.append("--no-telemetry")
    if trace:
        if role != "emulator":
            raise ValueError("only the emulator writes a trace")
        argv += ["--trace", str(workdir / "trace.npz")]
    argv += list(args)
    return Daemon(role, workdir, argv, trace=trace)


@contextlib.contextmanager
def running(role: str, tmp_path: Path, *args: str, ready: bool = True,
            **kwargs: Any) -> Iterator[Daemon]:
    """``start`` (+ ``wait_ready``); on leaving, SIGKILL the process if still alive."""
    d = start(role, tmp_path, *args, **kwargs)
    try:
        if ready:
            d.wait_ready()
        yield d
    finally:
        d.cleanup()
