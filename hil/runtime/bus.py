"""Opening the CAN bus, and a listener that keeps the newest valid frame per ID.

:func:`open_bus` opens the bus from the configuration :mod:`hil.runtime.canconfig`
merges (the rig's values first, the rest from python-can's own sources, each value's
source logged, the rig's backend options checked against the backend).  Failures
become one-line :class:`~hil.errors.BusError` messages that say what to do.
"""

from __future__ import annotations

import errno
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import can

from hil.errors import BusError, FrameError
from hil.protocol.codec import Decoded, FrameDecoder, NotReceived
from hil.runtime.canconfig import BusConfig, name_option, resolve_config

log = logging.getLogger(__name__)

NO_AF_CAN = (
    "this kernel has no SocketCAN (AF_CAN): run inside `hil sandbox -- ...` "
    "or use interface=virtual for a test"
)


def open_bus(
    *,
    interface: str | None = None,
    channel: str | None = None,
    bitrate: int | None = None,
    receive_own_messages: bool | None = None,
    options: Mapping[str, Any] | None = None,
    extra: Mapping[str, Any] | None = None,
    context: str | None = None,
) -> can.BusABC:
    """Open a CAN bus; values given win, the rest come from python-can's config.

    ``options``: the rig file's ``[bus]`` (:meth:`~hil.config.schema.BusSection.options`),
    below the values given here; ``extra``: what this process sets itself (its filters),
    above them.  Raises :class:`BusError` with what to do when the bus cannot be opened.
    """
    config = resolve_config(
        interface=interface,
        channel=channel,
        bitrate=bitrate,
        receive_own_messages=receive_own_messages,
        options=options,
        extra=extra,
        context=context,
    )
    try:
        return can.Bus(ignore_config=True, **config.kwargs)
    except Exception as e:  # backends raise OSError, CanError, ImportError, ValueError...
        raise _explain(e, config) from e


def _errno(exc: BaseException) -> int | None:
    seen: BaseException | None = exc
    while seen is not None:
        code = getattr(seen, "errno", None) or getattr(seen, "error_code", None)
        if isinstance(code, int):
            return code
        seen = seen.__cause__ or seen.__context__
    return None


def _explain(exc: Exception, config: BusConfig) -> BusError:
    """A one-line BusError for a failure to open the bus ``config`` describes."""
    interface, channel = config.interface, config.channel
    where = f"{interface}:{channel}"
    code = _errno(exc)
    if isinstance(exc, NotImplementedError):
        return BusError(
            f"unknown CAN interface {interface!r}: use one of "
            f"{', '.join(sorted(can.VALID_INTERFACES))}"
        )
    if interface == "socketcan":
        if code == errno.EAFNOSUPPORT or (isinstance(exc, AttributeError) and "AF_CAN" in str(exc)):
            return BusError(NO_AF_CAN)
        if code == errno.ENODEV:
            return BusError(
                f"no CAN network device {channel!r}: create it with `ip link add "
                f"dev {channel} type vcan && ip link set up {channel}` (root), "
                "or run inside `hil sandbox -- ...`"
            )
        if code in (errno.EPERM, errno.EACCES):
            return BusError(f"permission denied opening {where}: run as root or in the sandbox")
    if isinstance(exc, ImportError) or "library not found" in str(exc):
        return BusError(
            f"cannot open {where}: the backend's driver library is missing "
            f"({exc}); install it or choose another interface"
        )
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    option = name_option(text, config.kwargs, config.origin)
    return BusError(f"cannot open CAN bus {where}{option}: {text}")


# --------------------------------------------------------------------------- listener


#: s: how far a receive timestamp, converted to the monotonic clock, may lie outside the
#: window it must be in (the offset's own error: two clock reads, 20 us each under UML).
ARRIVAL_SLACK_S = 1e-3


