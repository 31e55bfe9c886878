"""Configuration values that must agree across keys and files: each refusal is a
ConfigError that names both keys (and their files), before anything runs."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import pytest
import tomli_w

from hil.config.dbc import check_scenario
from hil.config.schema import check_setup, load_rig, load_scenario
from hil.errors import ConfigError
from hil.protocol.codec import Codec
from hil.resources import RIG_FILE, SCENARIO_DIR

CODEC = Codec()


def toml(path: Path) -> dict[str, Any]:
    with path.open("rb") as fh:
        return tomllib.load(fh)


def write(tmp_path: Path, name: str, doc: dict[str, Any]) -> Path:
    p = tmp_path / name
    p.write_text(tomli_w.dumps(doc))
    return p


def rig_with(tmp_path: Path, **sections: dict[str, Any]) -> Path:
    doc = toml(RIG_FILE)
    for section, values in sections.items():
        doc.setdefault(section, {}).update(values)
    return write(tmp_path, "rig.toml", doc)


def scenario_with(tmp_path: Path, **top: Any) -> Path:
    doc = toml(SCENARIO_DIR / "paper-set2.toml")
    for key, value in top.items():
        if isinstance(value, dict):
            doc.setdefault(key, {}).update(value)
        else:
            doc[key] = value
    return write(tmp_path, "sc.toml", doc)


def refused(exc: pytest.ExceptionInfo[ConfigError], *parts: str) -> None:
    msg = str(exc.value)
    for part in parts:
        assert part in msg, msg


def test_the_shipped_files_agree() -> None:
    rig = load_rig()
    for p in sorted(SCENARIO_DIR.glob("*.toml")):
        sc = load_scenario(str(p))
        check_setup(rig, sc, rig_where="rig.toml", scenario_where=p.name)
        check_scenario(sc, CODEC, p.name, rig, "rig.toml")


def test_controller_stale_timeout_below_the_plant_watchdog(tmp_path: Path) -> None:
    p = rig_with(
        tmp_path, controller={"stale_timeout_s": 1.0}, emulator={"watchdog_timeout_s": 1.0}
    )
    with pytest.raises(ConfigError) as exc:
        load_rig(p)
    refused(exc, str(p), "key 'controller.stale_timeout_s'", "key 'emulator.watchdog_timeout_s'")


def test_reset_margin_below_the_interlock(tmp_path: Path) -> None:
    p = rig_with(tmp_path, emulator={"interlock_dT_K": 100.0, "interlock_reset_margin_K": 150.0})
    with pytest.raises(ConfigError) as exc:
        load_rig(p)
    refused(exc, "key 'emulator.interlock_reset_margin_K'", "key 'emulator.interlock_dT_K'")


def test_command_limit_inside_the_dbc_range(tmp_path: Path) -> None:
    sc = load_scenario(str(scenario_with(tmp_path, design={"command_limit_W": 5.0e6})))
    with pytest.raises(ConfigError) as exc:
        check_scenario(sc, CODEC, "sc.toml")
    refused(exc, "sc.toml: key 'design.command_limit_W'", "HeatCmd.Tf1_cmd", "4e+06")


def test_heat_rating_inside_the_dbc_range(tmp_path: Path) -> None:
    rig = load_rig(rig_with(tmp_path, emulator={"heat_max_W": [5.0e6, 500000.0]}))
    with pytest.raises(ConfigError) as exc:
        check_scenario(load_scenario("paper-set2"), CODEC, "sc.toml", rig, "rig.toml")
    refused(exc, "rig.toml: key 'emulator.heat_max_W'", "PlantStatus.Tf1_act")


def test_interlock_above_the_envelope_and_the_references(tmp_path: Path) -> None:
    rig = load_rig()  # interlock 1200 K
    sc = load_scenario(str(scenario_with(tmp_path, envelope={"dT2": [500.0, 1250.0]})))
    with pytest.raises(ConfigError) as exc:
        check_setup(rig, sc, rig_where="rig.toml", scenario_where="sc.toml")
    refused(exc, "sc.toml: key 'envelope.dT2'", "rig.toml: key 'emulator.interlock_dT_K'")
    refs = [{"channel": 1, "t": 10.0, "value": 1300.0}]
    sc = load_scenario(str(scenario_with(tmp_path, references=refs)))
    with pytest.raises(ConfigError) as exc:
        check_setup(rig, sc, rig_where="rig.toml", scenario_where="sc.toml")
    refused(exc, "key 'references.0.value'", "key 'emulator.interlock_dT_K'")


def test_initial_state_physically_possible(tmp_path: Path) -> None:
    rig = load_rig()
    sc = load_scenario(str(scenario_with(tmp_path, initial={"dT1": -300.0})))
    with pytest.raises(ConfigError) as exc:
        check_setup(rig, sc, rig_where="rig.toml", scenario_where="sc.toml")
    refused(exc, "key 'initial.dT1'", "key 'plant.kiln.Tamb_C'", "0 K")
    sc = load_scenario(str(scenario_with(tmp_path, initial={"dT2": 1250.0})))
    with pytest.raises(ConfigError) as exc:
        check_setup(rig, sc, rig_where="rig.toml", scenario_where="sc.toml")
    refused(exc, "key 'initial.dT2'", "key 'emulator.interlock_dT_K'", "latched")
    # below 0 K is impossible; -100 K above ambient is possible but not readable
    sc = load_scenario(str(scenario_with(tmp_path, initial={"dT1": -150.0})))
    with pytest.raises(ConfigError) as exc:
        check_scenario(sc, CODEC, "sc.toml")
    refused(exc, "key 'initial.dT1'", "PlantTemps.dT1")


def test_e2e_section_is_checked(tmp_path: Path) -> None:
    p = rig_with(tmp_path, e2e={"window_size": 3, "min_ok_state_invalid": 4})
    with pytest.raises(ConfigError) as exc:
        load_rig(p)
    refused(exc, str(p), "min_ok_state_invalid")
