"""End-to-end protection of our CAN frames: AUTOSAR E2E Profile 1, variant 1A.

Pure functions and a small state machine; no I/O.  The daemons' receivers check
their peers' cyclic frames with the full receive side of :mod:`hil.protocol.e2e_sm`
(Profile 1 check with SyncCounter, arrival time, the E2E state machine); the
:class:`CounterMonitor` here is the plain counter check the other receivers use.

Layout (every frame of ``dbc/kiln_hil.dbc``, whose ``E2E_*`` message attributes say
so): CRC offset 0 (byte 0 is the CRC), counter offset 8 (the low nibble of byte 1),
Data ID mode ``E2E_P01_DATAID_BOTH``, data length 64 bits.

- CRC: CRC-8 SAE J1850 (polynomial 0x1D) as Profile 1 uses it: start value 0x00 and
  no final XOR over the data ID's low byte, the data ID's high byte, then payload
  bytes 1..7 (byte 0, the CRC itself, is left out).  AUTOSAR's E2E_P01 chains
  ``Crc_CalculateCRC8`` calls whose 0xFF start and final XOR cancel, so what the check
  sees is J1850 with 0x00 and 0x00 -- not the catalogued CRC-8/SAE-J1850 with 0xFF and
  0xFF, which :func:`crc8_j1850` still computes.  The data ID is a 16-bit number per
  frame, read from the DBC (``E2E_DataID``), so a frame copied onto another ID fails
  its CRC.
- Counter: 0, 1, ..., 14, 0, ... (modulo 15, as Profile 1 has it); 15 is never sent
  and a received 15 is invalid.
"""

from __future__ import annotations

from enum import Enum, IntEnum
from typing import NamedTuple, Protocol

#: Counter values run 0..COUNTER_MAX and then wrap to 0.
COUNTER_MAX = 14
#: Number of distinct valid counter values (the modulus of counter arithmetic).
COUNTER_MODULUS = COUNTER_MAX + 1
#: The 4-bit value that is never sent.
COUNTER_INVALID = 15

#: Profile 1 variant 1A, the layout the fast path implements (offsets in bits).
CRC_OFFSET_BITS = 0
COUNTER_OFFSET_BITS = 8

_POLY = 0x1D
#: The catalogued CRC-8/SAE-J1850 (check value 0x4B for b"123456789").
_J1850_INIT = 0xFF
_J1850_XOR_OUT = 0xFF
#: What E2E Profile 1's CRC amounts to: start 0x00, no final XOR.
P01_CRC_START = 0x00
P01_CRC_XOR_OUT = 0x00


class DataIdMode(IntEnum):
    """How Profile 1 puts the 16-bit data ID into the CRC (AUTOSAR's E2E_P01DataIDMode).

    The values are AUTOSAR's (and the ``autosar-e2e`` package's) constants.  Only BOTH
    is implemented here: both bytes, low then high, enter the CRC and none is sent.
    """

    BOTH = 0
    ALT = 1
    LOW = 2
    NIBBLE = 3


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ _POLY) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


#: The CRC-8 SAE J1850 lookup table (byte -> CRC step).
CRC_TABLE = _make_table()
_TABLE = CRC_TABLE


def crc8_j1850(data: bytes, *, init: int = _J1850_INIT, xor_out: int = _J1850_XOR_OUT) -> int:
    """CRC-8 SAE J1850 of ``data`` (default: the catalogued one, check value 0x4B).

    ``init=0, xor_out=0`` is the CRC as E2E Profile 1 sees it.
    """
    crc = init
    table = _TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc ^ xor_out


def crc8_update(crc: int, data: bytes) -> int:
    """Feed ``data`` into a running (not yet final-XORed) J1850 CRC state."""
    table = _TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc


def e2e_seed(data_id: int) -> int:
    """The running P01 CRC state after the data ID's low and high byte (mode BOTH).

    Precomputed once per frame; raises ValueError for a data ID outside 0..0xFFFF.
    """
    if not 0 <= data_id <= 0xFFFF:
        raise ValueError(f"E2E data ID {data_id} outside 0..0xFFFF")
    return _TABLE[_TABLE[P01_CRC_START ^ (data_id & 0xFF)] ^ (data_id >> 8)]


def e2e_finish(seed: int, body: bytes) -> int:
    """The P01 CRC from a frame's seed (:func:`e2e_seed`) and its bytes 1..7 (``body``)."""
    return crc8_update(seed, body) ^ P01_CRC_XOR_OUT


def e2e_crc(data_id: int, payload: bytes) -> int:
    """The E2E Profile 1 CRC of a frame: data-ID low byte, high byte, then ``payload[1:]``.

    ``payload`` is the whole frame data (its byte 0, where the CRC goes, is skipped).
    """
    return e2e_finish(e2e_seed(data_id), payload[1:])


def next_counter(counter: int) -> int:
    """The counter value that follows ``counter`` (14 wraps to 0)."""
    return (counter + 1) % COUNTER_MODULUS


