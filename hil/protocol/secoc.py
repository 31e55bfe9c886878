"""SecOC-style authentication of the privileged frames: pure, no I/O and no clock.

A privileged frame (``SetPoints``, ``PlantCommand``) is one half of a *secured PDU*;
the other half is its authenticator frame (``SetPointsAuth``, ``PlantCommandAuth``),
sent right after it.  The payload frame is unchanged (``SetPoints`` uses all 64 bits),
so a node that does not authenticate still decodes it; the DBC's ``SecOC_*`` message
attributes on the authenticator frame say everything a third-party node needs
(:class:`SecOCParams`).  The authenticator frame carries, after its own E2E CRC and
counter:

- ``MessageLink`` (4 bits): the payload frame's E2E counter, so a receiver pairs the
  authenticator with the payload it is for (AUTOSAR SecOC's message link);
- ``FreshnessValue`` (16 bits): the low bits of a 64-bit freshness value, the
  sender's wall clock in ``SecOC_FreshnessTick_us`` ticks since the Unix epoch,
  strictly increasing per message (:class:`FreshnessCounter`);
- ``Authenticator`` (32 bits): AES-128-CMAC (RFC 4493) over the data ID (2 bytes,
  big-endian), the payload frame's 8 bytes (its E2E CRC and counter included) and the
  full freshness value (8 bytes, big-endian), truncated to its leftmost 32 bits.

A receiver rebuilds the full freshness value from the low bits and its own clock
(:func:`reconstruct`), rejects one outside its acceptance window or not newer than
the last it accepted (a replay), then checks the MAC (:class:`SecuredRx`).
"""

from __future__ import annotations

import hmac
import string
from dataclasses import dataclass
from enum import Enum
from typing import Any, Generic, TypeVar

from hil.errors import ConfigError

#: AES-128: the key is 16 bytes.
KEY_BYTES = 16
#: The full freshness value, as it enters the MAC.
FRESHNESS_BITS = 64
#: The message link: the payload frame's 4-bit E2E counter.
LINK_BITS = 4

ATTR_AUTHENTIC_PDU = "SecOC_AuthenticPdu"
ATTR_DATA_ID = "SecOC_DataID"
ATTR_ALGORITHM = "SecOC_Algorithm"
ATTR_MAC_BITS = "SecOC_AuthInfoTxLength"
ATTR_FV_BITS = "SecOC_FreshnessValueLength"
ATTR_FV_TX_BITS = "SecOC_FreshnessValueTxLength"
ATTR_FV_TICK_US = "SecOC_FreshnessTick_us"
ATTR_LINK_BITS = "SecOC_MessageLinkLength"
#: The algorithm this module implements (``SecOC_Algorithm``'s value).
AES128_CMAC = "AES128_CMAC"

#: The authenticator frame's payload signals.
SIG_LINK = "MessageLink"
SIG_FRESHNESS = "FreshnessValue"
SIG_MAC = "Authenticator"


@dataclass(frozen=True, slots=True)
class SecOCParams:
    """One secured PDU as the DBC states it: the payload frame, its authenticator
    frame and the layout of the authenticator."""

    payload: str
    auth: str
    data_id: int
    mac_bits: int
    fv_tx_bits: int
    fv_tick_us: int
    link_bits: int

    @property
    def fv_tick_s(self) -> float:
        return self.fv_tick_us * 1e-6


def _attr(msg: Any, name: str) -> Any:
    attr = (msg.dbc.attributes if msg.dbc is not None else {}).get(name)
    if attr is None:
        return None
    definition = attr.definition
    if definition.type_name == "ENUM" and isinstance(attr.value, int):
        choices = list(definition.choices or ())
        return choices[attr.value] if 0 <= attr.value < len(choices) else attr.value
    return attr.value


