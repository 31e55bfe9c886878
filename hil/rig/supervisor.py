"""Start, watch and stop the rig's processes (in the manner of honcho's manager).

Each child is started with a ready file it writes once running; ``start``
waits for it (or for the child's death, or a timeout).  ``watch`` returns as
soon as any child exits; ``stop_all`` sends SIGTERM to every child still
running, waits a grace period and then kills stragglers.  A child's output
goes to its own log file in the run directory; the tail is quoted when it dies.

Every child dies with the supervisor (:mod:`hil.runtime.pdeath`): a ``hil up`` that is
SIGKILLed leaves no emulator broadcasting on the bus and no recorder holding its port.
The child gets SIGTERM, so that it still ends cleanly (the controller's last SAFE
frame, the emulator's trace, the recorder's file).
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from hil.errors import HilError
from hil.runtime.pdeath import preexec

log = logging.getLogger("hil.up")


class ChildFailed(HilError):
    """A child of ``hil up`` died, or did not become ready in time."""


@dataclass
class Child:
    name: str
    argv: Sequence[str]
    run_dir: Path
    env: dict[str, str] | None = None
    nice: int = 0  # > 0: lower priority (telemetry must never starve the control path)
    proc: subprocess.Popen | None = field(default=None, repr=False)
    started: float = 0.0

    @property
    def ready_file(self) -> Path:
        return self.run_dir / f"{self.name}.ready"

    @property
    def log_file(self) -> Path:
        return self.run_dir / f"{self.name}.log"

    @property
    def summary_file(self) -> Path:
        return self.run_dir / f"{self.name}.json"

    def tail(self, n: int = 12) -> str:
        try:
            lines = self.log_file.read_text(errors="replace").splitlines()
        except OSError:
            return "(no log)"
        return "\n".join(f"    {ln}" for ln in lines[-n:])

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.poll()


def describe_exit(rc: int) -> str:
    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exited with status {rc}"


def shutdown_budget(children: int, grace: float, *, after: float = 30.0) -> float:
    """Wall s a supervisor may take to stop ``children`` one after another, each given
    ``grace``, plus ``after`` for what follows (its report, the recording's review):
    what a caller must wait before it kills the supervisor's guest."""
    return children * grace + after


class Supervisor:
    def __init__(
        self, run_dir: Path, *, grace: float = 8.0, stop: Callable[[], bool] = lambda: False
    ) -> None:
        self.run_dir = run_dir
        self.grace = grace
        self.stop = stop
        self.children: list[Child] = []

    def spawn(self, child: Child) -> Child:
        """Start a child without waiting for it (see :meth:`wait_ready`)."""
        child.ready_file.unlink(missing_ok=True)
        fh = child.log_file.open("wb")
        nice = child.nice
        # Started from the main thread, so that the parent-death signal fires when the
        # supervisor's process dies, not when some worker thread ends.
        child.proc = subprocess.Popen(
            list(child.argv),
            stdout=fh,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=child.env,
            start_new_session=True,
            preexec_fn=preexec(signal.SIGTERM, then=(lambda: os.nice(nice)) if nice else None),
        )
        fh.close()
        child.started = time.monotonic()
        self.children.append(child)
        return child

    def start(self, child: Child, *, ready_timeout: float = 30.0) -> Child:
        """Start a child and wait until it is ready."""
        return self.wait_ready(self.spawn(child), ready_timeout=ready_timeout)

    def start_all(self, children: list[Child], *, ready_timeout: float = 30.0) -> None:
        """Start children together (their start-up costs overlap), then wait for each."""
        for c in children:
            self.spawn(c)
        for c in children:
            self.wait_ready(c, ready_timeout=ready_timeout)

    def wait_ready(self, child: Child, *, ready_timeout: float = 30.0) -> Child:
        deadline = child.started + ready_timeout
        while not child.ready_file.exists():
            for other in self.children:  # any child dying ends the wait, not only this one
                orc = other.returncode
                if other is not child and orc is not None:
                    raise ChildFailed(
                        f"{other.name} {describe_exit(orc)} while {child.name} "
                        f"was starting; its log ({other.log_file}):\n"
                        f"{other.tail()}"
                    )
            rc = child.returncode
            if rc is not None:
                raise ChildFailed(
                    f"{child.name} {describe_exit(rc)} before it was ready; "
                    f"its log ({child.log_file}):\n{child.tail()}"
                )
            if self.stop():
                raise KeyboardInterrupt
            if time.monotonic() > deadline:
                raise ChildFailed(
                    f"{child.name} not ready after {ready_timeout:g} s; its log "
                    f"({child.log_file}):\n{child.tail()}"
                )
            time.sleep(0.02)
        log.info("%s ready after %.2f s", child.name, time.monotonic() - child.started)
        return child

    def watch(
        self,
        *,
        until: Callable[[], bool] = lambda: False,
        tick: Callable[[], None] = lambda: None,
        period: float = 0.1,
    ) -> Child | None:
        """Block until a child exits (returned) or ``until()``/``stop()`` (None)."""
        while True:
            for c in self.children:
                if c.returncode is not None:
                    return c
            if until() or self.stop():
                return None
            tick()
            time.sleep(period)

    def wait(self, child: Child, timeout: float) -> int | None:
        assert child.proc is not None
        try:
            return child.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def stop_one(self, child: Child, *, sig: int = signal.SIGTERM) -> int:
        """Signal a child and wait up to the grace period; then kill it."""
        assert child.proc is not None
        if child.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(child.proc.pid, sig)
            if self.wait(child, self.grace) is None:
                log.warning("%s did not stop within %.0f s: killing it", child.name, self.grace)
                child.proc.kill()
                child.proc.wait()
        return child.proc.returncode

    def stop_all(self, order: Sequence[str] | None = None) -> dict[str, int]:
        """Stop children one after another in ``order`` (default: reverse start order), so
        the recorder, started first, stops last and keeps every sample of the others."""
        names = list(order) if order else [c.name for c in reversed(self.children)]
        names += [c.name for c in reversed(self.children) if c.name not in names]
        by_name = {c.name: c for c in self.children}
        return {n: self.stop_one(by_name[n]) for n in names if n in by_name}
