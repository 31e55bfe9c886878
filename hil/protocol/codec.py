"""The one module at the DBC boundary: frames to and from physical signal values.

:class:`Codec` loads ``dbc/kiln_hil.dbc`` once with cantools (strict), checks that
every frame and signal this project uses is there with the expected bit length
(:data:`REQUIRED_SIGNALS`), and precomputes a packing plan per frame.  Encoding and
decoding then run on plain integers; the semantics are cantools' own (same range
check with cantools' tolerance, same rounding, same scaling), which the tests check
against cantools as an oracle.  E2E (AUTOSAR E2E Profile 1: CRC and rolling counter,
:mod:`hil.protocol.e2e`) is filled in on encode and checked on decode, with each
frame's data ID and parameters read from the DBC's ``E2E_*`` message attributes
(:mod:`hil.protocol.e2e_dbc`), which must describe the layout the fast path implements.

Every error is one of :mod:`hil.errors` and names the frame, the signal, the value
and the limits.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any

import can
import cantools

from hil.errors import ConfigError, UnknownFrame
from hil.protocol.e2e_dbc import E2EParams, check_p01, check_unique_data_ids, read_e2e
from hil.protocol.frames import Decoded, FrameDecoder, FrameEncoder, NotReceived
from hil.protocol.plan import (
    FRAME_LENGTH,
    FramePlan,
    SignalValue,
    counter_name,
    crc_body,
    crc_name,
    frame_plan,
    plan_signal,
)
from hil.resources import DBC_PATH

__all__ = [
    "FRAME_LENGTH",
    "REQUIRED_SIGNALS",
    "Codec",
    "Decoded",
    "E2EParams",
    "FrameDecoder",
    "FrameEncoder",
    "FrameInfo",
    "NotReceived",
    "SignalInfo",
    "SignalValue",
    "counter_name",
    "crc_name",
    "frame_bits",
]

#: Frames and signals the code uses, with their bit lengths; checked at start-up.
#: Every frame also carries ``<Frame>_CRC`` (bits 0..7) and ``<Frame>_Counter`` (8..11).
REQUIRED_SIGNALS: dict[str, dict[str, int]] = {
    "PlantTemps": {"SensorStatus": 4, "dT1": 22, "dT2": 22},
    "PlantStatus": {"PlantMode": 4, "Tf1_act": 24, "Tf2_act": 24},
    "PlantClock": {"ClockFlags": 4, "SimTime": 32, "RxRejected": 16},
    "PlantSession": {"SessionFlags": 4, "ControlStart": 32},
    "HeatCmd": {"CtrlState": 4, "Tf1_cmd": 24, "Tf2_cmd": 24},
    "CtrlStatus": {"State": 4, "FaultCode": 8, "FeasMargin": 16, "Sigma": 12, "Eps": 8, "Flags": 4},
    "CtrlGains": {"k1": 24, "k2": 24},
    "CtrlSliding": {"s1": 24, "s2": 24},
    "SetPoints": {"Override": 4, "dT1_ref": 24, "dT2_ref": 24},
    "PlantCommand": {"Command": 8},
    "SetPointsAuth": {"MessageLink": 4, "FreshnessValue": 16, "Authenticator": 32},
    "PlantCommandAuth": {"MessageLink": 4, "FreshnessValue": 16, "Authenticator": 32},
}


@dataclass(frozen=True, slots=True)
class SignalInfo:
    """One signal as the DBC declares it (for docs and telemetry)."""

    name: str
    start: int
    length: int
    is_signed: bool
    factor: float
    offset: float
    minimum: float | None
    maximum: float | None
    unit: str
    comment: str
    choices: Mapping[int, str]


@dataclass(frozen=True, slots=True)
class FrameInfo:
    """One frame as the DBC declares it; ``cycle_time_s`` is None for event frames."""

    name: str
    frame_id: int
    length: int
    cycle_time_s: float | None
    send_type: str | None
    senders: tuple[str, ...]
    receivers: tuple[str, ...]
    comment: str
    signals: tuple[SignalInfo, ...]


def frame_bits(length: int = FRAME_LENGTH) -> int:
    """Worst-case bits on the wire of a standard-ID data frame, stuffing and IFS included.

    ``8n + 47 + floor((34 + 8n - 1) / 4)``: 135 for 8 data bytes.
    """
    return 8 * length + 47 + (34 + 8 * length - 1) // 4


class Codec:
    """The DBC loaded once, checked, and turned into per-frame encoders/decoders."""

    def __init__(self, dbc_path: str | PathLike[str] = DBC_PATH) -> None:
        self.dbc_path = Path(dbc_path)
        self._db = _load(self.dbc_path)
        _check_required(self._db, self.dbc_path)
        plans: dict[int, FramePlan] = {}
        infos: list[FrameInfo] = []
        params: dict[str, E2EParams] = {}
        for msg in self._db.messages:
            _check_layout(msg, self.dbc_path)
            where = f"{self.dbc_path}: frame {msg.name} (0x{msg.frame_id:X})"
            p = params[msg.name] = read_e2e(msg, where)
            check_p01(p, msg, crc_name(msg.name), counter_name(msg.name), where)
            e2e = {crc_name(msg.name), counter_name(msg.name)}
            sigs = tuple(plan_signal(s) for s in msg.signals if s.name not in e2e)
            plans[msg.frame_id] = frame_plan(
                msg.name, msg.frame_id, sigs, data_id=p.data_id, max_delta=p.max_delta_counter_init
            )
            infos.append(_frame_info(msg))
        check_unique_data_ids(params.items(), str(self.dbc_path))
        self._e2e = params
        self._plans = plans
        self._by_name = {p.name: p for p in plans.values()}
        self.frames: tuple[FrameInfo, ...] = tuple(infos)
        self._tap = FrameDecoder(plans, max_delta=1)

    @property
    def database(self) -> cantools.database.can.Database:
        """The cantools database (for tools and tests; the code uses the codec)."""
        return self._db

    def frame(self, name: str) -> FrameInfo:
        """Metadata of a frame by name."""
        for f in self.frames:
            if f.name == name:
                return f
        raise UnknownFrame(f"no frame {name!r} in {self.dbc_path}")

    def frame_id(self, name: str) -> int:
        """The CAN ID of a frame by name."""
        return self._plan(name).frame_id

    def e2e(self, name: str) -> E2EParams:
        """The E2E parameters of a frame by name, as its DBC attributes give them."""
        self._plan(name)  # UnknownFrame for a name not in the DBC
        return self._e2e[name]

    def e2e_crc(self, frame_id: int, data: bytes) -> int:
        """The E2E Profile 1 CRC that ``data`` (8 bytes) on CAN ID ``frame_id`` must
        carry in byte 0, with that frame's data ID from the DBC (for tools that craft
        frames byte by byte)."""
        plan = self._plans.get(frame_id)
        if plan is None:
            raise UnknownFrame(f"frame 0x{frame_id:03X} is not in {self.dbc_path}")
        return crc_body(plan.crc_seed, bytes(data[1:FRAME_LENGTH]))

    def encoder(self, frame_name: str) -> FrameEncoder:
        """A new encoder (with its own counter) for ``frame_name``."""
        return FrameEncoder(self._plan(frame_name))

    def decoder(
        self, frames: Iterable[str] | None = None, *, max_delta: int | None = None
    ) -> FrameDecoder:
        """A new stateful decoder for ``frames`` (default: every frame of the DBC).

        ``max_delta`` is the largest counter jump accepted (see
        :class:`hil.protocol.e2e.CounterMonitor`); by default each frame's
        ``E2E_MaxDeltaCounterInit``.  Frames not listed raise UnknownFrame.
        """
        if frames is None:
            plans = self._plans
        else:
            plans = {p.frame_id: p for p in (self._plan(n) for n in frames)}
        known = {p.frame_id: p.name for p in self._plans.values()}
        return FrameDecoder(plans, max_delta, known)

    def decode_unchecked(self, msg: can.Message) -> Decoded:
        """Stateless decode of any DBC frame (see :meth:`FrameDecoder.decode_unchecked`)."""
        return self._tap.decode_unchecked(msg)

    def bus_load(self, bitrate: int = 500_000, *, speed: float = 1.0) -> float:
        """Worst-case bus load (fraction of ``bitrate``) of the cyclic frames.

        Each frame counts :func:`frame_bits` per cycle; cycle times are in simulated
        seconds, so at ``speed`` times real time the load scales by ``speed``.
        Event frames (and on-change sends) are not counted.
        """
        if bitrate <= 0 or speed <= 0:
            raise ValueError("bitrate and speed must be positive")
        bits_per_s = sum(
            frame_bits(f.length) / f.cycle_time_s * speed for f in self.frames if f.cycle_time_s
        )
        return bits_per_s / bitrate

    def _plan(self, name: str) -> FramePlan:
        try:
            return self._by_name[name]
        except KeyError:
            raise UnknownFrame(f"no frame {name!r} in {self.dbc_path}") from None


def _load(path: Path) -> cantools.database.can.Database:
    if not path.is_file():
        raise ConfigError(f"{path}: DBC file not found")
    try:
        db = cantools.database.load_file(path, strict=True)
    except Exception as e:  # cantools raises several unrelated types on bad files
        raise ConfigError(f"{path}: cannot load DBC: {e}") from e
    if not isinstance(db, cantools.database.can.Database):
        raise ConfigError(f"{path}: not a CAN database")
    return db


def _check_required(db: cantools.database.can.Database, path: Path) -> None:
    names = {m.name: m for m in db.messages}
    for frame, signals in REQUIRED_SIGNALS.items():
        msg = names.get(frame)
        if msg is None:
            raise ConfigError(f"{path}: frame {frame} missing")
        if msg.length != FRAME_LENGTH:
            raise ConfigError(
                f"{path}: frame {frame} is {msg.length} bytes, expected {FRAME_LENGTH}"
            )
        have = {s.name: s for s in msg.signals}
        expected = {crc_name(frame): 8, counter_name(frame): 4, **signals}
        for sig, length in expected.items():
            if sig not in have:
                raise ConfigError(f"{path}: signal {frame}.{sig} missing")
            if have[sig].length != length:
                raise ConfigError(
                    f"{path}: signal {frame}.{sig} is {have[sig].length} bits, expected {length}"
                )


def _check_layout(msg: Any, path: Path) -> None:
    """Every frame must fit the fast path and carry E2E at bits 0..7 and 8..11."""
    where = f"{path}: frame {msg.name} (0x{msg.frame_id:X})"
    if msg.is_extended_frame or msg.frame_id > 0x7FF or msg.is_fd or msg.is_container:
        raise ConfigError(f"{where}: only classic 11-bit data frames are supported")
    if msg.length != FRAME_LENGTH:
        raise ConfigError(f"{where}: {msg.length} bytes, expected {FRAME_LENGTH}")
    by_name = {s.name: s for s in msg.signals}
    for sig, start, length in ((crc_name(msg.name), 0, 8), (counter_name(msg.name), 8, 4)):
        s = by_name.get(sig)
        if s is None or s.start != start or s.length != length or s.is_signed:
            raise ConfigError(f"{where}: needs unsigned {sig} at bits {start}|{length}")
    for s in msg.signals:
        if s.byte_order != "little_endian" or s.is_float or s.is_multiplexer or s.multiplexer_ids:
            raise ConfigError(
                f"{where}: signal {s.name} must be a little-endian, "
                "non-float, non-multiplexed integer signal"
            )


def _frame_info(msg: Any) -> FrameInfo:
    signals = tuple(
        SignalInfo(
            name=s.name,
            start=s.start,
            length=s.length,
            is_signed=s.is_signed,
            factor=s.conversion.scale,
            offset=s.conversion.offset,
            minimum=s.minimum,
            maximum=s.maximum,
            unit=s.unit or "",
            comment=s.comment or "",
            choices={int(k): str(v) for k, v in (s.conversion.choices or {}).items()},
        )
        for s in msg.signals
    )
    cycle = msg.cycle_time / 1000.0 if msg.cycle_time else None
    receivers = sorted({r for s in msg.signals for r in s.receivers})
    return FrameInfo(
        name=msg.name,
        frame_id=msg.frame_id,
        length=msg.length,
        cycle_time_s=cycle,
        send_type=msg.send_type,
        senders=tuple(msg.senders),
        receivers=tuple(receivers),
        comment=msg.comment or "",
        signals=signals,
    )
