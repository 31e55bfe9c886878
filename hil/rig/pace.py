"""Can this machine keep the asked speed-up?  Counted on the wire in a run's first seconds.

The emulator sends one PlantTemps per tick it runs, the controller one HeatCmd per
cycle; a tick skipped by an overrun sends nothing.  :class:`WireCounter` counts both on
a raw SocketCAN socket of its own (a thread; no python-can, no decoding) for
``[validity] check_s`` wall seconds once the daemons are ready, from the first frame
of each, and :func:`hil.runtime.validity.pace` judges the count: a loop that ran fewer
of its cycles than ``1 - max_skipped_share`` cannot sustain the speed-up, and ``hil
up`` stops with a clear message instead of reporting figures that do not count.

:func:`probe_speed` is ``--speed auto``: the emulator and the controller run for a
moment at a high speed-up, without telemetry, and the speed-up their count says the
machine sustains (with headroom) is the run's.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import struct
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from hil.runtime.validity import Pace, pace

if TYPE_CHECKING:
    from hil.config.schema import Rig

log = logging.getLogger("hil.up")

_CAN_FRAME = struct.Struct("=IB3x8s")
_FILTER = struct.Struct("=II")
CAN_SFF_MASK = 0x7FF
#: The frames counted: one per cycle of each loop.
COUNTED = ("PlantTemps", "HeatCmd")


#: The early check stops a run that skips more than this multiple of the verdict's bound
#: (``max_skipped_share``): a gross over-speed, not a loaded moment of a run that may
#: still come out VALID (the verdict at the end judges that).
EARLY_FACTOR = 2.0
#: Wall s after a loop's first frame before counting starts: its first moments share
#: the CPU with the other processes' start-up (Zenoh sessions opening).
SETTLE_S = 2.0


class WireCounter:
    """Counts frames by ID on a SocketCAN channel for ``window_s`` wall seconds, from
    ``settle_s`` after the first of each (a daemon thread; :meth:`close` stops it)."""

    def __init__(
        self,
        channel: str,
        ids: Mapping[str, int],
        *,
        window_s: float,
        settle_s: float = SETTLE_S,
        fifo_priority: int = 0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.ids = dict(ids)
        self.fifo_priority = fifo_priority
        self.window_s = window_s
        self.settle_s = settle_s
        self.clock = clock
        self.first: dict[str, float] = {}
        self.last: dict[str, float] = {}
        self.counts: dict[str, int] = {n: 0 for n in ids}
        self._by_id = {i: n for n, i in ids.items()}
        self._stop = threading.Event()
        self._sock = socket.socket(socket.PF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        filters = b"".join(_FILTER.pack(i, CAN_SFF_MASK) for i in ids.values())
        self._sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, filters)
        with contextlib.suppress(OSError):  # a burst between two reads must not be lost
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self._sock.settimeout(0.2)
        self._sock.bind((channel,))
        self._thread = threading.Thread(target=self._run, name="wire-counter", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        if self.fifo_priority > 0:  # above the loops it counts: a saturated CPU must not
            with contextlib.suppress(OSError):  # delay the count (this thread only)
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.fifo_priority))
        while not self._stop.is_set():
            try:
                raw = self._sock.recv(_CAN_FRAME.size)
            except TimeoutError:
                continue
            except OSError:
                return
            now = self.clock()
            can_id = _CAN_FRAME.unpack(raw)[0] & CAN_SFF_MASK
            name = self._by_id.get(can_id)
            if name is None:
                continue
            first = self.first.setdefault(name, now + self.settle_s)
            if first <= now <= first + self.window_s:
                self.counts[name] += 1
                self.last[name] = now
            elif self.done():
                return

    def done(self) -> bool:
        """Every frame has been counted for the whole window."""
        now = self.clock()
        return len(self.first) == len(self.ids) and all(
            now - f > self.window_s for f in self.first.values()
        )

    def counted(self) -> dict[str, tuple[int, float]]:
        """(frames, wall s) of each frame seen so far (the window, or less)."""
        now = self.clock()
        return {
            n: (self.counts[n], min(now - f, self.window_s))
            for n, f in self.first.items()
            if now > f
        }

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self._sock.close()


class PaceCheck:
    """``hil up``'s early check, ticked from its watch loop: None while counting, then the
    verdict once (:func:`hil.runtime.validity.pace`)."""

    def __init__(
        self,
        channel: str,
        *,
        ids: Mapping[str, int],
        period_s: Mapping[str, float],
        speed: float,
        window_s: float,
        max_skipped_share: float,
        give_up_s: float = 60.0,
        fifo_priority: int = 0,
    ) -> None:
        self.counter = WireCounter(channel, ids, window_s=window_s, fifo_priority=fifo_priority)
        self.period_s, self.speed = dict(period_s), speed
        self.max_skipped_share = max_skipped_share
        self.t0 = time.monotonic()
        self.give_up_s = give_up_s
        self.result: Pace | None = None
        # The supervisor's own thread too, while it checks: a loop that saturates the CPU
        # must not delay the stop it calls for (restored once the verdict is in).
        self._policy = _raise_priority(fifo_priority)

    def failed(self) -> bool:
        """The check is done and the machine does not keep the speed-up (stop the run)."""
        self.tick()
        return self.result is not None and not self.result.ok

    def reasons(self) -> list[str]:
        """The check's reason to call the run INVALID (empty while it passes)."""
        return [self.result.message] if self.result is not None and not self.result.ok else []

    def tick(self) -> Pace | None:
        """The verdict: as soon as one loop counted for the whole window cannot keep up;
        else when every loop was counted, or (a loop that never sent, a controller still
        waiting) after ``give_up_s`` on what there is.  None while counting."""
        if self.result is not None:
            return self.result
        counted = self.counter.counted()
        whole = {n: c for n, c in counted.items() if c[1] >= self.counter.window_s}
        verdict = self._judge(whole) if whole else None
        if verdict is None or verdict.ok:
            late = time.monotonic() - self.t0 > self.give_up_s
            if not (self.counter.done() or late):
                return None
            verdict = self._judge(counted)
        self.result = verdict
        self.counter.close()
        self._restore()
        return self.result

    def _judge(self, counted: Mapping[str, tuple[int, float]]) -> Pace:
        return pace(
            speed=self.speed,
            counted=counted,
            period_s=self.period_s,
            max_skipped_share=self.max_skipped_share,
        )

    def _restore(self) -> None:
        if self._policy is not None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, self._policy[0], os.sched_param(self._policy[1]))
            self._policy = None

    def close(self) -> None:
        self.counter.close()
        self._restore()


