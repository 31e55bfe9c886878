"""Warm standby: a process started ahead of time that waits for SIGUSR1 to go on.

``hil up`` starts a replacement daemon (or a babbling node) before the fault that
needs it, so that its imports and bus set-up are done when the fault starts.  The
child says it is waiting by writing ``<ready-file>.standby``; the parent reads that
file, then sends SIGUSR1.
"""

from __future__ import annotations

import logging
import signal
import time
from collections.abc import Callable
from pathlib import Path

from hil.runtime.process import write_atomic

log = logging.getLogger(__name__)


def standby_file(ready_file: Path) -> Path:
    """The file a child on standby writes beside its ready file."""
    return ready_file.with_name(ready_file.name + ".standby")


def stand_by(ready_file: Path | None, stop: Callable[[], bool]) -> bool:
    """Say so (``<ready-file>.standby``) and wait for SIGUSR1; False when ``stop()``
    turns true first."""
    # A plain flag, polled: the handler runs in this (the main) thread, which an
    # Event's wait may hold the Event's own lock in; go.set() there would deadlock.
    go: list[int] = []
    signal.signal(signal.SIGUSR1, lambda s, _f: go.append(s))
    if ready_file is not None:
        write_atomic(standby_file(ready_file), "standby\n")
    log.info("standing by: SIGUSR1 starts")
    while not go:
        if stop():
            return False
        time.sleep(0.02)
    log.info("SIGUSR1: starting")
    return True