@dataclass(frozen=True, slots=True)
class Received:
    """A decoded frame and when it arrived (``time.monotonic()`` by default).

    ``not_before``: when the drain before the one that read it began (monotonic): a frame
    in the kernel's queue then would have been read by that drain, so it arrived later
    (``-inf`` when unknown).  With :attr:`rx_time` it bounds the arrival a receive
    timestamp may claim, which a step of the wall clock would otherwise move."""

    frame: Decoded
    rx_time: float
    not_before: float = -math.inf

    def _converted(self, epoch_offset: float) -> float | None:
        ts = self.frame.timestamp
        return ts - epoch_offset if ts and ts > 0 else None

    def plausible(self, epoch_offset: float) -> bool:
        """Whether the receive timestamp, converted with ``epoch_offset``, falls between
        :attr:`not_before` and :attr:`rx_time`: if not, the wall clock was stepped since
        the offset was read (or the frame has no timestamp: nothing to convert)."""
        mono = self._converted(epoch_offset)
        return mono is None or (
            self.not_before - ARRIVAL_SLACK_S <= mono <= self.rx_time + ARRIVAL_SLACK_S
        )

    def arrived(self, epoch_offset: float) -> float:
        """When the frame arrived, on the monotonic clock: its receive timestamp (the
        kernel's on socketcan, on the wall clock) less ``epoch_offset`` (``time.time() -
        time.monotonic()``), not when a drain got to it, which a stalled process makes
        late.  Never later than :attr:`rx_time` (when it was read) nor earlier than
        :attr:`not_before`; :attr:`rx_time` when it has no timestamp."""
        mono = self._converted(epoch_offset)
        if mono is None or mono > self.rx_time + 1e-4:
            return self.rx_time
        return max(mono, self.not_before)