def _raise_priority(priority: int) -> tuple[int, int] | None:
    """SCHED_FIFO ``priority`` for the calling thread (its children start normal); the
    policy and priority to restore, or None where not permitted or not asked."""
    if priority <= 0:
        return None
    old = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    except OSError:
        return None
    return old


def socketcan_channel(interface: str, channel: str) -> bool:
    """Whether frames on ``channel`` can be counted here (a SocketCAN interface)."""
    if interface != "socketcan" or not hasattr(socket, "PF_CAN"):
        return False
    try:
        with open(f"/sys/class/net/{channel}/type") as fh:
            return fh.read().strip() == "280"  # ARPHRD_CAN
    except OSError:
        return False


def frame_ids(codec: object, names: Sequence[str] = COUNTED) -> dict[str, int]:
    return {n: int(codec.frame_id(n)) for n in names}  # type: ignore[attr-defined]


def start_check(
    rig: Rig,
    config: Path | None,
    *,
    channel: str,
    interface: str,
    speed: float,
    rate_hz: float,
    faults: Sequence[object] = (),
    frames: Sequence[str] = COUNTED,
) -> PaceCheck | None:
    """``hil up``'s early check of this run (None: off, ``check_s = 0``, a bus whose
    frames cannot be counted here, or a fault that starts within the check's window and
    would be taken for the machine's)."""
    from hil.config.dbc import load_codec

    v = rig.validity
    if v.check_s <= 0 or not socketcan_channel(interface, channel):
        return None
    window_sim = 2 * (SETTLE_S + v.check_s) * speed  # sim s from the control's start
    early = [f for f in faults if float(getattr(f, "start_s", 0.0)) < window_sim]
    if early:
        log.info(
            "the early speed check is off: a fault starts within its first %.0f s (sim)",
            window_sim,
        )
        return None
    codec = load_codec(rig, config)
    try:
        return PaceCheck(
            channel,
            ids=frame_ids(codec, frames),
            period_s={
                n: p
                for n, p in (("PlantTemps", rig.emulator.step_s), ("HeatCmd", 1.0 / rate_hz))
                if n in frames
            },
            speed=speed,
            window_s=v.check_s,
            max_skipped_share=min(0.9, EARLY_FACTOR * v.max_skipped_share),
            fifo_priority=rig.realtime.sched_fifo_priority + 1
            if rig.realtime.sched_fifo_priority
            else 0,
        )
    except OSError as exc:
        log.info("the early speed check is off (cannot count frames on %s: %s)", channel, exc)
        return None


