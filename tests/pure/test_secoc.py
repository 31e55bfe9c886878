"""The SecOC-style authenticator: AES-128-CMAC against RFC 4493's vectors, the
freshness value's truncation and reconstruction, the receive state machine, and the
DBC's SecOC attributes."""

from __future__ import annotations

from pathlib import Path

import cantools
import pytest

from hil.errors import ConfigError
from hil.protocol.secoc import (
    AuthVerdict,
    FreshnessCounter,
    Mac,
    SecuredRx,
    parse_key,
    read_secoc,
    reconstruct,
    sign,
    ticks,
    truncate,
)
from hil.resources import DBC_PATH

RFC4493_KEY = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")
DB = cantools.database.load_file(DBC_PATH, strict=True)
PDUS = read_secoc(DB, "kiln_hil.dbc")
P = PDUS["SetPoints"]
WALL = 1.7e9


def test_the_dbc_declares_both_privileged_frames_secured() -> None:
    assert {k: (p.auth, p.data_id) for k, p in PDUS.items()} == {
        "SetPoints": ("SetPointsAuth", 0x200),
        "PlantCommand": ("PlantCommandAuth", 0x201),
    }
    assert (P.mac_bits, P.fv_tx_bits, P.fv_tick_us, P.link_bits) == (32, 16, 1000, 4)


@pytest.mark.parametrize(
    ("message", "tag"),
    [
        ("", "bb1d6929e95937287fa37d129b756746"),
        ("6bc1bee22e409f96e93d7e117393172a", "070a16b46b4d4144f79bdd9dd04a287c"),
    ],
)
def test_cmac_is_rfc_4493s(message: str, tag: str) -> None:
    assert Mac(RFC4493_KEY, P).full(bytes.fromhex(message)).hex() == tag


def test_the_authenticator_is_the_leftmost_bits_over_id_pdu_and_freshness() -> None:
    mac = Mac(RFC4493_KEY, P)
    pdu = bytes(range(8))
    fv = 0x0123456789ABCDEF
    full = mac.full(b"\x02\x00" + pdu + fv.to_bytes(8, "big"))
    assert mac(pdu, fv) == int.from_bytes(full[:4], "big")
    assert mac(pdu, fv + 1) != mac(pdu, fv) and mac(bytes(8), fv) != mac(pdu, fv)


def test_the_full_freshness_value_is_rebuilt_across_the_wrap() -> None:
    span = 1 << 16
    for ref in (5 * span + 10, 5 * span + span - 10, 7 * span):
        for d in (-30_000, -1, 0, 1, 30_000):
            fv = ref + d
            assert reconstruct(truncate(fv, 16), ref, 16) == fv, (ref, d)


def test_freshness_strictly_increases_even_when_the_clock_steps_back() -> None:
    f = FreshnessCounter(P)
    a, b, c = f.next(WALL), f.next(WALL), f.next(WALL - 5.0)
    assert a == ticks(WALL, P) and b == a + 1 and c == a + 2


def rx(window_s: float = 2.0) -> SecuredRx[str]:
    return SecuredRx(Mac(RFC4493_KEY, P), window_s=window_s, wait_s=0.25)


def pair(pdu: bytes, wall: float, fresh: FreshnessCounter | None = None) -> dict[str, int]:
    return sign(Mac(RFC4493_KEY, P), fresh or FreshnessCounter(P), pdu, wall)


def check(r: SecuredRx[str], s: dict[str, int], wall: float, arrived: float = 0.0):
    return r.authenticator(s["MessageLink"], s["FreshnessValue"], s["Authenticator"], arrived, wall)


PDU = bytes.fromhex("5a03010203040506")  # E2E counter 3 in byte 1's low nibble


def test_the_receive_side_verdicts() -> None:
    r, f = rx(), FreshnessCounter(P)
    assert r.payload("a", PDU, 3, 0.0) is None
    assert check(r, pair(PDU, WALL, f), WALL + 0.1) == (AuthVerdict.ACCEPTED, "a")
    # The same authenticator again (a replay): not newer than the last accepted.
    s = pair(PDU, WALL + 0.5, f)
    r.payload("b", PDU, 3, 1.0)
    assert check(r, s, WALL + 0.5, 1.0) == (AuthVerdict.ACCEPTED, "b")
    r.payload("c", PDU, 3, 2.0)
    assert check(r, s, WALL + 0.6, 2.0) == (AuthVerdict.STALE, None)
    # Outside the window: a recording played back later.
    r.payload("d", PDU, 3, 3.0)
    assert check(r, pair(PDU, WALL + 1.0), WALL + 10.0, 3.0)[0] is AuthVerdict.STALE
    # One bit of the payload changed: the MAC no longer matches.
    r.payload("e", bytes([PDU[0] ^ 1]) + PDU[1:], 3, 4.0)
    assert check(r, pair(PDU, WALL + 20.0), WALL + 20.0, 4.0)[0] is AuthVerdict.BAD_MAC
    # An authenticator for another payload (its link), or for none.
    r.payload("f", PDU, 4, 5.0)
    assert check(r, pair(PDU, WALL + 21.0), WALL + 21.0, 5.0)[0] is AuthVerdict.UNMATCHED
    assert r.expire(5.2) is None and r.expire(5.3) is AuthVerdict.MISSING
    assert check(r, pair(PDU, WALL + 22.0), WALL + 22.0, 6.0)[0] is AuthVerdict.UNMATCHED
    # A payload replaced before its authenticator came: the first one is MISSING.
    assert r.payload("g", PDU, 3, 7.0) is None
    assert r.payload("h", PDU, 3, 7.01) is AuthVerdict.MISSING


def test_a_key_is_16_bytes_or_32_hex_digits() -> None:
    assert parse_key(RFC4493_KEY, "k") == RFC4493_KEY
    assert parse_key(RFC4493_KEY.hex().encode() + b"\n", "k") == RFC4493_KEY
    with pytest.raises(ConfigError, match=r"^op.key: not an AES-128 key \(15 bytes\)"):
        parse_key(b"x" * 15, "op.key")


def test_a_secoc_layout_other_than_the_attributes_say_is_a_config_error(tmp_path: Path) -> None:
    text = DBC_PATH.read_text().replace(
        'BA_ "SecOC_AuthInfoTxLength" BO_ 514 32;', 'BA_ "SecOC_AuthInfoTxLength" BO_ 514 24;'
    )
    p = tmp_path / "k.dbc"
    p.write_text(text)
    with pytest.raises(ConfigError) as ei:
        read_secoc(cantools.database.load_file(p, strict=True), str(p))
    assert "SetPointsAuth" in str(ei.value) and "Authenticator of 24 bits" in str(ei.value)
