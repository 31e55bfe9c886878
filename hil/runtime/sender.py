"""Put an operator frame on the bus, once or at a fixed period, its counter persisted.

Each frame is encoded with the next counter of the :class:`~hil.runtime.counters.CounterStore`
(or the one given), CRC and counter filled in by the codec's encoder, and the store
advanced after every frame that went out, so a ``hil send`` stopped half-way leaves
the counter where the bus saw it.  Repeats keep a fixed grid of deadlines
(``t0 + i * period``), not a sleep after each send, so the period does not drift.
With a :class:`~hil.runtime.secure.Signer` each frame is followed at once by its
authenticator frame (its own E2E counter kept in the store too), the secured PDU the
daemons check (:mod:`hil.protocol.secoc`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import can

from hil.errors import BusError
from hil.protocol.codec import Codec
from hil.protocol.e2e import next_counter
from hil.runtime.counters import CounterStore
from hil.runtime.operator import OperatorFrame
from hil.runtime.secure import Signer


@dataclass(frozen=True)
class Sent:
    """One frame that went out: its counter and the bytes on the wire."""

    counter: int
    data: bytes
    wall: float
    #: The authenticator frame sent right after it (None: unauthenticated).
    auth: bytes | None = None
    auth_counter: int | None = None


def cansend_text(frame_id: int, data: bytes) -> str:
    """The frame as ``cansend`` takes it (``200#1A05...``)."""
    return f"{frame_id:03X}#{data.hex().upper()}"


def _sleep(seconds: float) -> bool:
    time.sleep(seconds)
    return False


def send_frames(
    bus: can.BusABC | None,
    codec: Codec,
    frame: OperatorFrame,
    *,
    store: CounterStore,
    bus_key: str,
    count: int = 1,
    period_s: float = 0.0,
    counter: int | None = None,
    wait: Callable[[float], bool] | None = None,
    on_sent: Callable[[Sent], None] = lambda s: None,
    signer: Signer | None = None,
    wall: Callable[[], float] = time.time,
) -> list[Sent]:
    """Send ``frame`` ``count`` times, ``period_s`` wall seconds apart (``bus`` None: a
    dry run, nothing sent and the store left alone).  ``counter`` overrides the
    store's first counter.  ``wait(seconds)`` waits between frames and returns True to
    end the repeats early (default: sleep; ``StopFlag.wait`` ends them on a signal).
    ``signer``: follow each frame with its authenticator frame, fresh at ``wall()``."""
    enc = codec.encoder(frame.name)
    c = store.get(bus_key, frame.name) if counter is None else counter
    auth_enc = codec.encoder(signer.auth_frame) if signer is not None else None
    ac = store.get(bus_key, signer.auth_frame) if signer is not None else 0
    out: list[Sent] = []
    t0 = time.monotonic()
    for i in range(count):
        if i and (wait or _sleep)(max(0.0, t0 + i * period_s - time.monotonic())):
            break
        data = enc.pack(frame.signals, counter=c)
        auth = None
        if signer is not None and auth_enc is not None:
            auth = auth_enc.pack(signer.signals(data, wall()), counter=ac)
        if bus is not None:
            _send(bus, frame.name, enc.frame_id, data)
            store.set(bus_key, frame.name, next_counter(c))
            if signer is not None and auth_enc is not None and auth is not None:
                _send(bus, signer.auth_frame, auth_enc.frame_id, auth)
                store.set(bus_key, signer.auth_frame, next_counter(ac))
        sent = Sent(c, data, time.time(), auth, ac if auth is not None else None)
        out.append(sent)
        on_sent(sent)
        c = next_counter(c)
        if auth is not None:
            ac = next_counter(ac)
    return out


def _send(bus: can.BusABC, name: str, frame_id: int, data: bytes) -> None:
    msg = can.Message(arbitration_id=frame_id, is_extended_id=False, dlc=len(data), data=data)
    try:
        bus.send(msg, timeout=1.0)
    except can.CanError as exc:
        raise BusError(f"{name}: cannot send on {bus.channel_info}: {exc}") from exc
