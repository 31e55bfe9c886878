"""Encoding and decoding of frames by their plans, with E2E filled in and checked.

:class:`FrameEncoder` owns one frame's rolling counter; :class:`FrameDecoder` checks
kind, ID, length, CRC, counter and ranges of what it receives.  Every error is one of
:mod:`hil.errors` and names the frame, the signal, the value and the limits.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, NamedTuple

import can

from hil.errors import BadCounter, BadCrc, BadLength, FrameError, OutOfRange, UnknownFrame
from hil.protocol.e2e import (
    COUNTER_MAX,
    CRC_TABLE,
    CounterChecker,
    CounterMonitor,
    Verdict,
    next_counter,
)
from hil.protocol.plan import (
    FRAME_LENGTH,
    FramePlan,
    SignalPlan,
    SignalValue,
    crc_body,
    limits_text,
)


class NotReceived(UnknownFrame):
    """A frame of the DBC that this decoder was not built to receive (not a fault)."""


class Unconfirmed(NotReceived):
    """A good frame the E2E state machine has not confirmed yet (its start-up: not a
    fault, and not used)."""


class Decoded(NamedTuple):
    """A decoded frame.

    ``signals`` holds the physical values of every signal except the E2E ones
    (``counter`` and ``raw[0]`` carry those).  ``verdict``/``lost`` come from the
    counter check (None/0 from :meth:`FrameDecoder.decode_unchecked`); ``crc_ok``
    is always True from :meth:`FrameDecoder.decode`.
    """

    name: str
    frame_id: int
    signals: dict[str, SignalValue]
    counter: int
    raw: bytes
    timestamp: float
    verdict: Verdict | None = None
    lost: int = 0
    crc_ok: bool = True


class FrameEncoder:
    """Encodes one frame; owns its rolling counter (starts at 0, 0..14)."""

    __slots__ = ("_counter", "_plan", "_signals")

    def __init__(self, plan: FramePlan) -> None:
        self._plan = plan
        self._signals = plan.signals
        self._counter = 0

    @property
    def name(self) -> str:
        return self._plan.name

    @property
    def frame_id(self) -> int:
        return self._plan.frame_id

    @property
    def data_id(self) -> int:
        """The E2E data ID that enters the CRC (the DBC's ``E2E_DataID``)."""
        return self._plan.data_id

    @property
    def counter(self) -> int:
        """The counter the next :meth:`encode` will send."""
        return self._counter

    @property
    def signal_names(self) -> tuple[str, ...]:
        """The signals :meth:`encode` expects (all of them, E2E excluded)."""
        return tuple(p.name for p in self._signals)

    def encode(self, **signals: SignalValue | str) -> can.Message:
        """A classic 8-byte data frame carrying ``signals``, CRC and the next counter.

        Every payload signal must be given (enumerated ones also by their value
        table name).  Raises :class:`OutOfRange` for a value outside the DBC's
        min/max or not finite, :class:`FrameError` for a missing or unknown signal.
        """
        data = self.pack(signals, counter=self._counter)
        self._counter = next_counter(self._counter)
        return can.Message(
            arbitration_id=self._plan.frame_id, is_extended_id=False, dlc=FRAME_LENGTH, data=data
        )

    def pack(self, signals: Mapping[str, SignalValue | str], *, counter: int) -> bytes:
        """The frame data for ``signals`` with the given counter (no state change)."""
        plan = self._plan
        if not 0 <= counter <= COUNTER_MAX:
            raise OutOfRange(f"{plan.name}: E2E counter {counter} outside [0, {COUNTER_MAX}]")
        word = counter << 8
        try:
            for p, name, lo, hi, linear, identity, scale, offset, mask, shift in plan.pack:
                v = signals[name]
                try:
                    inside = lo <= v <= hi
                except TypeError:  # a value-table name, or not a number
                    inside = False
                if not inside:
                    v = self._check_slow(p, v)
                if linear:
                    raw = round((v - offset) / scale)
                elif identity and type(v) is int:
                    raw = v
                else:
                    raw = p.to_raw(v)  # cantools' own conversion
                word |= (raw & mask) << shift
        except KeyError:
            missing = [p.name for p in self._signals if p.name not in signals]
            raise FrameError(f"{plan.name}: missing signal(s) {', '.join(missing)}") from None
        if len(signals) != len(self._signals):
            unknown = sorted(set(signals) - plan.names)
            raise FrameError(
                f"{plan.name}: unknown signal(s) {', '.join(unknown)}; "
                f"expected {', '.join(sorted(plan.names))}"
            )
        body = (word >> 8).to_bytes(FRAME_LENGTH - 1, "little")
        return bytes((crc_body(plan.crc_seed, body),)) + body

    def _check_slow(self, p: SignalPlan, v: Any) -> SignalValue:
        """The value of ``v`` if a value-table name; otherwise the range error."""
        where = f"{self._plan.name}.{p.name}"
        if isinstance(v, str):
            if v in p.inverse_choices:
                return p.inverse_choices[v]
            raise OutOfRange(
                f"{where}: {v!r} is not in its value table "
                f"({', '.join(p.inverse_choices) or 'none'})"
            )
        try:
            finite = math.isfinite(v)
        except TypeError:
            raise OutOfRange(f"{where}: {v!r} is not a number") from None
        if not finite:
            raise OutOfRange(f"{where}: value {v} is not finite; limits {limits_text(p)}")
        if p.enc_lo <= v <= p.enc_hi:  # e.g. a Decimal or numpy scalar
            return v
        if p.choice_raws and p.to_raw(v) in p.choice_raws:
            return v
        raise OutOfRange(f"{where}: value {v} outside {limits_text(p)}")


class FrameDecoder:
    """Decodes received frames, with per-ID counter state (not thread-safe)."""

    __slots__ = ("_known", "_monitors", "_plans")

    def __init__(
        self,
        plans: Mapping[int, FramePlan],
        max_delta: int | None = None,
        known: Mapping[int, str] | None = None,
    ) -> None:
        """``max_delta``: the largest counter jump accepted, for every frame; None takes
        each frame's own (its plan's, from the DBC)."""
        self._plans = dict(plans)
        self._known = dict(known or {})
        self._monitors: dict[int, CounterChecker] = {
            fid: CounterMonitor(p.max_delta if max_delta is None else max_delta)
            for fid, p in self._plans.items()
        }

    def use_checker(self, frame_id: int, checker: CounterChecker) -> None:
        """Check ``frame_id``'s counter with ``checker`` (e.g. an
        :class:`hil.protocol.e2e_sm.E2EReceiver`) instead of a plain CounterMonitor."""
        if frame_id not in self._monitors:
            raise KeyError(f"0x{frame_id:03X} is not a frame this decoder receives")
        self._monitors[frame_id] = checker

    @property
    def frame_ids(self) -> frozenset[int]:
        """The IDs this decoder accepts."""
        return frozenset(self._plans)

    def reset(self) -> None:
        """Forget every counter history (the next frame of each ID is INITIAL)."""
        for m in self._monitors.values():
            m.reset()

    def decode(self, msg: can.Message) -> Decoded:
        """Check and decode ``msg``: frame kind, ID, length, CRC, counter, ranges.

        Raises UnknownFrame, BadLength, BadCrc, BadCounter or OutOfRange.  A frame
        that passes the counter check updates the counter state even when a signal
        is then out of range.
        """
        plan, data = self._frame(msg)
        word = int.from_bytes(data, "little")
        crc = plan.crc_seed  # P01: no final XOR
        for b in data[1:]:
            crc = CRC_TABLE[crc ^ b]
        if crc != data[0]:
            self._monitors[plan.frame_id].crc_error()
            raise BadCrc(
                f"{plan.name} (0x{plan.frame_id:03X}): CRC 0x{data[0]:02X}, expected 0x{crc:02X}"
            )
        counter = (word >> 8) & 0xF
        monitor = self._monitors[plan.frame_id]
        check = monitor.check(counter, msg.timestamp)
        if not check.accepted:
            last = monitor.last
            text = f"{plan.name} (0x{plan.frame_id:03X}): counter {counter} after {last}"
            if check.verdict in (Verdict.INITIAL, Verdict.UNCONFIRMED):
                raise Unconfirmed(f"{text}: {check.verdict.value}")
            raise BadCounter(f"{text}: {check.verdict.value}")
        values: dict[str, SignalValue] = {}
        for name, shift, mask, sign_bit, lo, hi, table, scale, offset, identity in plan.unpack:
            raw = (word >> shift) & mask
            if raw & sign_bit:
                raw -= mask + 1
            if not lo <= raw <= hi and raw not in table:
                raise self._out_of_range(plan, name, raw)
            values[name] = raw if identity else raw * scale + offset
        return Decoded(
            plan.name,
            plan.frame_id,
            values,
            counter,
            data,
            msg.timestamp,
            check.verdict,
            check.lost,
        )

    def decode_unchecked(self, msg: can.Message) -> Decoded:
        """Decode without CRC, counter or range checks and without state (passive tap).

        Still raises UnknownFrame or BadLength (nothing to decode then);
        ``crc_ok`` says whether the CRC matched.
        """
        plan, data = self._frame(msg)
        word = int.from_bytes(data, "little")
        values: dict[str, SignalValue] = {}
        for name, shift, mask, sign_bit, _lo, _hi, _table, scale, offset, identity in plan.unpack:
            raw = (word >> shift) & mask
            if raw & sign_bit:
                raw -= mask + 1
            values[name] = raw if identity else raw * scale + offset
        crc_ok = crc_body(plan.crc_seed, data[1:]) == data[0]
        return Decoded(
            plan.name,
            plan.frame_id,
            values,
            (word >> 8) & 0xF,
            data,
            msg.timestamp,
            None,
            0,
            crc_ok,
        )

    @staticmethod
    def _out_of_range(plan: FramePlan, name: str, raw: int) -> OutOfRange:
        p = next(p for p in plan.signals if p.name == name)
        return OutOfRange(
            f"{plan.name}.{name}: value {raw * p.scale + p.offset} "
            f"(raw {raw}) outside {limits_text(p)}"
        )

    def _frame(self, msg: can.Message) -> tuple[FramePlan, bytes]:
        fid = msg.arbitration_id
        if msg.is_error_frame:
            raise UnknownFrame(f"error frame (0x{fid:X}) rejected: not a data frame")
        if msg.is_extended_id:
            raise UnknownFrame(f"extended ID 0x{fid:08X} rejected: the DBC has 11-bit IDs only")
        if msg.is_remote_frame:
            raise UnknownFrame(f"remote frame 0x{fid:03X} rejected: the DBC has data frames only")
        if msg.is_fd:
            raise UnknownFrame(f"CAN FD frame 0x{fid:03X} rejected: the DBC is classic CAN")
        plan = self._plans.get(fid)
        if plan is None:
            if fid in self._known:
                raise NotReceived(
                    f"frame {self._known[fid]} (0x{fid:03X}) is not one this receiver decodes"
                )
            raise UnknownFrame(f"frame 0x{fid:03X} is not in the DBC")
        data = bytes(msg.data)
        if len(data) != FRAME_LENGTH or msg.dlc != FRAME_LENGTH:
            raise BadLength(
                f"{plan.name} (0x{fid:03X}): DLC {msg.dlc} with {len(data)} "
                f"data bytes, expected {FRAME_LENGTH}"
            )
        return plan, data
