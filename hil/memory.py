"""Resident memory of the rig's processes over a run (for ``hil up`` and the soak).

Linux only: ``VmRSS`` from ``/proc/PID/status``.  A process is followed by name
(``emulator``, ``controller``, ...); one that is restarted (a killed daemon's
replacement) starts a new series, so the growth of each series is that of one
process from its first sample to its last.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path


def rss_kib(pid: int) -> int | None:
    """VmRSS of ``pid`` in KiB, None once it is gone (or on a system without /proc)."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


@functools.cache
def _malloc_trim() -> Callable[[int], int] | None:
    name = ctypes.util.find_library("c")
    try:
        fn = ctypes.CDLL(name or "libc.so.6").malloc_trim
    except (OSError, AttributeError):  # not glibc
        return None
    fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
    return fn


def trim_heap() -> bool:
    """Hand the C heap's free pages back to the OS (glibc ``malloc_trim(0)``).

    A long-running process whose allocations come and go (the recorder's buffers,
    between writes) otherwise keeps the free space of its heap resident: glibc only
    returns the top of the heap on its own.  True if it ran, False where there is no
    malloc_trim (not glibc).
    """
    fn = _malloc_trim()
    if fn is None:
        return False
    fn(0)
    return True


@dataclass
class Series:
    """The RSS samples of one process: (wall time, KiB)."""

    name: str
    pid: int
    samples: list[tuple[float, int]] = field(default_factory=list)

    def summary(self, *, warm_s: float) -> dict[str, object]:
        """First, last and peak RSS in MiB, and the growth from the first sample, from
        the first one at least ``warm_s`` after it (start-up allocations done) and over
        the second half of the span (a leak keeps growing there; a high-water mark
        reached early does not)."""
        if not self.samples:
            return {"pid": self.pid, "samples": 0}
        t0, first = self.samples[0]
        last = self.samples[-1][1]
        warm = next((kib for t, kib in self.samples if t - t0 >= warm_s), None)
        mib = 1.0 / 1024.0
        out: dict[str, object] = {
            "pid": self.pid, "samples": len(self.samples),
            "span_s": round(self.samples[-1][0] - t0, 1),
            "rss_start_MiB": round(first * mib, 2), "rss_end_MiB": round(last * mib, 2),
            "rss_peak_MiB": round(max(k for _, k in self.samples) * mib, 2),
            "growth_MiB": round((last - first) * mib, 2)}
        if warm is not None:
            out["warm_s"] = warm_s
            out["rss_warm_MiB"] = round(warm * mib, 2)
            out["growth_after_warm_MiB"] = round((last - warm) * mib, 2)
        span = self.samples[-1][0] - t0
        mid = next(kib for t, kib in self.samples if t - t0 >= span / 2)
        out["growth_second_half_MiB"] = round((last - mid) * mib, 2)
        return out


class MemoryLog:
    """Samples the RSS of named processes at most every ``period_s`` (wall)."""

    def __init__(self, period_s: float = 1.0, *, clock=time.monotonic) -> None:
        self.period_s = period_s
        self.clock = clock
        self.series: list[Series] = []
        self._last = -float("inf")

    def sample(self, procs: dict[str, int], *, force: bool = False) -> None:
        """One sample of each ``name -> pid`` (alive ones), if the period has passed."""
        now = self.clock()
        if not force and now - self._last < self.period_s:
            return
        self._last = now
        for name, pid in procs.items():
            kib = rss_kib(pid)
            if kib is None:
                continue
            s = next((s for s in reversed(self.series) if s.name == name), None)
            if s is None or s.pid != pid:
                s = Series(name, pid)
                self.series.append(s)
            s.samples.append((now, kib))

    def write_csv(self, path: Path) -> None:
        """Every sample: ``name,pid,t_s,rss_kib`` (t from the first sample of all)."""
        t0 = min((s.samples[0][0] for s in self.series if s.samples), default=0.0)
        with path.open("w") as fh:
            fh.write("name,pid,t_s,rss_kib\n")
            for s in self.series:
                fh.writelines(f"{s.name},{s.pid},{t - t0:.1f},{kib}\n" for t, kib in s.samples)

    def report(self, *, warm_s: float = 30.0) -> dict[str, list[dict[str, object]]]:
        """``name -> [summary of each process of that name, in start order]``."""
        out: dict[str, list[dict[str, object]]] = {}
        for s in self.series:
            out.setdefault(s.name, []).append(s.summary(warm_s=warm_s))
        return out
