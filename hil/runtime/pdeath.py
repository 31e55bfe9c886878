"""Children that die with their parent: Linux's parent-death signal.

A child of ``hil up`` runs in a POSIX session of its own (a Ctrl-C in the terminal
reaches the supervisor only, which stops the children in order).  Without more, a
``hil up`` that is SIGKILLed leaves them running: an emulator that keeps broadcasting
on the bus, a recorder that holds its Zenoh port.  :func:`preexec` returns the
``preexec_fn`` of :class:`subprocess.Popen` that asks the kernel
(``prctl(PR_SET_PDEATHSIG)``) to send the child a signal when its parent dies, and
sends it at once if the parent died before the request was made.

The signal is tied to the *thread* that forked the child: children must be started
from a thread that lives as long as the supervisor (the main thread).
"""

from __future__ import annotations

import ctypes
import os
import signal
from collections.abc import Callable

PR_SET_PDEATHSIG = 1
PR_GET_PDEATHSIG = 2

# Loaded here, in the parent: the forked child must not dlopen (it may hold locks).
_libc = ctypes.CDLL(None, use_errno=True)
_prctl = _libc.prctl


def die_with_parent(sig: int = signal.SIGTERM, *, parent: int | None = None) -> None:
    """Ask for ``sig`` when this process's parent dies; if ``parent`` (its pid) is
    already gone (this process was re-parented), send ``sig`` to itself now."""
    if _prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"prctl(PR_SET_PDEATHSIG): {os.strerror(err)}")
    if parent is not None and os.getppid() != parent:
        os.kill(os.getpid(), sig)


def pdeath_signal() -> int:
    """The parent-death signal this process has asked for (0: none)."""
    value = ctypes.c_int(0)
    if _prctl(PR_GET_PDEATHSIG, ctypes.byref(value), 0, 0, 0) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"prctl(PR_GET_PDEATHSIG): {os.strerror(err)}")
    return value.value


def preexec(
    sig: int = signal.SIGTERM, *, then: Callable[[], object] | None = None
) -> Callable[[], None]:
    """A ``preexec_fn`` that makes the child die with this process (``sig``), then runs
    ``then`` (a nice value, a CPU affinity).  The parent-death request survives exec."""
    parent = os.getpid()

    def run() -> None:
        die_with_parent(sig, parent=parent)
        if then is not None:
            then()

    return run
