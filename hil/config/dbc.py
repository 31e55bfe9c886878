"""The rig's CAN database, loaded once and checked (the codec at the DBC boundary), and
the configuration's values that must fit its ranges."""

from __future__ import annotations

from pathlib import Path

from hil.config.schema import Rig, Scenario, dbc_path
from hil.errors import ConfigError
from hil.protocol.codec import Codec
from hil.resources import RIG_FILE


def load_codec(rig: Rig, rig_file: Path | None = None) -> Codec:
    """The codec for the rig's DBC; a problem names the rig file and key ``bus.dbc``."""
    try:
        return Codec(dbc_path(rig))
    except ConfigError as exc:
        where = rig_file or RIG_FILE
        raise ConfigError(f"{where}: key 'bus.dbc': {exc}") from None


def _range(codec: Codec, frame: str, signal: str) -> tuple[float, float]:
    info = next(s for s in codec.frame(frame).signals if s.name == signal)
    inf = float("inf")
    return (
        -inf if info.minimum is None else float(info.minimum),
        inf if info.maximum is None else float(info.maximum),
    )


def check_scenario(
    sc: Scenario,
    codec: Codec,
    where: str,
    rig: Rig | None = None,
    rig_where: str | None = None,
) -> None:
    """The values that travel on the bus must fit the DBC's ranges; a ConfigError names
    the key and the DBC's signal.

    - the controller clamps its commands to ``design.command_limit_W``: a limit beyond
      HeatCmd's range would make a saturated command unencodable (the controller
      would die at its first saturated cycle);
    - the initial temperatures must be readable (PlantTemps' range);
    - with ``rig``: the heat sources' rating (``emulator.heat_min_W``/``heat_max_W``)
      must fit the delivered heat's range (PlantStatus), or the plant would report
      another heat than it delivers."""
    dbc = codec.dbc_path
    for signal in ("Tf1_cmd", "Tf2_cmd"):
        lo, hi = _range(codec, "HeatCmd", signal)
        limit = sc.design.command_limit_W
        if limit > hi or -limit < lo:
            raise ConfigError(
                f"{where}: key 'design.command_limit_W': {limit:g} W is outside "
                f"the DBC's range of HeatCmd.{signal} [{lo:g}, {hi:g}] W ({dbc})"
            )
    for ch in ("dT1", "dT2"):
        lo, hi = _range(codec, "PlantTemps", ch)
        v = getattr(sc.initial, ch)
        if not lo <= v <= hi:
            raise ConfigError(
                f"{where}: key 'initial.{ch}': {v:g} K is outside the DBC's range of "
                f"PlantTemps.{ch} [{lo:g}, {hi:g}] K ({dbc}): the sensors could not read it"
            )
    if rig is None:
        return
    em = rig.emulator
    for i, signal in enumerate(("Tf1_act", "Tf2_act")):
        lo, hi = _range(codec, "PlantStatus", signal)
        for key, v in (("heat_min_W", em.heat_min_W[i]), ("heat_max_W", em.heat_max_W[i])):
            if not lo <= v <= hi:
                raise ConfigError(
                    f"{rig_where or RIG_FILE}: key 'emulator.{key}' ({v:g} W) is outside "
                    f"the DBC's range of PlantStatus.{signal} [{lo:g}, {hi:g}] W ({dbc})"
                )