def read_secoc(db: Any, where: str) -> dict[str, SecOCParams]:
    """Payload frame name -> its secured PDU, from every message of cantools database
    ``db`` that carries ``SecOC_AuthenticPdu``; the layout is checked (ConfigError
    naming ``where``, the frame and the attribute or signal)."""
    out: dict[str, SecOCParams] = {}
    names = {m.name for m in db.messages}
    for msg in db.messages:
        payload = _attr(msg, ATTR_AUTHENTIC_PDU)
        if not payload:
            continue
        at = f"{where}: frame {msg.name} (0x{msg.frame_id:X})"
        if payload not in names:
            raise ConfigError(f"{at}: {ATTR_AUTHENTIC_PDU} {payload!r} is not a frame of the DBC")
        values = {}
        for name in (ATTR_DATA_ID, ATTR_MAC_BITS, ATTR_FV_BITS, ATTR_FV_TX_BITS, ATTR_FV_TICK_US):
            v = _attr(msg, name)
            if not isinstance(v, int):
                raise ConfigError(f"{at}: SecOC attribute {name} missing or not an INT")
            values[name] = v
        link = _attr(msg, ATTR_LINK_BITS)
        if link != LINK_BITS:
            raise ConfigError(f"{at}: {ATTR_LINK_BITS} must be {LINK_BITS} (the E2E counter)")
        algorithm = _attr(msg, ATTR_ALGORITHM)
        if algorithm != AES128_CMAC:
            raise ConfigError(f"{at}: {ATTR_ALGORITHM} is {algorithm!r}; only {AES128_CMAC}")
        if values[ATTR_FV_BITS] != FRESHNESS_BITS:
            raise ConfigError(f"{at}: {ATTR_FV_BITS} must be {FRESHNESS_BITS}")
        if values[ATTR_FV_TICK_US] <= 0:
            raise ConfigError(f"{at}: {ATTR_FV_TICK_US} must be > 0")
        p = SecOCParams(
            payload=str(payload),
            auth=msg.name,
            data_id=values[ATTR_DATA_ID],
            mac_bits=values[ATTR_MAC_BITS],
            fv_tx_bits=values[ATTR_FV_TX_BITS],
            fv_tick_us=values[ATTR_FV_TICK_US],
            link_bits=LINK_BITS,
        )
        signals = {s.name: s for s in msg.signals}
        for sig, bits in (
            (SIG_LINK, p.link_bits),
            (SIG_FRESHNESS, p.fv_tx_bits),
            (SIG_MAC, p.mac_bits),
        ):
            s = signals.get(sig)
            if s is None or s.length != bits or s.is_signed or s.scale != 1 or s.offset != 0:
                raise ConfigError(
                    f"{at}: needs an unsigned raw signal {sig} of {bits} bits, as its "
                    "SecOC attributes say"
                )
        if not 8 <= p.mac_bits <= 128 or not 1 <= p.fv_tx_bits <= FRESHNESS_BITS:
            raise ConfigError(f"{at}: {ATTR_MAC_BITS} or {ATTR_FV_TX_BITS} out of range")
        if p.payload in out:
            raise ConfigError(f"{at}: {p.payload} has two authenticator frames")
        out[p.payload] = p
    return out


# ----------------------------------------------------------------------------- the key


def parse_key(data: bytes, where: str) -> bytes:
    """The AES-128 key from a key file's bytes: 16 raw bytes, or 32 hex digits (a line
    of text).  Anything else is a ConfigError naming ``where``."""
    if len(data) == KEY_BYTES:
        return bytes(data)
    text = data.strip()
    if len(text) == 2 * KEY_BYTES and all(chr(b) in string.hexdigits for b in text):
        return bytes.fromhex(text.decode())
    raise ConfigError(
        f"{where}: not an AES-128 key ({len(data)} bytes): give 16 raw bytes or 32 hex digits"
    )


class Mac:
    """AES-128-CMAC of a secured PDU, truncated to the DBC's length."""

    def __init__(self, key: bytes, params: SecOCParams) -> None:
        from cryptography.hazmat.primitives.ciphers.algorithms import AES

        if len(key) != KEY_BYTES:
            raise ValueError(f"AES-128 needs a {KEY_BYTES}-byte key, got {len(key)}")
        self._algorithm = AES(key)
        self.params = params

    def full(self, data: bytes) -> bytes:
        """The untruncated 16-byte CMAC of ``data``."""
        from cryptography.hazmat.primitives.cmac import CMAC

        c = CMAC(self._algorithm)
        c.update(data)
        return c.finalize()

    def __call__(self, pdu: bytes, freshness: int) -> int:
        """The truncated authenticator of payload frame ``pdu`` at ``freshness``."""
        p = self.params
        msg = (
            p.data_id.to_bytes(2, "big")
            + bytes(pdu)
            + (freshness % (1 << FRESHNESS_BITS)).to_bytes(8, "big")
        )
        return int.from_bytes(self.full(msg), "big") >> (128 - p.mac_bits)


# ----------------------------------------------------------------------------- freshness


def ticks(wall_s: float, params: SecOCParams) -> int:
    """The time-based freshness value at wall time ``wall_s`` (Unix seconds)."""
    return int(wall_s * 1_000_000) // params.fv_tick_us


def truncate(freshness: int, bits: int) -> int:
    """The low ``bits`` of a freshness value (what the frame carries)."""
    return freshness & ((1 << bits) - 1)


def reconstruct(low: int, reference: int, bits: int) -> int:
    """The full freshness value whose low ``bits`` are ``low``, nearest to ``reference``
    (the receiver's own clock), ties to the later one."""
    span = 1 << bits
    base = reference - (reference % span) + low
    candidates = (base - span, base, base + span)
    return min(candidates, key=lambda c: (abs(c - reference), -c))


