"""Each frame's E2E parameters as the DBC's message attributes give them, checked.

A node that is not ours configures its E2E from these attributes alone, and so does
the codec: the data ID comes from ``E2E_DataID``, never from the CAN ID.  The names
are AUTOSAR's ``E2E_P01ConfigType`` fields with an ``E2E_`` prefix (what an AUTOSAR
E2E configuration or CANoe's E2E settings ask for); the offsets and the length are
in bits, as in AUTOSAR.  :func:`check_p01` refuses, at load, any frame whose
attributes describe something other than what the fast path implements: Profile 1,
variant 1A (CRC offset 0, counter offset 8, Data ID mode BOTH, 64 data bits, counter
0..14).  Of the receiver's parameters the DBC carries MaxDeltaCounterInit (per
message, as ``E2E_P01ConfigType`` has it); the others (MaxNoNewOrRepeatedData,
SyncCounterInit, the state machine's window) are the receiving node's policy and live
in the rig file's ``[e2e]`` (:mod:`hil.protocol.e2e_sm`, docs/can.md).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from hil.errors import ConfigError
from hil.protocol.e2e import COUNTER_MAX, COUNTER_OFFSET_BITS, CRC_OFFSET_BITS, DataIdMode

ATTR_PROFILE = "E2E_Profile"
ATTR_DATA_ID = "E2E_DataID"
ATTR_DATA_ID_MODE = "E2E_DataIDMode"
ATTR_CRC_OFFSET = "E2E_CRCOffset"
ATTR_COUNTER_OFFSET = "E2E_CounterOffset"
ATTR_DATA_LENGTH = "E2E_DataLength"
ATTR_COUNTER_MAX = "E2E_CounterMax"
ATTR_MAX_DELTA = "E2E_MaxDeltaCounterInit"
#: Every E2E attribute a protected message carries explicitly.
E2E_ATTRIBUTES = (
    ATTR_PROFILE,
    ATTR_DATA_ID,
    ATTR_DATA_ID_MODE,
    ATTR_CRC_OFFSET,
    ATTR_COUNTER_OFFSET,
    ATTR_DATA_LENGTH,
    ATTR_COUNTER_MAX,
    ATTR_MAX_DELTA,
)

#: ``E2E_Profile``'s value for AUTOSAR E2E Profile 1 (AUTOSAR's category name).
PROFILE_01 = "PROFILE_01"
#: ``E2E_DataIDMode``'s values, in the order of AUTOSAR's constants (0..3).
DATA_ID_MODE_NAMES = {m: f"E2E_P01_DATAID_{m.name}" for m in DataIdMode}


@dataclass(frozen=True, slots=True)
class E2EParams:
    """One frame's E2E configuration, as its DBC attributes state it."""

    profile: str
    data_id: int
    data_id_mode: DataIdMode
    crc_offset_bits: int
    counter_offset_bits: int
    data_length_bits: int
    counter_max: int
    max_delta_counter_init: int


def _value(msg: Any, name: str, where: str) -> int | str:
    """An explicit message attribute: an ENUM by its name, an INT as int, a STRING as str."""
    attr = (msg.dbc.attributes if msg.dbc is not None else {}).get(name)
    if attr is None:
        raise ConfigError(f"{where}: E2E attribute {name} missing (BA_ {name!r} BO_ ...)")
    definition = attr.definition
    value = attr.value
    if definition.type_name == "ENUM":
        choices = list(definition.choices or ())
        if isinstance(value, int):
            if not 0 <= value < len(choices):
                raise ConfigError(f"{where}: {name} = {value} is not one of {choices}")
            return str(choices[value])
        return str(value)
    if definition.type_name in ("INT", "HEX") and isinstance(value, int):
        return value
    if definition.type_name == "STRING":
        return str(value)
    raise ConfigError(f"{where}: {name} = {value!r} is neither an integer nor a name")


def _int(msg: Any, name: str, where: str) -> int:
    value = _value(msg, name, where)
    if not isinstance(value, int):
        raise ConfigError(f"{where}: {name} = {value!r} must be an INT attribute")
    return value


