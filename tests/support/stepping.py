"""What the tests that drive the daemons cycle by cycle share: a clock the test moves,
and a pair of nodes on a fresh python-can virtual bus (kernel-like receive timestamps
kept, so the E2E receive side sees the arrival times the test sets)."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from contextlib import contextmanager

import can

from hil.runtime.node import Clock


class FakeClock:
    """Monotonic time the test sets (``now``); sleeping advances it; wall = epoch + now."""

    def __init__(self, now: float = 50.0, *, epoch: float = 1.7e9) -> None:
        self.now = now
        self.epoch = epoch

    def monotonic(self) -> float:
        return self.now

    def wall(self) -> float:
        return self.epoch + self.now

    def sleep(self, dt: float) -> None:
        self.now += dt

    def clock(self) -> Clock:
        return Clock(self.monotonic, self.wall, self.sleep)


@contextmanager
def virtual_pair(prefix: str = "step") -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """Two buses on one new virtual channel; both shut down on exit."""
    channel = f"{prefix}-{uuid.uuid4().hex[:8]}"
    pair = [can.Bus(interface="virtual", channel=channel, preserve_timestamps=True) for _ in "ab"]
    try:
        yield pair[0], pair[1]
    finally:
        for b in pair:
            b.shutdown()
