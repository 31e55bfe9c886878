"""The passive bus tap: what was really on the wire, independent of the daemons.

Every frame is decoded per the DBC without trusting the sender (CRC, counter
and ranges are checked here with the tap's own counter state, and the verdict
travels with the signals), published to Zenoh under ``kiln-hil/<rig>/bus/<Frame>``
so it lands in the same recording as the daemons' own telemetry, and optionally
written raw to a standard CAN log in any format python-can writes, chosen by the
file's suffix (:func:`open_log`).  Frames are stamped with simulated time from the
plant's PlantClock frame, like the controller does.

The tap sends nothing, so every frame it logs is one it received: it marks each as
received (``is_rx``).  python-can's SocketCAN backend marks a frame that another
socket of the same host sent as transmitted (``MSG_DONTROUTE``), and on vcan that is
every frame of the rig; the log's direction column (``Rx``/``Tx`` in .asc and .trc,
``R``/``T`` in candump's .log, the direction flag of .blf and .mf4) would then say
the tap sent them.  .csv and .db have no direction column.
"""

from __future__ import annotations

import logging
import pathlib
import threading
import time
from array import array
from collections import Counter
from collections.abc import Mapping
from typing import Protocol

import can
import numpy as np

from hil.errors import ConfigError, FrameError
from hil.protocol.codec import Codec

log = logging.getLogger("hil.runtime.tap")
#: sim s between the tap's ``wire`` samples (on-wire controller timing so far)
WIRE_EVERY_S = 5.0


class Publisher(Protocol):
    """Where the tap puts what it decoded (a :class:`hil.telemetry.publisher.Telemetry`)."""

    def publish(self, stream: str, t: float, **fields: object) -> None: ...


class Tap(can.Listener):
    """A listener for a :class:`can.Notifier`: decode, check, count, publish."""

    def __init__(
        self,
        codec: Codec,
        telemetry: Publisher | None,
        *,
        speed: float,
        every: int = 1,
        cmd_period_s: float | None = None,
    ) -> None:
        self.codec = codec
        self.tel = telemetry
        self.speed = speed
        self.every = max(1, every)
        self.checker = codec.decoder()  # its own E2E state: independent of the daemons
        self.counts: Counter[str] = Counter()
        self.frames = 0
        self._per_id: Counter[int] = Counter()
        self._clock: tuple[float, float] | None = None  # (SimTime, rx timestamp)
        self._lock = threading.Lock()
        self._last_stats = -1.0
        # On-wire timing (hil.analysis.wire): HeatCmd and PlantTemps kernel timestamps,
        # the commands from the first RUNNING one on; the nominal period in sim s.
        self.cmd_period_s = cmd_period_s or codec.frame("HeatCmd").cycle_time_s or 0.01
        self._cmd_ts: array[float] = array("d")
        self._temps_ts: array[float] = array("d")
        self._last_running = -1
        self._last_wire = -1.0

    def sim_time(self, ts: float) -> float:
        if self._clock is None:
            return float("nan")
        sim, rx = self._clock
        return sim + (ts - rx) * self.speed

    def on_message_received(self, msg: can.Message) -> None:
        try:
            self._handle(msg)
        except Exception as exc:  # never into the notifier thread
            with self._lock:
                self.counts["internal"] += 1
            if self.counts["internal"] == 1:
                log.warning("tap: unexpected %s: %s", type(exc).__name__, exc)

    def _handle(self, msg: can.Message) -> None:
        ts = msg.timestamp or time.time()
        verdict = "ok"
        try:
            dec = self.checker.decode(msg)
        except FrameError as exc:
            verdict = type(exc).__name__
            try:
                dec = self.codec.decode_unchecked(msg)
            except FrameError:
                dec = None
        with self._lock:
            self.frames += 1
            self.counts[verdict] += 1
            if dec is None:
                return
            if dec.name == "PlantClock" and verdict == "ok":
                self._clock = (float(dec.signals["SimTime"]), ts)
            if dec.crc_ok:
                self._wire_frame(dec.name, dec.signals, ts)
            self._per_id[dec.frame_id] += 1
            n = self._per_id[dec.frame_id]
        t = self.sim_time(ts)
        if self.tel is not None and t == t and (n - 1) % self.every == 0:
            self.tel.publish(
                dec.name,
                t,
                valid=verdict == "ok",
                verdict=verdict,
                counter=dec.counter,
                **{k: float(v) for k, v in dec.signals.items()},
            )
            if t - self._last_stats >= 1.0:
                self._last_stats = t
                self.tel.publish("stats", t, frames=self.frames, **dict(self.counts))
            if t - self._last_wire >= WIRE_EVERY_S:
                self.publish_wire(t)

    def _wire_frame(self, name: str, signals: Mapping[str, object], ts: float) -> None:
        if name == "PlantTemps":
            self._temps_ts.append(ts)
        elif name == "HeatCmd":
            running = signals.get("CtrlState") == 1  # CtrlState.RUNNING
            if running or self._last_running >= 0:
                self._cmd_ts.append(ts)
            if running:
                self._last_running = len(self._cmd_ts)

    def wire(self) -> dict[str, float | int | None]:
        """On-wire controller timing so far (:func:`hil.analysis.wire.wire_timing`, wall
        s), over the commands from the first to the last with CtrlState RUNNING."""
        from hil.analysis.wire import wire_timing

        with self._lock:
            cmd = np.frombuffer(self._cmd_ts, dtype=np.float64)[: max(self._last_running, 0)]
            temps = np.frombuffer(self._temps_ts, dtype=np.float64).copy()
            cmd = cmd.copy()
        return wire_timing(cmd, temps, period_s=self.cmd_period_s / self.speed).as_dict()

    def publish_wire(self, t: float | None = None) -> None:
        """Publish :meth:`wire` on ``…/bus/wire`` (at ``t``, default the newest frame's)."""
        if self.tel is None or self._last_running < 0:
            return
        t = self.sim_time(time.time()) if t is None else t
        if t != t:
            return
        self._last_wire = t
        self.tel.publish("wire", t, **{k: v for k, v in self.wire().items() if v is not None})

    def summary(self) -> dict[str, object]:
        wire = self.wire() if self._last_running >= 0 else None
        with self._lock:
            return {"frames": self.frames, "verdicts": dict(self.counts), "wire": wire}


