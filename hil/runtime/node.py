"""What both daemons do on the bus and beside it, written once.

A :class:`Node` is one daemon's end of the rig: it drains the bus into a listener
that E2E-checks every frame (no receive thread; its peer's cyclic frames through the
full receive side of :mod:`hil.protocol.e2e_sm`: Profile 1 check, arrival time, E2E
state machine), encodes frames with their E2E CRC
and counter and sends them through the fault injector when the daemon has bus
faults (on the bus itself otherwise), tells which cycles a cyclic frame is due on
(its DBC cycle time unless the daemon's configuration says otherwise), clips
values into a signal's DBC range, and publishes telemetry and structured events.
The time sources are a :class:`Clock`, injected, so that a test can drive a
daemon's ``step`` cycle by cycle on a fake clock.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, Protocol

import can

from hil.config.schema import E2ESection
from hil.faults.schedule import FaultSchedule
from hil.faults.transforms import BusFaults
from hil.protocol.codec import Codec, FrameDecoder, SignalValue
from hil.protocol.e2e_sm import E2EReceiver
from hil.runtime.bus import EpochOffset, LatestFrames, Received, drain
from hil.runtime.events import EventLog
from hil.runtime.inject import FaultEvents, FaultyBus
from hil.runtime.process import write_atomic

log = logging.getLogger(__name__)


def sender_period(codec: Codec, frame: str, step_s: float) -> float:
    """How often a daemon whose cycle is ``step_s`` sends cyclic ``frame`` (simulated s):
    its DBC cycle time rounded to whole cycles, as :attr:`Node.every` does it."""
    cycle = codec.frame(frame).cycle_time_s or step_s
    return max(1, round(cycle / step_s)) * step_s


#: PlantSession.SessionFlags bit 0 (the DBC's comment): the plant has been under control
#: and ControlStart is valid.
SESSION_UNDER_CONTROL = 1


class Publisher(Protocol):
    """What a node publishes telemetry through (:class:`hil.telemetry.publisher.Telemetry`)."""

    def publish(self, stream: str, t: float, **fields: object) -> None: ...


class Clock:
    """A daemon's time sources: monotonic (loop deadlines, frame arrivals), wall (ready
    files, the epoch offset of kernel timestamps) and sleep."""

    def __init__(
        self,
        monotonic: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.monotonic = monotonic
        self.wall = wall
        self.sleep = sleep
        self.offset = EpochOffset(wall, monotonic)

    def epoch_offset(self, now: float) -> float:
        """``wall - monotonic``, for :meth:`Received.arrived`: read again at most once a
        second of ``now`` (monotonic), so that a step of the wall clock is followed."""
        return self.offset.refresh(now)


class Node:
    """One daemon's frames in and out, its telemetry and its events.

    ``sends``: the frames it encodes; ``receives``: the frames its listener decodes;
    ``step_s``: its cycle in simulated seconds; ``periods``: cycle times (simulated s)
    that replace the DBC's for some frames.
    """

    def __init__(
        self,
        name: str,
        *,
        bus: can.BusABC,
        codec: Codec,
        sends: Iterable[str],
        receives: Iterable[str],
        step_s: float,
        telemetry: Publisher | None = None,
        events: EventLog | None = None,
        clock: Clock | None = None,
        periods: Mapping[str, float] | None = None,
        checked: Mapping[str, float] | None = None,
        e2e: E2ESection | None = None,
        speed: float = 1.0,
    ) -> None:
        self.name = name
        self.bus = bus
        self.codec = codec
        self.tel = telemetry
        self.events = events
        self.clock = clock or Clock()
        decoder = codec.decoder(tuple(receives))
        self.e2e = self._receivers(decoder, checked or {}, e2e or E2ESection(), speed)
        self.listener = LatestFrames(decoder, clock=self.clock.monotonic)
        self.enc = {n: codec.encoder(n) for n in sends}
        periods = dict(periods or {})
        self.every = {
            n: max(1, round((periods.get(n) or codec.frame(n).cycle_time_s or step_s) / step_s))
            for n in self.enc
        }
        self.tx: can.BusABC | FaultyBus = bus
        self.tx_frames = 0
        self.tx_errors = 0
        inf = math.inf
        self._limits = {  # (minimum, maximum); infinite where the DBC declares none
            f.name: {
                s.name: (
                    -inf if s.minimum is None else float(s.minimum),
                    inf if s.maximum is None else float(s.maximum),
                )
                for s in f.signals
            }
            for f in codec.frames
        }
        self.fault_events: FaultEvents | None = None

    # ------------------------------------------------------------------ receive
    def _receivers(
        self, decoder: FrameDecoder, checked: Mapping[str, float], e2e: E2ESection, speed: float
    ) -> dict[str, E2EReceiver]:
        """The full E2E receive side (:mod:`hil.protocol.e2e_sm`) on each frame of
        ``checked`` (name -> its sender's period, simulated s); the other frames keep the
        plain counter check."""
        out = {}
        sm = e2e.sm()
        for frame, period_s in checked.items():
            rx = E2EReceiver(
                e2e.p01(self.codec.e2e(frame).max_delta_counter_init),
                sm,
                min_gap_s=e2e.min_gap_cycles * period_s / speed,
            )
            decoder.use_checker(self.codec.frame_id(frame), rx)
            out[frame] = rx
        return out

    def e2e_summary(self) -> dict[str, dict[str, object]]:
        """Per checked frame: its E2E state, invalid episodes and status counts."""
        return {name: rx.summary() for name, rx in self.e2e.items()}

    def drain(self) -> int:
        """Feed every frame waiting on the bus to the listener (never blocks)."""
        return drain(self.bus, self.listener)

    def discard_pending(self, limit: int = 100_000) -> int:
        """Drop the frames the bus queued before the loop starts, unread (never blocks).

        A node that opens its bus, then waits (for a recorder, a standby hand-over),
        finds its socket full of frames seconds old; fed to the listener they would start
        its first cycle on stale data (a SAFE episode before control ever began)."""
        n = errors = 0
        while n < limit and errors < 10:
            try:
                if self.bus.recv(timeout=0) is None:
                    break
            except can.CanError as exc:  # kept by the socket (the interface went down)
                errors += 1
                log.warning("%s: discarding queued frames: %s", self.name, exc)
                continue
            n += 1
        return n

    def get(self, frame: str) -> Received | None:
        """The newest valid frame of that name (None if none yet)."""
        return self.listener.get(frame)

    def arrived(self, rec: Received, now: float) -> float:
        """When ``rec`` arrived, on the monotonic clock (its receive timestamp)."""
        return self.clock.offset.arrival(rec, now)

    # ------------------------------------------------------------------ send
    def due(self, frame: str, index: int) -> bool:
        """Whether cyclic ``frame`` goes out on cycle ``index``."""
        return index % self.every[frame] == 0

    def send(self, frame: str, **signals: SignalValue) -> None:
        """Encode ``frame`` (E2E filled in) and send it without blocking; a failed send is
        counted (and logged now and then), never raised: the next cycle sends again."""
        msg = self.enc[frame].encode(**signals)
        try:
            self.tx.send(msg, timeout=0.0)
            self.tx_frames += 1
        except can.CanError as exc:
            self.tx_errors += 1
            if self.tx_errors in (1, 10, 100, 1000) or self.tx_errors % 10000 == 0:
                log.warning("%s: send failed (%d so far): %s", self.name, self.tx_errors, exc)

    def limits(self, frame: str, signal: str) -> tuple[float, float]:
        """The DBC's (minimum, maximum) of a signal (infinite where it declares none)."""
        return self._limits[frame][signal]

    def clip(self, frame: str, signal: str, value: float) -> float:
        """``value`` within the signal's DBC range; a non-finite value becomes 0."""
        if not math.isfinite(value):
            return 0.0
        lo, hi = self.limits(frame, signal)
        return min(max(value, lo), hi)

    # ------------------------------------------------------------------ telemetry, events
    def publish(self, stream: str, t: float, **fields: object) -> None:
        if self.tel is not None:
            self.tel.publish(stream, t, **fields)

    def emit(self, event: str, t: float | None, **fields: object) -> None:
        """One structured event (:mod:`hil.runtime.events`); rare, never per cycle."""
        if self.events is not None:
            self.events.emit(event, t=t, **fields)

    def ready(self, path: Path | None, text: str) -> None:
        """Write the ready file a supervisor waits for."""
        if path is not None:
            write_atomic(path, text)

    # ------------------------------------------------------------------ fault injection
    def inject(self, faults: FaultSchedule, *, target: str, seed: int) -> None:
        """Hooks of :mod:`hil.faults.transforms`: send through a :class:`FaultyBus` when
        ``faults`` has bus faults for ``target``, and publish each fault's start and end."""
        bus_faults = BusFaults(faults.faults, target=target, seed=seed)
        if bus_faults:
            self.tx = FaultyBus(
                self.bus, bus_faults, {f.frame_id: f.name for f in self.codec.frames}
            )
        self.fault_events = FaultEvents(faults, self.publish, who=self.name)
        log.info("faults to inject: %s", ", ".join(f.label() for f in faults.faults))

    def fault_tick(self, t_fault: float | None, t_sim: float) -> None:
        """Per cycle with faults: their start/end events, the bus faults' time."""
        if self.fault_events is not None:
            self.fault_events.update(t_fault, t_sim)
        if isinstance(self.tx, FaultyBus):
            self.tx.set_time(t_fault)

    def fault_summary(self) -> dict[str, Any]:
        """The summary's ``faults`` entry: what was injected and the bus faults' counts."""
        return {
            "injected": self.fault_events.log if self.fault_events else [],
            "bus": self.tx.faults.counters() if isinstance(self.tx, FaultyBus) else {},
        }

    def rx_counters(self) -> dict[str, int]:
        """The listener's counts by kind (the summaries' ``rx_*``) and the sends'."""
        rej = self.listener.rejects()
        kinds = ("BadCrc", "BadCounter", "BadLength", "OutOfRange", "UnknownFrame")
        return {
            "rx_ok": self.listener.accepted,
            "rx_ignored": self.listener.ignored,
            "rx_bad_crc": rej.get("BadCrc", 0),
            "rx_bad_counter": rej.get("BadCounter", 0),
            "rx_bad_length": rej.get("BadLength", 0),
            "rx_out_of_range": rej.get("OutOfRange", 0),
            "rx_unknown": rej.get("UnknownFrame", 0),
            "rx_other": sum(v for k, v in rej.items() if k not in kinds),
            "tx_frames": self.tx_frames,
            "tx_errors": self.tx_errors,
        }
