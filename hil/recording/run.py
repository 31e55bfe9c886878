"""Running a recorder: the recording stream, and the loop that fills it from Zenoh.

:func:`run_recorder` subscribes to ``kiln-hil/<rig>/**`` and the publishers' liveliness
tokens, answers their delivery query, and hands what comes to a
:class:`~hil.recording.recorder.Recorder` on its own thread; it writes each entity's
samples every ``flush_s`` (or ``CHUNK_ROWS`` rows), trims the C heap after a write
every ``TRIM_S``, and at the stop takes in what is still on its way.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import rerun as rr
import zenoh

from hil.recording.layout import blueprint
from hil.recording.recorder import Recorder, RecorderStats
from hil.runtime.events import EventLog
from hil.runtime.memory import rss_kib, trim_heap
from hil.telemetry.delivery import declare_delivery_queryable
from hil.telemetry.keys import rig_selector, token_selector

log = logging.getLogger(__name__)

APPLICATION_ID = "kiln-hil"
#: wall s: how long samples wait at most before they are written (what a SIGKILL loses)
DEFAULT_FLUSH_S = 30.0
LIVE_FLUSH_S = 1.0  # with a live viewer: it should follow the run
_FLUSH_CHECK_S = 0.5
#: wall s between two trims of the C heap (hil.runtime.memory.trim_heap), after a write
TRIM_S = 30.0
#: On stop: take in what is still on its way for at most DRAIN_S (wall s), until every
#: publisher seen has left and nothing came for DRAIN_QUIET_S
#: (:data:`hil.recording.recorder.DRAIN_QUIET_S`).  A recorder last in line for the CPU
#: can be seconds behind the publishers when it is told to stop.
DRAIN_S = 10.0


def open_recording(
    out: Path, *, footer: bool = True, extra_sinks: Iterable[Any] = ()
) -> rr.RecordingStream:
    """A recording stream (not the global one) writing to ``out`` plus ``extra_sinks``.

    ``footer``: end the file with rerun's footer, an index of every chunk for fast random
    access, which the encoder keeps in memory until the file is closed (it grows with the
    chunk count: see docs/telemetry.md).  Without it the file is a valid .rrd all the same;
    ``rerun rrd optimize`` adds one later."""
    rec = rr.RecordingStream(APPLICATION_ID)
    rec.set_sinks(
        rr.FileSink(str(out), write_footer=footer), *extra_sinks, default_blueprint=blueprint()
    )
    return rec


def run_recorder(
    session: zenoh.Session,
    *,
    rec: rr.RecordingStream,
    rig: str,
    stop: threading.Event,
    on_ready: Callable[[], None] | None = None,
    flush_s: float = DEFAULT_FLUSH_S,
    hurry: threading.Event | None = None,
    drain_s: float = DRAIN_S,
    events: EventLog | None = None,
    write_now: threading.Event | None = None,
) -> RecorderStats:
    """Record ``kiln-hil/<rig>/**`` into ``rec`` until ``stop`` is set; returns the counters
    (emitted as the ``recorder`` event on ``events`` too).

    Once stopped, it takes in what is still on its way (:meth:`Recorder.drained`, for at
    most ``drain_s``; at once when ``hurry`` is set) before it writes the rest and ends.

    Each entity's samples are written (to the stream and through to disk) once the
    oldest has waited ``flush_s`` s or there are ``CHUNK_ROWS`` of them
    (:data:`hil.recording.recorder.CHUNK_ROWS`), and all at once when a publisher's
    liveliness token vanishes or ``write_now`` is set.  Longer waits give fewer, larger
    chunks: smaller files and less memory (see docs/telemetry.md); a recorder that is
    killed loses up to ``flush_s`` s.
    """
    recorder = Recorder(rec, rig=rig, events=events)

    def on_data(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            recorder.on_sample(str(sample.key_expr), sample.payload.to_bytes())

    def on_token(sample: zenoh.Sample) -> None:
        recorder.on_liveliness(str(sample.key_expr), alive=sample.kind == zenoh.SampleKind.PUT)

    sub = session.declare_subscriber(rig_selector(rig), on_data)
    token_sub = session.liveliness().declare_subscriber(token_selector(rig), on_token, history=True)
    # Closing publishers wait for this answer before their session drops what is
    # still in the sockets (Telemetry.close).
    delivery = declare_delivery_queryable(session, rig)
    try:
        log.info("recorder ready (subscribed to %s)", rig_selector(rig))
        if on_ready is not None:
            on_ready()
        next_check = time.monotonic() + _FLUSH_CHECK_S
        next_trim = time.monotonic() + TRIM_S
        while not stop.is_set():
            stop.wait(0.02)
            recorder.pump()
            sent = 0
            if recorder.vanished.is_set() or (write_now is not None and write_now.is_set()):
                recorder.vanished.clear()
                if write_now is not None:
                    write_now.clear()
                sent = recorder.flush()
            elif time.monotonic() >= next_check:
                sent = recorder.flush(max_age=flush_s)
                next_check = time.monotonic() + min(_FLUSH_CHECK_S, flush_s)
            if sent:
                _flush_sinks(rec, recorder, timeout=5.0)
                if time.monotonic() >= next_trim:
                    _trim(recorder)
                    next_trim = time.monotonic() + TRIM_S
        _drain(recorder, drain_s, hurry)
    finally:
        for s in (sub, token_sub, delivery):
            try:
                s.undeclare()
            except zenoh.ZError as exc:
                log.debug("undeclare: %s", exc)
        stats = recorder.finish(events)
        _flush_sinks(rec, recorder, timeout=10.0)
        rec.disconnect()
    return stats


def _drain(recorder: Recorder, drain_s: float, hurry: threading.Event | None) -> None:
    deadline = time.monotonic() + drain_s
    recorder.pump()
    if recorder.drained():
        return
    log.info(
        "recorder: taking in what is on its way (%s; at most %.0f s, signal again to stop now)",
        _still(recorder),
        drain_s,
    )
    hurry = hurry or threading.Event()
    while time.monotonic() < deadline and not hurry.is_set():
        hurry.wait(0.05)
        recorder.pump()
        if recorder.drained():
            return
    log.warning("recorder: stopped with %s", _still(recorder))


def _still(recorder: Recorder) -> str:
    names = ", ".join(sorted(recorder.present))
    return f"{names} still publishing" if names else "samples still arriving"


def _trim(recorder: Recorder) -> None:
    """The written buffers' memory back to the OS (counted: trims, KiB returned)."""
    before = rss_kib(os.getpid())
    if trim_heap():
        after = rss_kib(os.getpid())
        recorder.stats.trims += 1
        if before is not None and after is not None and after < before:
            recorder.stats.trimmed_kib += before - after


def _flush_sinks(rec: rr.RecordingStream, recorder: Recorder, *, timeout: float) -> None:
    try:
        rec.flush(timeout_sec=timeout)
    except RuntimeError as exc:  # rerun reports a failed sink (disk full, ...) this way
        if "timed out" in str(exc).lower():
            # Not a failure: the writer thread is behind (a starved CPU) and goes on.
            recorder.stats.flush_timeouts += 1
            recorder.say(
                "flush-timeout",
                logging.WARNING,
                "recorder: the recording's writer "
                "is behind (not flushed within %.0f s); it goes on writing",
                timeout,
            )
            return
        recorder.stats.sink_errors += 1
        recorder.say("sink", logging.ERROR, "recorder: writing the recording failed: %s", exc)