class EpochOffset:
    """``time.time() - time.monotonic()``, for :meth:`Received.arrived`: read again at most
    once a second (two syscalls, 20 us each under UML: not every cycle), so that a step of
    the wall clock is followed, and at once (:meth:`arrival`) for a frame whose converted
    timestamp is implausible, which is how a step shows."""

    def __init__(
        self,
        wall: Callable[[], float] = time.time,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self._wall, self._mono = wall, monotonic
        self.value = wall() - monotonic()
        self._checked = monotonic()
        self.rereads = 0  # reads forced by an implausible timestamp

    def refresh(self, now: float, *, force: bool = False) -> float:
        """The offset, read again if ``now`` (monotonic) is a second past the last read,
        or with ``force`` (once per ``now``)."""
        if now - self._checked > 1.0 or (force and now != self._checked):
            self.value = self._wall() - self._mono()
            self._checked = now
            self.rereads += force
        return self.value

    def arrival(self, rec: Received, now: float) -> float:
        """``rec``'s arrival (:meth:`Received.arrived`), the offset read again first when
        the one held makes it implausible (the unusual path: after a clock step)."""
        off = self.refresh(now)
        if not rec.plausible(off):
            off = self.refresh(now, force=True)
        return rec.arrived(off)


class LatestFrames(can.Listener):
    """Keeps the newest valid frame per ID and counts rejects by kind.

    For a :class:`can.Notifier`: :meth:`on_message_received` never raises and holds
    its lock only for the decode and a dict update.  Frames of the DBC that the
    decoder was not built for are ignored (counted in :attr:`ignored`, not as
    rejects); every other failure counts under its error class name (``BadCrc``,
    ``BadCounter``, ``UnknownFrame``, ...), bus errors as ``bus_error`` and
    unexpected exceptions as ``internal``.
    """

    def __init__(
        self, decoder: FrameDecoder, *, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self._decoder = decoder
        self._clock = clock
        self._lock = threading.Lock()
        self._latest: dict[int, Received] = {}
        self._names: dict[str, int] = {}
        self._rejects: dict[str, int] = {}
        self._ignored = 0
        self._accepted = 0
        self._last_reject: str | None = None
        self._warned: set[str] = set()
        self._floor = -math.inf  # not_before of the frames of the drain under way
        self._began = -math.inf  # when the last complete drain began

    def begin_drain(self) -> None:
        """A drain begins (:func:`drain`): its frames arrived after the previous one began."""
        now = self._clock()
        with self._lock:
            self._floor, self._began = self._began, now

    def end_drain(self, *, complete: bool) -> None:
        """A drain ended; one cut short left frames queued: the next one's are unbounded."""
        if not complete:
            with self._lock:
                self._began = -math.inf

    def on_message_received(self, msg: can.Message) -> None:
        now = self._clock()
        try:
            with self._lock:
                try:
                    frame = self._decoder.decode(msg)
                except NotReceived:
                    self._ignored += 1
                    return
                except FrameError as e:
                    self._reject(type(e).__name__, str(e))
                    return
                self._latest[frame.frame_id] = Received(frame, now, self._floor)
                self._names[frame.name] = frame.frame_id
                self._accepted += 1
        except Exception as e:  # never into the notifier thread
            with self._lock:
                self._reject("internal", f"{type(e).__name__}: {e}")
            if "internal" not in self._warned:
                self._warned.add("internal")
                log.warning("LatestFrames: unexpected %s while decoding: %s", type(e).__name__, e)

    def on_error(self, exc: Exception) -> None:
        """Called by the notifier when the bus fails; counted, never re-raised."""
        with self._lock:
            self._reject("bus_error", f"{type(exc).__name__}: {exc}")
        if "bus_error" not in self._warned:
            self._warned.add("bus_error")
            log.warning("LatestFrames: bus error: %s", exc)

    def _reject(self, kind: str, text: str) -> None:
        self._rejects[kind] = self._rejects.get(kind, 0) + 1
        self._last_reject = text

    def get(self, frame: str | int) -> Received | None:
        """The newest valid frame of that name or ID (None if none yet)."""
        with self._lock:
            fid = self._names.get(frame) if isinstance(frame, str) else frame
            return None if fid is None else self._latest.get(fid)

    def latest(self) -> dict[str, Received]:
        """A snapshot: frame name -> newest valid frame."""
        with self._lock:
            return {r.frame.name: r for r in self._latest.values()}

    def rejects(self) -> dict[str, int]:
        """A snapshot of reject counts by kind."""
        with self._lock:
            return dict(self._rejects)

    @property
    def rejected(self) -> int:
        """Total rejected frames (all kinds)."""
        with self._lock:
            return sum(self._rejects.values())

    @property
    def accepted(self) -> int:
        """Total valid frames received."""
        with self._lock:
            return self._accepted

    @property
    def ignored(self) -> int:
        """DBC frames that this decoder does not receive (not errors)."""
        with self._lock:
            return self._ignored

    @property
    def last_reject(self) -> str | None:
        """The message of the most recent reject."""
        with self._lock:
            return self._last_reject

    def stop(self) -> None:
        """Nothing to release (kept for the Listener interface)."""


def drain(bus: can.BusABC, listener: can.Listener, *, limit: int = 10_000) -> int:
    """Feed every frame waiting in the bus's receive queue to ``listener``; never blocks.

    The daemons call this at the top of each cycle instead of running a
    :class:`can.Notifier` thread: one thread per process means no thread switch
    per frame (expensive on a loaded or emulated CPU), and the frames' own receive
    timestamps (the kernel's on socketcan) still say when each arrived.  At most
    ``limit`` frames per call, so a babbling node cannot stall a cycle forever;
    the rest wait in the socket for the next cycle.  A :class:`LatestFrames` is told
    when each drain begins and whether it emptied the queue, which bounds the arrival a
    frame's timestamp may claim (:attr:`Received.not_before`).
    """
    bounded = listener if isinstance(listener, LatestFrames) else None
    if bounded is not None:
        bounded.begin_drain()
    n = 0
    complete = False
    while n < limit:
        try:
            msg = bus.recv(timeout=0.0)
        except can.CanError as exc:
            listener.on_error(exc)
            break
        if msg is None:
            complete = True
            break
        listener.on_message_received(msg)
        n += 1
    if bounded is not None:
        bounded.end_drain(complete=complete)
    return n


SO_RCVBUFFORCE = 33  # linux/asm-generic/socket.h (not in Python's socket module)


def enlarge_rx_buffer(bus: can.BusABC, nbytes: int) -> int | None:
    """Ask for a ``nbytes`` kernel receive buffer on a SocketCAN bus (SO_RCVBUFFORCE where
    permitted, else SO_RCVBUF, capped by net.core.rmem_max); the size granted, or None
    for a bus without a socket.  For a passive node that may be starved for a while (the
    tap): frames wait in the kernel instead of being dropped."""
    import socket

    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        return None
    for opt in (SO_RCVBUFFORCE, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, nbytes)
            break
        except OSError:
            continue
    return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
