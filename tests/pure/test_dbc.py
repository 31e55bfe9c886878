"""The DBC itself: loads strictly with cantools and with canmatrix, and both agree; its
E2E attributes say AUTOSAR E2E Profile 1 and match the codec's plans; its CANoe
interaction-layer attributes (DBName, GenMsgSendType, GenSigSendType, GenSigStartValue)
are there and sensible."""

from __future__ import annotations

import math
from pathlib import Path

import canmatrix.formats
import cantools
import pytest

from hil.errors import ConfigError
from hil.protocol.codec import Codec
from hil.protocol.e2e import e2e_crc
from hil.protocol.enums import CtrlState, Override, PlantCommandCode, PlantMode
from hil.resources import DBC_PATH

CYCLES_MS = {
    "PlantTemps": 10,
    "PlantStatus": 100,
    "PlantClock": 100,
    "HeatCmd": 10,
    "PlantSession": 100,
    "CtrlStatus": 100,
    "CtrlGains": 100,
    "CtrlSliding": 100,
    "SetPoints": 100,
    "PlantCommand": None,
    "SetPointsAuth": None,
    "PlantCommandAuth": None,
}
IDS = {
    "PlantTemps": 0x100,
    "PlantStatus": 0x101,
    "PlantClock": 0x102,
    "PlantSession": 0x103,
    "HeatCmd": 0x110,
    "CtrlStatus": 0x111,
    "CtrlGains": 0x112,
    "CtrlSliding": 0x113,
    "SetPoints": 0x200,
    "PlantCommand": 0x201,
    "SetPointsAuth": 0x202,
    "PlantCommandAuth": 0x203,
}
SENDERS = {
    "PlantTemps": "PLANT",
    "PlantStatus": "PLANT",
    "PlantClock": "PLANT",
    "PlantSession": "PLANT",
    "HeatCmd": "CONTROLLER",
    "CtrlStatus": "CONTROLLER",
    "CtrlGains": "CONTROLLER",
    "CtrlSliding": "CONTROLLER",
    "SetPoints": "OPERATOR",
    "PlantCommand": "OPERATOR",
    "SetPointsAuth": "OPERATOR",
    "PlantCommandAuth": "OPERATOR",
}
NIBBLE_FIELDS = {
    "PlantTemps": "SensorStatus",
    "PlantStatus": "PlantMode",
    "PlantClock": "ClockFlags",
    "PlantSession": "SessionFlags",
    "HeatCmd": "CtrlState",
    "CtrlStatus": "State",
    "SetPoints": "Override",
}
ENUMS = {"SensorStatus", "PlantMode", "CtrlState", "State", "FaultCode", "Override", "Command"}


@pytest.fixture(scope="module")
def db() -> cantools.database.can.Database:
    return cantools.database.load_file(DBC_PATH, strict=True)


@pytest.fixture(scope="module")
def cm() -> canmatrix.CanMatrix:
    return canmatrix.formats.loadp_flat(str(DBC_PATH))


def test_frames_ids_senders_and_cycles(db: cantools.database.can.Database) -> None:
    assert {m.name: m.frame_id for m in db.messages} == IDS
    assert {n.name for n in db.nodes} == {"PLANT", "CONTROLLER", "OPERATOR"}
    for m in db.messages:
        assert m.length == 8 and not m.is_extended_frame and not m.is_fd
        assert m.senders == [SENDERS[m.name]]
        assert m.cycle_time == CYCLES_MS[m.name], m.name
        event = m.name in ("PlantCommand", "SetPointsAuth", "PlantCommandAuth")
        assert m.send_type == ("NoMsgSendType" if event else "Cyclic")
        assert m.comment, m.name


def test_every_frame_carries_e2e_and_nibble_fields(db: cantools.database.can.Database) -> None:
    for m in db.messages:
        crc = m.get_signal_by_name(f"{m.name}_CRC")
        ctr = m.get_signal_by_name(f"{m.name}_Counter")
        assert (crc.start, crc.length, ctr.start, ctr.length) == (0, 8, 8, 4)
        assert (ctr.minimum, ctr.maximum) == (0, 14)  # 15 is invalid (Profile 1)
        for s in m.signals:
            assert s.byte_order == "little_endian"
            assert s.comment, f"{m.name}.{s.name} has no comment"
        if m.name in NIBBLE_FIELDS:
            s = m.get_signal_by_name(NIBBLE_FIELDS[m.name])
            assert (s.start, s.length) == (12, 4)


