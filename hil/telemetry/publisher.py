"""The never-blocking telemetry publisher of one source of a rig.

Streams are ``kiln-hil/<rig>/<source>/<stream>`` (:mod:`hil.telemetry.keys`); each
sample is one JSON object ``{"t": <sim time s>, "seq": <int per key>, ...fields}`` put
with encoding
``application/json`` (see docs/telemetry.md).  :class:`Telemetry` never blocks
and never raises into its caller: samples go into a bounded queue (drop-newest
when full) and a background thread serialises and puts them with congestion
control BLOCK: a slow subscriber holds up that thread (``put`` releases the GIL),
never the caller, and the samples wait in the queue instead of being dropped by
Zenoh.  ``seq`` is assigned when a sample is handed in, so every sample
lost on the way (queue, network, recorder) shows as a gap downstream; and
``close`` ends with a ``tally`` sample (how many each stream was given) so that
the samples lost at the end, which leave no gap, are counted too.  At close the
publisher's own count goes to its events file as the ``telemetry`` event.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from types import TracebackType
from typing import Any

import zenoh

from hil.errors import ConfigError
from hil.runtime.events import EventLog
from hil.telemetry.delivery import ask_recorders
from hil.telemetry.encoding import encode_sample
from hil.telemetry.keys import DEFAULT_RIG, SOURCES, TALLY_STREAM, check_chunk, key_expr, token_key

log = logging.getLogger(__name__)

#: How often the background thread looks for queued samples (s).
POLL_INTERVAL = 0.02


class Telemetry:
    """Publishes the streams of one source of one rig; never blocks, never raises.

    ``session=None`` gives a no-op publisher that still counts.  Counters:
    ``published`` (handed to Zenoh), ``lost`` (every other sample handed in: queue
    full, encoding or put failed, published after close, on the reserved stream
    ``tally``, or still queued when ``close`` timed out), ``dropped`` (of those, the
    ones the full queue had no room for), ``nan_encoded`` (samples whose NaN/inf were
    sent as null).  ``close`` puts the :data:`TALLY_STREAM` sample last (``tallied``:
    it did) and emits the ``telemetry`` event on ``events``: ``key``
    (``<rig>/<source>``), ``published``, ``lost``, ``dropped`` and ``delivered``.
    """

    def __init__(
        self,
        session: zenoh.Session | None,
        *,
        rig: str = DEFAULT_RIG,
        source: str,
        queue_size: int = 4096,
        events: EventLog | None = None,
    ) -> None:
        if source not in SOURCES:
            raise ConfigError(f"telemetry source {source!r} is not one of {', '.join(SOURCES)}")
        if queue_size < 1:
            raise ConfigError(f"telemetry queue_size must be >= 1, got {queue_size}")
        self.rig = check_chunk("rig", rig)
        self.source = source
        self.queue_size = queue_size
        self.published = 0
        self.lost = 0
        self.dropped = 0
        self.nan_encoded = 0
        self.tallied = False  # the tally was handed to Zenoh
        self.delivered: bool | None = None
        self._session = session
        self._events = events
        self._queue: deque[tuple[str, dict[str, object]]] = deque()
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._abort = False
        # A put under way (a stuck link blocks it); settled by close when it never returns.
        self._in_flight = False
        self._settled = False
        self._closed = False
        self._seq: dict[str, int] = {}
        self._last_t = 0.0
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._warned: set[str] = set()
        self._token: zenoh.LivelinessToken | None = None
        self._thread: threading.Thread | None = None
        if session is not None:
            try:
                self._token = session.liveliness().declare_token(token_key(self.rig, self.source))
            except zenoh.ZError as exc:
                self._error_once(
                    "liveliness", "telemetry %s: no liveliness token: %s", self.source, exc
                )
            self._thread = threading.Thread(
                target=self._run, daemon=True, name=f"telemetry-{self.source}"
            )
            self._thread.start()

    # -- caller side --------------------------------------------------------

    def publish(self, stream: str, t: float, **fields: object) -> None:
        """Queue one sample of ``stream`` at sim time ``t``; returns at once."""
        if stream == TALLY_STREAM:
            with self._lock:
                self.lost += 1
            self._error_once(
                "tally",
                "telemetry %s: %r is reserved for the closing tally, sample dropped",
                self.source,
                stream,
            )
            return
        with self._lock:
            seq = self._seq.get(stream, 0)
            self._seq[stream] = seq + 1
            if self._closed:
                self.lost += 1
                return
            self._last_t = t
            if self._session is None:
                self.published += 1
                return
            full = len(self._queue) >= self.queue_size
            if full:
                self.lost += 1
                self.dropped += 1
            else:
                sample = {"t": t, "seq": seq, **fields}
                sample["t"], sample["seq"] = t, seq  # reserved names win, order kept
                self._queue.append((stream, sample))
        if full:
            self._error_once(
                "overflow",
                "telemetry %s: queue full (%d), dropping samples (counted in .dropped and .lost)",
                self.source,
                self.queue_size,
            )

    def wait_for_subscribers(self, stream: str, *, timeout: float) -> bool:
        """Wait up to ``timeout`` s until ``stream`` has a matching subscriber."""
        deadline = time.monotonic() + timeout
        while True:
            pub = self._publisher(stream)
            try:
                # a MatchingStatus at run time (zenoh's stub says bool)
                status: Any = None if pub is None else pub.matching_status
                if status is not None and status.matching:
                    return True
            except zenoh.ZError:
                return False
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)

    def close(self, *, timeout: float = 2.0, deliver_timeout: float | None = None) -> None:
        """Send what is queued (for at most ``timeout`` s) and the tally, wait (at most
        ``deliver_timeout`` s, default ``timeout``) until the recorders say they have it,
        then undeclare.  Idempotent.

        The wait is for samples already handed to Zenoh: a lagging recorder leaves them in
        the sockets (a few MB per link, thousands of samples), and a closing session waits
        for them at most 10 s (Zenoh's), then drops them, the tally with them.  No tally
        when the queue could not be sent in time (the link is stuck: a recorder then
        reports that the publisher left without one).
        ``delivered``: True when a recorder answered, False when none did in time, None
        when no recorder was there to ask."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._stopping.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                self._abort = True
                self._thread.join(1.0)
        with self._lock:
            left = len(self._queue)
            self._queue.clear()
            self.lost += left
            if self._thread is not None and self._thread.is_alive() and self._in_flight:
                # The put a stuck link blocks: lost as far as this close can tell, so the
                # counts add up now, not whenever (if ever) the put returns.
                self.lost += 1
                self._settled = True
        if self._thread is not None and self._thread.is_alive():
            # Still in a put that a stuck link blocks (up to wait_before_close).  Its
            # publisher cannot be undeclared meanwhile ("Already borrowed"): the
            # session's close releases them all.
            log.error(
                "telemetry %s/%s: a put still blocked after %.0f s at close; its link "
                "is stuck, the rest is dropped and no tally sent",
                self.rig,
                self.source,
                timeout + 1.0,
            )
        else:
            if self._session is not None and not self._abort and self._put_tally():
                self._await_delivery(timeout if deliver_timeout is None else deliver_timeout)
            for pub in list(self._publishers.values()):
                self._undeclare(pub)
        self._publishers.clear()
        if self._token is not None:
            self._undeclare(self._token)
            self._token = None
        if self.lost:
            log.error(
                "telemetry %s/%s: %d samples lost (%d published)",
                self.rig,
                self.source,
                self.lost,
                self.published,
            )
        elif self._session is not None:
            log.info(
                "telemetry %s/%s: %d samples published, none lost here",
                self.rig,
                self.source,
                self.published,
            )
        if self._events is not None:
            self._events.emit(
                "telemetry",
                t=self._last_t if self._seq else None,
                key=f"{self.rig}/{self.source}",
                published=self.published,
                lost=self.lost,
                dropped=self.dropped,
                delivered=self.delivered,
            )

    def _put_tally(self) -> bool:
        with self._lock:
            sample = {"t": self._last_t, "seq": 0, "sent": dict(self._seq)}
        pub = self._publisher(TALLY_STREAM)
        if pub is None:
            return False
        try:
            pub.put(encode_sample(sample)[0])
        except zenoh.ZError as exc:
            self._error_once(
                "put", "telemetry %s/%s: put failed: %s", self.source, TALLY_STREAM, exc
            )
            return False
        self.tallied = True
        return True

    def _await_delivery(self, timeout: float) -> None:
        """Ask the recorders (:mod:`hil.telemetry.delivery`) whether the tally reached
        them; the answer comes once they have read everything before it."""
        assert self._session is not None
        t0 = time.monotonic()
        try:
            answers = ask_recorders(
                self._session, rig=self.rig, source=self.source, timeout=timeout
            )
        except zenoh.ZError as exc:
            self._error_once(
                "deliver",
                "telemetry %s/%s: asking the recorders failed: %s",
                self.rig,
                self.source,
                exc,
            )
            return
        waited = time.monotonic() - t0
        if answers:
            self.delivered = True
            log.info(
                "telemetry %s/%s: every sample reached %d recorder(s) (%.2f s after the tally)",
                self.rig,
                self.source,
                answers,
                waited,
            )
        elif waited >= 0.9 * timeout:
            self.delivered = False
            log.warning(
                "telemetry %s/%s: no recorder confirmed the tally within %.1f s (one "
                "lags): what is still on its way is lost unless it gets there while "
                "the session closes (Zenoh waits up to 10 s), and the recorder counts "
                "that loss only if the tally does",
                self.rig,
                self.source,
                timeout,
            )

    def __enter__(self) -> Telemetry:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- background side ----------------------------------------------------

    def _run(self) -> None:
        # Polls instead of being woken per sample: the caller never pays for a wake-up,
        # and the GIL is taken in short bursts between the caller's cycles.
        while not self._abort:
            stopping = self._stopping.is_set()  # read first: nothing is queued after it
            while self._queue and not self._abort:
                stream, sample = self._queue.popleft()
                self._send(stream, sample)
            if stopping:
                return
            self._wake.wait(POLL_INTERVAL)

    def _send(self, stream: str, sample: dict[str, object]) -> None:
        pub = self._publisher(stream)
        try:
            payload, sanitized = encode_sample(sample)
        except (TypeError, ValueError) as exc:
            self._lost(
                "encode",
                "telemetry %s/%s: cannot encode sample, dropped: %s",
                self.source,
                stream,
                exc,
            )
            return
        if sanitized:
            self.nan_encoded += 1
            self._log_once(
                "nan",
                "telemetry %s/%s: non-finite values sent as null (counted in .nan_encoded)",
                self.source,
                stream,
                level=logging.WARNING,
            )
        if pub is None:
            self._lost(
                "declare", "telemetry %s/%s: no publisher, sample dropped", self.source, stream
            )
            return
        with self._lock:
            self._in_flight = True
        try:
            pub.put(payload)
        except zenoh.ZError as exc:
            with self._lock:
                self._in_flight = False
                if self._settled:  # close already counted it lost
                    return
            self._lost("put", "telemetry %s/%s: put failed, dropped: %s", self.source, stream, exc)
            return
        with self._lock:
            self._in_flight = False
            if not self._settled:  # else close already counted it lost
                self.published += 1

    def _publisher(self, stream: str) -> zenoh.Publisher | None:
        with self._lock:
            pub = self._publishers.get(stream)
            if pub is not None or self._session is None:
                return pub
            try:
                pub = self._session.declare_publisher(
                    key_expr(rig=self.rig, source=self.source, stream=stream),
                    encoding=zenoh.Encoding.APPLICATION_JSON,
                    # BLOCK: held up here, not dropped (a stuck link is closed by Zenoh
                    # after its wait_before_close, 5 s by default).
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
            except (zenoh.ZError, ValueError) as exc:
                self._error_once(
                    f"declare:{stream}",
                    "telemetry %s: cannot declare %r: %s",
                    self.source,
                    stream,
                    exc,
                )
                return None
            self._publishers[stream] = pub
            return pub

    def _lost(self, kind: str, msg: str, *args: object) -> None:
        with self._lock:
            self.lost += 1
        self._error_once(kind, msg, *args)

    def _error_once(self, kind: str, msg: str, *args: object) -> None:
        self._log_once(kind, msg, *args, level=logging.ERROR)

    def _log_once(self, kind: str, msg: str, *args: object, level: int) -> None:
        if kind not in self._warned:
            self._warned.add(kind)
            log.log(level, msg, *args)

    @staticmethod
    def _undeclare(entity: zenoh.Publisher | zenoh.LivelinessToken) -> None:
        try:
            entity.undeclare()
        except zenoh.ZError as exc:  # the session is already closed: nothing to release
            log.debug("undeclare after session close: %s", exc)