#: python-can's binary writers cannot be gzip-compressed (.blf and .db refuse, .mf4
#: seeks back while writing); its text writers can.
_NO_GZIP = frozenset({".blf", ".db", ".mf4"})


def log_formats() -> list[str]:
    """The log suffixes python-can writes: each writer's, and ``.gz`` of the text ones."""
    from can.io.logger import MESSAGE_WRITERS, _update_writer_plugins

    _update_writer_plugins()
    plain = sorted(MESSAGE_WRITERS)
    return plain + [f"{s}.gz" for s in plain if s not in _NO_GZIP]


def log_suffix(path: pathlib.Path) -> str:
    """``.asc`` or ``.asc.gz``: the suffix that picks the writer."""
    suffixes = [s.lower() for s in path.suffixes]
    if suffixes and suffixes[-1] == ".gz":
        return "".join(suffixes[-2:])
    return suffixes[-1] if suffixes else ""


def check_log_path(path: pathlib.Path) -> None:
    """A ConfigError naming the supported suffixes unless python-can writes ``path``'s."""
    formats = log_formats()
    if log_suffix(path) not in formats:
        raise ConfigError(
            f"--log {path}: python-can writes no {log_suffix(path) or 'suffix-less'} log; "
            f"use one of {', '.join(formats)}"
        )
    if log_suffix(path) == ".mf4":
        from can.io import mf4

        if mf4.asammdf is None:
            raise ConfigError(
                f"--log {path}: writing .mf4 needs asammdf (pip install asammdf), "
                "or log to .blf or .asc"
            )


def open_log(path: pathlib.Path) -> can.Listener:
    """python-can's writer for ``path``, by its suffix (:func:`log_formats`); a
    ConfigError for a suffix it does not write or a writer it cannot load (.mf4
    without asammdf)."""
    check_log_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        return can.Logger(str(path))
    except NotImplementedError as exc:  # .mf4: asammdf is not installed
        raise ConfigError(
            f"--log {path}: {exc} (pip install asammdf, or log to .blf or .asc)"
        ) from None
    except (ValueError, OSError) as exc:
        raise ConfigError(f"--log {path}: {exc}") from None


class MarkReceived(can.Listener):
    """Passes each frame on marked as received (``is_rx``): see the module docstring."""

    def __init__(self, listener: can.Listener) -> None:
        self.listener = listener

    def on_message_received(self, msg: can.Message) -> None:
        msg.is_rx = True
        self.listener.on_message_received(msg)

    def stop(self) -> None:
        self.listener.stop()
