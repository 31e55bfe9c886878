"""The thin I/O side of fault injection (the pure side is :mod:`hil.faults.transforms`).

- :class:`FaultyBus`: what a daemon sends through instead of ``bus.send`` when it
  has bus faults (only then: with none, the daemon sends on the bus directly);
- :class:`FaultEvents`: publishes each fault's start and end on ``events``;
- :class:`BusClock`: the fault time on the plant's clock, read off the bus
  (PlantClock, PlantSession), for ``hil up``'s process and babble faults;
- :func:`babble`: the babbling node's send loop (``hil babble``).
"""

from __future__ import annotations

import logging
import math
import random
import time
from collections.abc import Callable
from typing import Any

import can

from hil.faults.schedule import FaultSchedule, event_fields
from hil.faults.transforms import BusFaults, Frame

log = logging.getLogger("hil.faults")


class FaultyBus:
    """``send`` like a bus, through :class:`~hil.faults.transforms.BusFaults`; call
    :meth:`set_time` once per cycle with the fault time (None before the origin)."""

    def __init__(self, bus: can.BusABC, faults: BusFaults, names: dict[int, str]) -> None:
        self.bus = bus
        self.faults = faults
        self.names = names
        self.t: float | None = None
        self.errors = 0

    def set_time(self, t: float | None) -> None:
        self.t = t
        for fr in self.faults.due(t):
            try:
                self._out(fr)
            except can.CanError:
                self.errors += 1

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        fid = msg.arbitration_id
        frame = Frame(self.names.get(fid, f"0x{fid:03X}"), fid, bytes(msg.data))
        for fr in self.faults.send(self.t, frame):
            self._out(fr)

    def _out(self, fr: Frame) -> None:
        self.bus.send(
            can.Message(arbitration_id=fr.frame_id, data=fr.data, is_extended_id=False), timeout=0.0
        )


class FaultEvents:
    """Publishes (and logs) the start and end of each fault of a schedule."""

    def __init__(self, schedule: FaultSchedule, publish: Callable[..., None], *, who: str) -> None:
        self.schedule = schedule
        self.publish = publish
        self.who = who
        self.log: list[dict[str, Any]] = []

    def update(self, t_fault: float | None, t_sim: float) -> None:
        started, ended = self.schedule.transitions(t_fault)
        for phase, faults in (("start", started), ("end", ended)):
            for f in faults:
                fields = event_fields(f, phase)
                log.warning(
                    "t=%.3f s (fault time %.3f s): %s %s %s",
                    t_sim,
                    t_fault if t_fault is not None else float("nan"),
                    self.who,
                    fields["event"],
                    f.label(),
                )
                self.publish("events", t_sim, **fields)
                self.log.append(
                    {
                        "t": t_sim,
                        "t_fault": t_fault,
                        "phase": phase,
                        "kind": f.kind,
                        "label": f.label(),
                    }
                )