def counter_delta(received: int, last: int) -> int:
    """How far ``received`` is ahead of ``last``, modulo 15 (0 = repeated, 1 = next)."""
    return (received - last) % COUNTER_MODULUS


class Verdict(Enum):
    """The result of checking one received counter (AUTOSAR Profile 1 statuses)."""

    #: First frame seen (or first after :meth:`CounterMonitor.reset`): accepted.
    INITIAL = "initial"
    #: The expected next counter: accepted.
    OK = "ok"
    #: Some frames were lost, but no more than the allowed delta: accepted.
    OK_SOME_LOST = "ok_some_lost"
    #: Same counter as the last accepted frame (stale or replayed): rejected.
    REPEATED = "repeated"
    #: Jumped further than the allowed delta: rejected (the monitor resynchronises).
    WRONG_SEQUENCE = "wrong_sequence"
    #: Not a valid counter value (15, or outside 0..15): rejected.
    INVALID = "invalid"
    #: In sequence, but still resynchronising after a jump or repeats
    #: (:mod:`hil.protocol.e2e_sm`): rejected.
    SYNC = "sync"
    #: Arrived too soon after the last frame of its ID to be the next one (a replay or a
    #: copy sent right behind it; :mod:`hil.protocol.e2e_sm`): rejected.
    EARLY = "early"
    #: A good counter while the E2E state machine is not VALID (:mod:`hil.protocol.e2e_sm`):
    #: rejected.
    NOT_VALID = "not valid (E2E state machine INVALID)"
    #: A good counter at start-up, before the state machine is VALID: not used, not a fault.
    UNCONFIRMED = "unconfirmed (E2E state machine INIT)"

    @property
    def accepted(self) -> bool:
        """Whether a frame with this verdict may be used."""
        return self in _ACCEPTED


_ACCEPTED = frozenset({Verdict.INITIAL, Verdict.OK, Verdict.OK_SOME_LOST})


class CounterChecker(Protocol):
    """What a :class:`~hil.protocol.frames.FrameDecoder` checks one frame ID's counter
    with: :class:`CounterMonitor` or :class:`hil.protocol.e2e_sm.E2EReceiver`."""

    @property
    def last(self) -> int | None: ...

    def reset(self) -> None: ...

    def crc_error(self) -> None: ...

    def check(self, counter: int, t: float = 0.0) -> CounterCheck: ...


class CounterCheck(NamedTuple):
    """A verdict, how many frames were lost before this one, and whether to use it."""

    verdict: Verdict
    lost: int
    accepted: bool


class CounterMonitor:
    """Checks the rolling counter of one frame ID, as AUTOSAR E2E Profile 1 does.

    ``max_delta`` is Profile 1's MaxDeltaCounterInit: the largest accepted jump
    (1 accepts only the next counter, 2 tolerates one lost frame).  As in Profile 1,
    each repeated counter widens the allowed jump by one (up to 14), so a stream
    that stalls and resumes is not rejected twice; any accepted frame or a wrong
    sequence resets it.  After WRONG_SEQUENCE the monitor takes the received
    counter as the new reference, so the following frame is OK again.
    """

    __slots__ = ("_allowed", "_last", "max_delta")

    def __init__(self, max_delta: int = 2) -> None:
        if not 1 <= max_delta <= COUNTER_MAX:
            raise ValueError(f"max_delta must be in 1..{COUNTER_MAX}, got {max_delta}")
        self.max_delta = max_delta
        self._allowed = max_delta
        self._last: int | None = None

    @property
    def last(self) -> int | None:
        """The last accepted counter (None before the first frame)."""
        return self._last

    def reset(self) -> None:
        """Forget the history: the next frame is INITIAL."""
        self._last = None
        self._allowed = self.max_delta

    def crc_error(self) -> None:
        """A frame of this ID failed its CRC (nothing to update here)."""

    def check(self, counter: int, t: float = 0.0) -> CounterCheck:
        """Check a received counter and update the state (``t``, the arrival time, is not
        used here: see :class:`hil.protocol.e2e_sm.E2EReceiver`)."""
        if not 0 <= counter <= COUNTER_MAX:
            return _INVALID
        last = self._last
        if last is None:
            self._last = counter
            return _INITIAL
        delta = (counter - last) % COUNTER_MODULUS
        if delta == 0:
            self._allowed = min(self._allowed + 1, COUNTER_MAX)
            return _REPEATED
        allowed = self._allowed
        self._allowed = self.max_delta
        self._last = counter
        if delta == 1:
            return _OK
        if delta <= allowed:
            return CounterCheck(Verdict.OK_SOME_LOST, delta - 1, True)
        return CounterCheck(Verdict.WRONG_SEQUENCE, delta - 1, False)


_OK = CounterCheck(Verdict.OK, 0, True)
_INITIAL = CounterCheck(Verdict.INITIAL, 0, True)
_REPEATED = CounterCheck(Verdict.REPEATED, 0, False)
_INVALID = CounterCheck(Verdict.INVALID, 0, False)