def test_value_tables(db: cantools.database.can.Database) -> None:
    for m in db.messages:
        for s in m.signals:
            if s.name in ENUMS:
                assert s.choices, s.name
                assert (s.minimum, s.maximum) == (0, max(s.choices))
    status = db.get_message_by_name("CtrlStatus").get_signal_by_name("FaultCode")
    assert str(status.choices[7]) == "command_saturated"
    mode = db.get_message_by_name("PlantStatus").get_signal_by_name("PlantMode")
    assert [str(mode.choices[i]) for i in range(5)] == [
        "holding",
        "running",
        "watchdog_tripped",
        "interlock",
        "fault",
    ]


def test_declared_ranges_fit_the_raw_range(db: cantools.database.can.Database) -> None:
    for m in db.messages:
        for s in m.signals:
            lo_raw = -(1 << (s.length - 1)) if s.is_signed else 0
            hi_raw = (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1
            scale, offset = s.scale, s.offset
            assert s.minimum >= lo_raw * scale + offset - 1e-9, s.name
            assert s.maximum <= hi_raw * scale + offset + 1e-9, s.name


def test_specific_scalings(db: cantools.database.can.Database) -> None:
    dt1 = db.get_message_by_name("PlantTemps").get_signal_by_name("dT1")
    assert (dt1.start, dt1.length, dt1.scale, dt1.offset, dt1.unit) == (16, 22, 0.001, -100, "K")
    assert math.isclose((2**22 - 1) * dt1.scale + dt1.offset, 4094.303)
    tf = db.get_message_by_name("HeatCmd").get_signal_by_name("Tf1_cmd")
    assert (tf.length, tf.is_signed, tf.scale, tf.minimum, tf.maximum, tf.unit) == (
        24,
        True,
        0.5,
        -4000000,
        4000000,
        "W",
    )


def test_canmatrix_agrees_with_cantools(
    db: cantools.database.can.Database, cm: canmatrix.CanMatrix
) -> None:
    frames = {f.name: f for f in cm.frames}
    assert set(frames) == {m.name for m in db.messages}
    for m in db.messages:
        f = frames[m.name]
        assert f.arbitration_id.id == m.frame_id
        assert not f.arbitration_id.extended
        assert f.size == m.length
        assert {s.name for s in f.signals} == {s.name for s in m.signals}
        for s in m.signals:
            c = f.signal_by_name(s.name)
            assert c.is_little_endian
            assert c.start_bit == s.start, s.name
            assert c.size == s.length, s.name
            assert c.is_signed == s.is_signed, s.name
            assert float(c.factor) == s.scale, s.name
            assert float(c.offset) == s.offset, s.name
            assert float(c.min) == s.minimum and float(c.max) == s.maximum, s.name
            assert (c.unit or "") == (s.unit or ""), s.name
        cycle = int(f.attributes.get("GenMsgCycleTime", 0)) or None
        assert cycle == m.cycle_time


# --------------------------------------------------------------------------- E2E attributes

#: What every protected message states, as a CANoe/AUTOSAR E2E configuration reads it.
P01 = {
    "E2E_Profile": "PROFILE_01",
    "E2E_DataIDMode": "E2E_P01_DATAID_BOTH",
    "E2E_CRCOffset": 0,
    "E2E_CounterOffset": 8,
    "E2E_DataLength": 64,
    "E2E_CounterMax": 14,
    "E2E_MaxDeltaCounterInit": 2,
}


def attribute(m: cantools.database.can.Message, name: str) -> object:
    """An explicit message attribute as cantools loads it; an ENUM by its name."""
    a = m.dbc.attributes[name]
    if a.definition.type_name == "ENUM":
        return a.definition.choices[a.value]
    return a.value


def test_every_message_states_its_e2e_profile_1_parameters(
    db: cantools.database.can.Database,
) -> None:
    for m in db.messages:
        assert {k: attribute(m, k) for k in P01} == P01, m.name
        assert attribute(m, "E2E_DataID") == IDS[m.name], m.name
        # The comments say the same data ID as the attribute.
        assert f"E2E_DataID 0x{IDS[m.name]:04X}" in m.get_signal_by_name(f"{m.name}_CRC").comment
    # AUTOSAR's enumerators in AUTOSAR's order (E2E_P01_DATAID_BOTH = 0 ... NIBBLE = 3).
    mode = db.dbc.attribute_definitions["E2E_DataIDMode"]
    assert mode.choices == [f"E2E_P01_DATAID_{n}" for n in ("BOTH", "ALT", "LOW", "NIBBLE")]
    assert "start value 0x00, no final XOR" in db.buses[0].comment


def test_the_codecs_plans_are_what_the_attributes_say(db: cantools.database.can.Database) -> None:
    codec = Codec()
    for m in db.messages:
        p = codec.e2e(m.name)
        assert p.data_id == attribute(m, "E2E_DataID") == codec.encoder(m.name).data_id
        assert (p.crc_offset_bits, p.counter_offset_bits, p.data_length_bits) == (0, 8, 64)
        assert p.counter_max == 14 and p.max_delta_counter_init == 2
        assert p.data_id_mode.name == "BOTH"


def _edited(tmp_path: Path, old: str, new: str) -> Path:
    text = DBC_PATH.read_text()
    assert old in text, old
    path = tmp_path / "edited.dbc"
    path.write_text(text.replace(old, new))
    return path


def test_the_codec_takes_the_data_id_from_the_attribute_not_the_can_id(tmp_path: Path) -> None:
    path = _edited(tmp_path, 'BA_ "E2E_DataID" BO_ 272 272;', 'BA_ "E2E_DataID" BO_ 272 4660;')
    codec = Codec(path)
    assert codec.e2e("HeatCmd").data_id == 0x1234
    data = codec.encoder("HeatCmd").encode(CtrlState=1, Tf1_cmd=0.0, Tf2_cmd=0.0).data
    assert data[0] == e2e_crc(0x1234, bytes(data)) != e2e_crc(0x110, bytes(data))


@pytest.mark.parametrize(
    ("old", "new", "what"),
    [
        ('BA_ "E2E_Profile" BO_ 272 1;', 'BA_ "E2E_Profile" BO_ 272 0;', "E2E_Profile is 'None'"),
        (
            'BA_ "E2E_DataIDMode" BO_ 256 0;',
            'BA_ "E2E_DataIDMode" BO_ 256 3;',
            "E2E_DataIDMode is 'E2E_P01_DATAID_NIBBLE'",
        ),
        (
            'BA_ "E2E_CRCOffset" BO_ 257 0;',
            'BA_ "E2E_CRCOffset" BO_ 257 56;',
            "E2E_CRCOffset is 56",
        ),
        (
            'BA_ "E2E_CounterOffset" BO_ 258 8;',
            'BA_ "E2E_CounterOffset" BO_ 258 12;',
            "E2E_CounterOffset is 12",
        ),
        (
            'BA_ "E2E_DataLength" BO_ 259 64;',
            'BA_ "E2E_DataLength" BO_ 259 56;',
            "DataLength is 56",
        ),
        (
            'BA_ "E2E_CounterMax" BO_ 273 14;',
            'BA_ "E2E_CounterMax" BO_ 273 13;',
            "CounterMax is 13",
        ),
        ('BA_ "E2E_DataID" BO_ 274 274;', 'BA_ "E2E_DataID" BO_ 274 273;', "share E2E_DataID"),
        ('BA_ "E2E_DataID" BO_ 275 275;\n', "", "E2E attribute E2E_DataID missing"),
    ],
)
def test_attributes_other_than_p01_variant_1a_are_a_config_error(
    tmp_path: Path, old: str, new: str, what: str
) -> None:
    path = _edited(tmp_path, old, new)
    with pytest.raises(ConfigError) as info:
        Codec(path)
    assert str(path) in str(info.value) and what in str(info.value)


# --------------------------------------------------------------------------- CANoe IL attributes


def test_canoe_interaction_layer_attributes(db: cantools.database.can.Database) -> None:
    assert [b.name for b in db.buses] == ["kiln_hil"]  # DBName
    assert db.dbc.attributes["BusType"].value == "CAN"
    sig_send = db.dbc.attribute_definitions["GenSigSendType"].choices
    for m in db.messages:
        assert attribute(m, "GenMsgILSupport") == "Yes"
        for s in m.signals:
            assert s.raw_initial is not None, f"{m.name}.{s.name} has no GenSigStartValue"
    # SetPoints: cyclic and on change; PlantCommand: sent when its command is written.
    sp = db.get_message_by_name("SetPoints")
    for name in ("Override", "dT1_ref", "dT2_ref"):
        assert sig_send[_sig_attr(sp, name, "GenSigSendType")] == "OnChange"
    pc = db.get_message_by_name("PlantCommand")
    assert sig_send[_sig_attr(pc, "Command", "GenSigSendType")] == "OnWrite"
    assert pc.cycle_time in (None, 0)


def _sig_attr(m: cantools.database.can.Message, signal: str, name: str) -> int:
    return int(m.get_signal_by_name(signal).dbc.attributes[name].value)


def test_start_values_decode_to_the_rigs_quiet_state(db: cantools.database.can.Database) -> None:
    def start(frame: str, signal: str) -> object:
        return db.get_message_by_name(frame).get_signal_by_name(signal).initial

    # No heat, waiting / holding, 0 K above ambient, scenario references, no command.
    for frame, signal in (
        ("HeatCmd", "Tf1_cmd"),
        ("HeatCmd", "Tf2_cmd"),
        ("PlantStatus", "Tf1_act"),
    ):
        assert start(frame, signal) == 0
    assert str(start("HeatCmd", "CtrlState")) == CtrlState.WAITING.name.lower()
    assert str(start("CtrlStatus", "State")) == CtrlState.WAITING.name.lower()
    assert str(start("PlantStatus", "PlantMode")) == PlantMode.HOLDING.name.lower()
    assert str(start("SetPoints", "Override")) == Override.FOLLOW_SCENARIO.name.lower()
    assert str(start("PlantCommand", "Command")) == PlantCommandCode.NONE.name.lower()
    for frame, signal in (("PlantTemps", "dT1"), ("PlantTemps", "dT2"), ("SetPoints", "dT1_ref")):
        s = db.get_message_by_name(frame).get_signal_by_name(signal)
        assert s.raw_initial == 100_000 and s.initial == 0  # offset -100 K, 1 mK
    # Every start value lies within the signal's declared range (a value-table name
    # counts as its raw value).
    for m in db.messages:
        for s in m.signals:
            raw = s.raw_initial
            phys = raw * s.scale + s.offset
            assert s.minimum <= phys <= s.maximum, f"{m.name}.{s.name}"


def test_a_string_e2e_profile_attribute_is_read_too(tmp_path: Path) -> None:
    # Some tools define E2E_Profile as STRING rather than ENUM: same meaning.
    text = DBC_PATH.read_text()
    text = text.replace(
        'BA_DEF_ BO_  "E2E_Profile" ENUM  "None","PROFILE_01";',
        'BA_DEF_ BO_  "E2E_Profile" STRING ;',
    ).replace('BA_DEF_DEF_  "E2E_Profile" "None";', 'BA_DEF_DEF_  "E2E_Profile" "";')
    for fid in IDS.values():
        text = text.replace(
            f'BA_ "E2E_Profile" BO_ {fid} 1;', f'BA_ "E2E_Profile" BO_ {fid} "PROFILE_01";'
        )
    path = tmp_path / "string.dbc"
    path.write_text(text)
    assert Codec(path).e2e("HeatCmd").profile == "PROFILE_01"
    path.write_text(text.replace('BO_ 272 "PROFILE_01"', 'BO_ 272 "PROFILE_11"'))
    with pytest.raises(ConfigError, match="E2E_Profile is 'PROFILE_11'"):
        Codec(path)