class FreshnessCounter:
    """The sender's freshness values: its clock's ticks, strictly increasing even when
    two frames fall in one tick or the clock steps back."""

    def __init__(self, params: SecOCParams) -> None:
        self.params = params
        self.last = -1

    def next(self, wall_s: float) -> int:
        self.last = max(ticks(wall_s, self.params), self.last + 1)
        return self.last


# ----------------------------------------------------------------------------- receive


class AuthVerdict(Enum):
    """What a receiver made of a privileged frame (each counted by kind)."""

    #: Authenticated: the MAC matched a fresh freshness value.
    ACCEPTED = "accepted"
    #: Taken without an authenticator: the rig allows unauthenticated ones (a lab bench).
    UNAUTHENTICATED = "unauthenticated"
    #: Rejected: privileged frames are off (no key, unauthenticated ones not allowed).
    REFUSED = "refused"
    #: Rejected: no authenticator frame followed the payload in time.
    MISSING = "missing"
    #: Rejected: an authenticator for no pending payload, or for another one (its link).
    UNMATCHED = "unmatched"
    #: Rejected: the freshness value is outside the window or not newer than the last
    #: accepted one (a replay, or a clock too far off).
    STALE = "stale"
    #: Rejected: wrong authenticator (a forgery, or another key).
    BAD_MAC = "bad_mac"

    @property
    def accepted(self) -> bool:
        return self in (AuthVerdict.ACCEPTED, AuthVerdict.UNAUTHENTICATED)


T = TypeVar("T")


@dataclass
class _Pending(Generic[T]):
    item: T
    pdu: bytes
    counter: int
    arrived: float


class SecuredRx(Generic[T]):
    """The receive side of one secured PDU, fed in arrival order.

    :meth:`payload` when a new payload frame arrives (it waits, pending, for its
    authenticator), :meth:`authenticator` when an authenticator frame arrives,
    :meth:`expire` once per cycle.  ``window_s``: how far (wall) a freshness value
    may be from the receiver's clock; ``wait_s``: how long after its payload an
    authenticator may arrive.  Times: ``arrived``/``now`` on one monotonic clock,
    ``wall`` the receiver's wall clock (Unix seconds).
    """

    def __init__(self, mac: Mac, *, window_s: float, wait_s: float) -> None:
        self.mac = mac
        self.params = mac.params
        self.window = max(1, round(window_s / self.params.fv_tick_s))
        self.wait_s = wait_s
        self.last_freshness: int | None = None
        self._pending: _Pending[T] | None = None

    def payload(self, item: T, pdu: bytes, counter: int, arrived: float) -> AuthVerdict | None:
        """A new payload frame; MISSING for the one it replaces if that was still waiting."""
        dropped = self._pending is not None
        self._pending = _Pending(item, bytes(pdu), counter, arrived)
        return AuthVerdict.MISSING if dropped else None

    def authenticator(
        self, link: int, freshness_low: int, mac: int, arrived: float, wall: float
    ) -> tuple[AuthVerdict, T | None]:
        """Check an authenticator frame against the pending payload: the verdict, and
        the payload's item when it is ACCEPTED."""
        p, pend = self.params, self._pending
        if pend is None or link != pend.counter:
            return AuthVerdict.UNMATCHED, None
        if arrived - pend.arrived > self.wait_s:
            return AuthVerdict.UNMATCHED, None  # the payload's MISSING comes from expire()
        now = ticks(wall, p)
        fv = reconstruct(freshness_low, now, p.fv_tx_bits)
        last = self.last_freshness
        if abs(fv - now) > self.window or (last is not None and fv <= last):
            self._pending = None
            return AuthVerdict.STALE, None
        if not hmac.compare_digest(
            mac.to_bytes(16, "big"), self.mac(pend.pdu, fv).to_bytes(16, "big")
        ):
            self._pending = None
            return AuthVerdict.BAD_MAC, None
        self._pending = None
        self.last_freshness = fv
        return AuthVerdict.ACCEPTED, pend.item

    def expire(self, now: float) -> AuthVerdict | None:
        """MISSING when the pending payload has waited longer than ``wait_s``."""
        pend = self._pending
        if pend is not None and now - pend.arrived > self.wait_s:
            self._pending = None
            return AuthVerdict.MISSING
        return None


def sign(mac: Mac, fresh: FreshnessCounter, pdu: bytes, wall: float) -> dict[str, int]:
    """The authenticator frame's payload signals for payload frame ``pdu`` (whose E2E
    counter is the low nibble of byte 1) sent at wall time ``wall``."""
    p = mac.params
    fv = fresh.next(wall)
    return {
        SIG_LINK: pdu[1] & 0x0F,
        SIG_FRESHNESS: truncate(fv, p.fv_tx_bits),
        SIG_MAC: mac(pdu, fv),
    }