#: ``--speed auto`` probes at this multiple of the bus's default speed-up (a speed the
#: machine cannot keep, so that the count measures what it can).
PROBE_FACTOR = 5.0
AUTO = "auto"


def speed_arg(text: str) -> float | str:
    """``--speed``: a positive number, or ``auto``."""
    import argparse

    if text.strip().lower() == AUTO:
        return AUTO
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number nor 'auto': {text!r}") from None


def check_auto(interface: str, channel: str) -> None:
    """``--speed auto`` is for a software bus only: a real bus (a real plant, an ECU)
    runs in real time, and its load is checked at the speed given."""
    from hil.errors import ConfigError
    from hil.rig.channel import read_link

    link = read_link(channel)
    if interface != "socketcan" or not (link.exists and link.can and link.virtual):
        raise ConfigError(
            f"--speed auto: {channel} ({interface}) is not a vcan; a real bus runs at "
            "the speed given (1x by default)"
        )


def probe_speed(
    *,
    py: Sequence[str],
    scenario: Path,
    config: Path | None,
    rig: Rig,
    channel: str,
    interface: str,
    default: float,
    rate_hz: float,
    run_dir: Path,
    force: bool = False,
) -> float:
    """``--speed auto``: run the emulator and the controller (no telemetry) at
    ``PROBE_FACTOR x default`` until the wire count is in, stop them, and return the
    speed-up the count says this machine sustains (:func:`sustainable_speed`)."""
    from hil.errors import HilError
    from hil.rig.supervisor import Child, Supervisor

    probe = min(1000.0, default * PROBE_FACTOR)
    d = run_dir / "speed-probe"
    d.mkdir(parents=True, exist_ok=True)
    common = ["--scenario", str(scenario), "--speed", repr(probe), "--channel", channel]
    common += ["--no-telemetry", *(["--config", str(config)] if config else [])]
    em = Child("emulator", [*py, "emulator", *common], d)
    em.argv = [*em.argv, "--ready-file", str(em.ready_file)]
    ct = Child("controller", [*py, "controller", *common, "--duration", "1e6"], d)
    ct.argv = [*ct.argv, "--ready-file", str(ct.ready_file), *(["--force"] if force else [])]
    sup = Supervisor(d, grace=10.0)
    check: PaceCheck | None = None
    try:
        sup.start_all([em, ct], ready_timeout=60.0)
        check = start_check(
            rig, config, channel=channel, interface=interface, speed=probe, rate_hz=rate_hz
        )
        if check is None:
            raise HilError(
                f"--speed auto: cannot count frames on {channel} ({interface}); give --speed N"
            )
        result = None
        while result is None:
            if sup.watch(until=lambda: True) is not None:
                raise HilError(f"--speed auto: a probe daemon died; its logs are in {d}")
            result = check.tick()
            time.sleep(0.1)
    finally:
        if check is not None:
            check.close()
        sup.stop_all(order=["controller", "emulator"])
    speed = result.sustainable
    log.warning(
        "--speed auto: at %gx the loop ran %.0f%% of its cycles; this machine sustains "
        "about %gx: running at %gx",
        probe,
        100 * result.share,
        result.sustainable,
        speed,
    )
    return speed