def read_e2e(msg: Any, where: str) -> E2EParams:
    """The E2E attributes of cantools message ``msg`` (``where`` names it in errors)."""
    mode_name = str(_value(msg, ATTR_DATA_ID_MODE, where))
    modes = {v: k for k, v in DATA_ID_MODE_NAMES.items()}
    if mode_name not in modes:
        raise ConfigError(
            f"{where}: {ATTR_DATA_ID_MODE} {mode_name!r} is not one of {sorted(modes)}"
        )
    data_id = _int(msg, ATTR_DATA_ID, where)
    if not 0 <= data_id <= 0xFFFF:
        raise ConfigError(f"{where}: {ATTR_DATA_ID} {data_id} outside 0..65535")
    return E2EParams(
        profile=str(_value(msg, ATTR_PROFILE, where)),
        data_id=data_id,
        data_id_mode=modes[mode_name],
        crc_offset_bits=_int(msg, ATTR_CRC_OFFSET, where),
        counter_offset_bits=_int(msg, ATTR_COUNTER_OFFSET, where),
        data_length_bits=_int(msg, ATTR_DATA_LENGTH, where),
        counter_max=_int(msg, ATTR_COUNTER_MAX, where),
        max_delta_counter_init=_int(msg, ATTR_MAX_DELTA, where),
    )


def check_p01(p: E2EParams, msg: Any, crc_signal: str, counter_signal: str, where: str) -> None:
    """Refuse (ConfigError) attributes other than Profile 1 variant 1A on this frame.

    The CRC and counter signals must sit where the offsets say, and the counter
    signal's declared maximum must be the profile's 14.
    """
    want: list[tuple[str, object, object]] = [
        (ATTR_PROFILE, p.profile, PROFILE_01),
        (
            ATTR_DATA_ID_MODE,
            DATA_ID_MODE_NAMES[p.data_id_mode],
            DATA_ID_MODE_NAMES[DataIdMode.BOTH],
        ),
        (ATTR_CRC_OFFSET, p.crc_offset_bits, CRC_OFFSET_BITS),
        (ATTR_COUNTER_OFFSET, p.counter_offset_bits, COUNTER_OFFSET_BITS),
        (ATTR_DATA_LENGTH, p.data_length_bits, 8 * msg.length),
        (ATTR_COUNTER_MAX, p.counter_max, COUNTER_MAX),
    ]
    for name, have, expected in want:
        if have != expected:
            raise ConfigError(
                f"{where}: {name} is {have!r}; the codec implements only AUTOSAR E2E "
                f"Profile 1 variant 1A ({name} {expected!r})"
            )
    if not 1 <= p.max_delta_counter_init <= COUNTER_MAX:
        raise ConfigError(
            f"{where}: {ATTR_MAX_DELTA} {p.max_delta_counter_init} outside 1..{COUNTER_MAX}"
        )
    signals = {s.name: s for s in msg.signals}
    for sig, offset, length in (
        (crc_signal, p.crc_offset_bits, 8),
        (counter_signal, p.counter_offset_bits, 4),
    ):
        s = signals.get(sig)
        if s is None or s.start != offset or s.length != length:
            raise ConfigError(f"{where}: needs {sig} at bits {offset}|{length}, as its E2E says")
    counter = signals[counter_signal]
    if counter.maximum != p.counter_max:
        raise ConfigError(
            f"{where}: {counter_signal} declares maximum {counter.maximum}, "
            f"its {ATTR_COUNTER_MAX} is {p.counter_max}"
        )


def check_unique_data_ids(params: Iterable[tuple[str, E2EParams]], where: str) -> None:
    """Refuse two frames sharing a data ID (it would let one pass for the other)."""
    seen: dict[int, str] = {}
    for name, p in params:
        other = seen.setdefault(p.data_id, name)
        if other != name:
            raise ConfigError(
                f"{where}: frames {other} and {name} share {ATTR_DATA_ID} 0x{p.data_id:04X}"
            )