class BusClock:
    """The fault time (s from the plant's ControlStart) and the plant's sim time, from
    PlantClock/PlantSession frames drained off ``bus`` by :meth:`poll`.

    Locks onto the first control session it sees and refines its estimate with every
    PlantClock frame of that session: each says the plant's clock was at least SimTime
    when the frame arrived (its kernel receive time, not the poll's, which comes up to
    a poll period late and later on a stalled CPU), so the tightest of them is kept.
    The fault time then runs on at ``speed`` through an emulator restart (whose new
    session starts its clock from 0 again: its frames no longer refine it).

    ``plant_origin``, where the emulator runs on this machine: the wall time of its sim
    time 0 once known (its ready file), which makes the clock exact, however late the
    frames arrive (a starved guest held one back by 1 s)."""

    def __init__(
        self,
        bus: can.BusABC,
        codec: Any,
        speed: float,
        *,
        plant_origin: Callable[[], float | None] = lambda: None,
    ) -> None:
        from hil.runtime.bus import EpochOffset, LatestFrames

        self.offset = EpochOffset()
        self.bus = bus
        self.speed = speed
        self.plant_origin = plant_origin
        self.exact = False
        self.listener = LatestFrames(codec.decoder(("PlantClock", "PlantSession")))
        self._origin: float | None = None  # monotonic s of fault time 0
        self._sim_offset: float | None = None  # plant sim time at fault time 0
        self._seen: object = None  # the PlantClock frame last used
        self._last_sim = -math.inf
        self._session_over = False

    def poll(self) -> None:
        from hil.runtime.bus import drain

        drain(self.bus, self.listener)
        clk, ses = self.listener.get("PlantClock"), self.listener.get("PlantSession")
        if (
            self._session_over
            or clk is None
            or clk is self._seen
            or ses is None
            or not int(ses.frame.signals["SessionFlags"]) & 1
        ):
            return
        self._seen = clk
        cs, sim = float(ses.frame.signals["ControlStart"]), float(clk.frame.signals["SimTime"])
        if self._sim_offset is not None and (cs != self._sim_offset or sim < self._last_sim):
            self._session_over = True  # the emulator restarted
            return
        self._last_sim = sim
        now = time.monotonic()
        if self._origin is None:
            log.info("fault clock: plant under control since t=%.3f s", cs)
            self._sim_offset = cs
        if not self.exact and (po := self.plant_origin()) is not None:
            self.exact = True
            self._origin = po - self.offset.refresh(now, force=True) + cs / self.speed
            log.info("fault clock: on the emulator's own clock")
        if self.exact:
            return
        origin = self.offset.arrival(clk, now) - (sim - cs) / self.speed
        if self._origin is None or origin < self._origin:
            self._origin = origin

    def fault_time(self) -> float | None:
        if self._origin is None:
            return None
        return (time.monotonic() - self._origin) * self.speed

    def sim_time(self) -> float:
        tf = self.fault_time()
        return float("nan") if tf is None or self._sim_offset is None else tf + self._sim_offset


def babble_frames(
    codec: Any,
    frame: str | int,
    data: str,
    seed: int = 0,
    *,
    fixed: dict[str, float] | None = None,
    bounds: dict[str, tuple[float, float]] | None = None,
):
    """An endless iterator of babble frames for ``frame`` (name or ID).  With ``data``
    valid: E2E filled in, each signal uniform in its DBC range, or in ``bounds`` (within
    it), or held at its ``fixed`` value."""
    rng = random.Random(seed)
    fid = codec.frame_id(frame) if isinstance(frame, str) else int(frame)
    name = next((f.name for f in codec.frames if f.frame_id == fid), None)
    if data == "valid" and name is None:
        raise ValueError(f"valid-looking babble needs a DBC frame, 0x{fid:03X} is not one")
    enc = codec.encoder(name) if data == "valid" and name else None
    sig_ranges = []
    if enc is not None:
        info = codec.frame(name)
        bounds = bounds or {}
        sig_ranges = [
            (s.name, *bounds.get(s.name, (s.minimum, s.maximum)))
            for s in info.signals
            if s.name in enc.signal_names and s.name not in (fixed or {})
        ]
    while True:
        if enc is None:
            yield can.Message(
                arbitration_id=fid,
                is_extended_id=False,
                data=rng.getrandbits(64).to_bytes(8, "little"),
            )
        else:
            yield enc.encode(
                **(fixed or {}), **{n: _in_range(rng, lo, hi) for n, lo, hi in sig_ranges}
            )


def _in_range(rng: random.Random, lo: float | None, hi: float | None) -> float:
    lo = 0.0 if lo is None else float(lo)
    hi = lo + 1.0 if hi is None else float(hi)
    v = rng.uniform(lo, hi)
    return float(round(v)) if hi - lo < 64 else round(v, 1)


def babble(
    bus: can.BusABC, frames, *, rate_hz: float, stop: Callable[[], bool], until: float | None = None
) -> tuple[int, int]:
    """Send ``frames`` at ``rate_hz`` (0: back to back) until ``stop()`` or the monotonic
    time ``until``; returns (sent, send errors)."""
    sent = errors = 0
    period = 1.0 / rate_hz if rate_hz > 0 else 0.0
    nxt = time.monotonic()
    for msg in frames:
        if stop() or (until is not None and time.monotonic() >= until):
            break
        try:
            bus.send(msg, timeout=0.01)
            sent += 1
        except can.CanError:
            errors += 1
            time.sleep(0.0005)  # the queue is full: the bus is saturated
        if period:
            nxt += period
            delay = nxt - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    return sent, errors
