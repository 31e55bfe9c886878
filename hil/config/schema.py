"""One configuration schema, validated on load: the rig file and the scenario files.

Two kinds of TOML file:

- the **rig** file (``config/rig.toml``, ``--config``): bus, telemetry and the
  daemons' timing and fail-safe settings;
- a **scenario** (``config/scenarios/NAME.toml``, ``--scenario``): the plant as
  it really is, the design under test, initial state, references, duration.

Unknown keys are rejected (a typo is an error, not a silent default) and every
error names the file and the dotted key.  Nothing is read from the home
directory or the environment here; python-can's own configuration sources are
consulted only for bus values the rig file leaves out (see :mod:`hil.runtime.bus`).
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from hil.config.fmu import FmuMap, fmu_path
from hil.config.security import SecuritySection
from hil.errors import ConfigError
from hil.faults.spec import KINDS as FAULT_KINDS
from hil.faults.spec import FaultSpec
from hil.protocol.e2e_sm import P01Config, SMConfig
from hil.resources import CONFIG_DIR, RIG_FILE, SCENARIO_DIR, shipped_path

Pos = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Pair = tuple[Pos, Pos]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=False)


# ----------------------------------------------------------------------------- scenario


class KilnGeometry(_Strict):
    """Table 1 of the paper; the defaults are the paper's values."""

    V1: Pos = 8.0
    V2: Pos = 15.6
    S1: Pos = 16.0
    S2: Pos = 25.0
    S12: NonNeg = 4.0
    Tamb_C: Annotated[float, Field(gt=-273.15, lt=200)] = 15.0
    d0: Pos = 1.225
    Rw: Pos = 0.2


class PlantSection(_Strict):
    """The true plant the emulator integrates (the controller never sees c_real)."""

    c_real: Pos = 1005.0
    tau_a: Pair = (5.0, 5.0)
    p_min: tuple[Finite | None, Finite | None] = (None, None)
    p_max: tuple[Pos | None, Pos | None] = (None, None)
    transport_delay_s: NonNeg = 0.0
    kiln: KilnGeometry = KilnGeometry()
    # A plant FMU instead of the built-in model (path relative to the scenario file),
    # its variables per DBC signal and start values for it (hil.config.fmu).
    fmu: Annotated[str, Field(min_length=1)] | None = None
    fmu_map: FmuMap = FmuMap()
    fmu_start: dict[str, Finite] = {}

    @model_validator(mode="after")
    def _limits(self) -> PlantSection:
        for i, (lo, hi) in enumerate(zip(self.p_min, self.p_max, strict=True)):
            if lo is not None and hi is not None and not lo < hi:
                raise ValueError(f"p_min[{i}] = {lo} must be below p_max[{i}] = {hi}")
        if self.fmu is None and (self.fmu_start or self.fmu_map != FmuMap()):
            raise ValueError("fmu_map and fmu_start need fmu (the plant FMU's path)")
        return self


class RampLaw(_Strict):
    """A saturating ramp of |e| on channel ``on``: ``lo`` below e_lo, ``hi`` above e_hi."""

    lo: Finite
    hi: Finite
    e_lo: NonNeg = 0.0
    e_hi: Pos = 1.0
    on: Literal["e1", "e2"] = "e2"

    @model_validator(mode="after")
    def _order(self) -> RampLaw:
        if not self.e_hi > self.e_lo:
            raise ValueError(f"e_hi = {self.e_hi} must exceed e_lo = {self.e_lo}")
        return self


class ConeSection(_Strict):
    sigma: RampLaw = RampLaw(lo=1.0, hi=1.0)
    eps: RampLaw = RampLaw(lo=0.0, hi=0.0)

    @model_validator(mode="after")
    def _ranges(self) -> ConeSection:
        if min(self.sigma.lo, self.sigma.hi) < 1.0:
            raise ValueError("sigma must stay >= 1 (eq. 38): check sigma.lo and sigma.hi")
        if min(self.eps.lo, self.eps.hi) < 0.0 or max(self.eps.lo, self.eps.hi) > 1.0:
            raise ValueError("eps must stay in [0, 1] (eq. 37): check eps.lo and eps.hi")
        return self


class DesignSection(_Strict):
    """The SMC design under test: uncertainty range, η, φ, rate and tuning."""

    cmin: Pos
    cmax: Pos
    eta: Pair
    phi: Pair
    rate_hz: Annotated[float, Field(gt=0, le=10000)]
    tuning: Literal["conventional", "cone"] = "conventional"
    cone: ConeSection = ConeSection()
    command_limit_W: Pos = 4.0e6  # what the controller may send (the DBC's range)
    # The majorant D: "eq29" is the paper's D = E·|B̂⁻¹|; "structured" is the exact
    # diagonal D = rel·I, valid when c is the only uncertainty (beyond the paper).
    bound: Literal["eq29", "structured"] = "eq29"

    @model_validator(mode="after")
    def _range(self) -> DesignSection:
        if not self.cmin < self.cmax:
            raise ValueError(f"cmin = {self.cmin} must be below cmax = {self.cmax}")
        return self


class Initial(_Strict):
    dT1: Finite
    dT2: Finite


class Reference(_Strict):
    """At time ``t`` (s, from the first controlled cycle) channel ``channel`` moves to
    ``value`` (K): a step, or a ramp over ``ramp_s`` seconds."""

    channel: Literal[1, 2]
    t: NonNeg
    value: Finite
    ramp_s: NonNeg = 0.0


class Envelope(_Strict):
    """The temperature region the design must be feasible over (``hil analyze``)."""

    dT1: tuple[Finite, Finite]
    dT2: tuple[Finite, Finite]
    points: Annotated[int, Field(ge=2, le=200)] = 21


class Scenario(_Strict):
    name: str
    description: str = ""
    duration_s: Pos
    initial: Initial
    references: list[Reference] = []
    plant: PlantSection = PlantSection()
    design: DesignSection
    envelope: Envelope | None = None
    delay_samples: Annotated[int, Field(ge=0, le=100)] = 0  # offline model of bus delay
    faults: list[FaultSpec] = []  # injected on the rig (hil.faults); ignored offline


# ----------------------------------------------------------------------------- rig


class RigSection(_Strict):
    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")] = "kiln"


#: Bus options the rig sets itself, per process, or that name python-can's own machinery.
_BUS_RESERVED = {
    "can_filters": "set by the rig per process (each daemon receives its own frames)",
    "ignore_config": "the rig merges python-can's configuration itself",
    "config_context": "the rig reads python-can's [default] section",
    "context": "the rig reads python-can's [default] section",
    "bustype": "python-can's old name: use interface",
}


class BusSection(BaseModel):
    """python-can's settings for the rig's bus.

    ``interface``, ``channel``, ``bitrate``, ``fd``, ``data_bitrate`` and
    ``receive_own_messages`` are typed here; one left out (None) comes from python-can's
    own sources (``can.rc``, ``CAN_*`` variables, ``can.conf`` files), as for any
    python-can tool.  Every other key is a backend option, passed to ``can.Bus`` as it
    is.  The interface's name and the options are checked against python-can when the
    bus is opened (:mod:`hil.runtime.canconfig`; this layer does not import python-can).
    """

    model_config = ConfigDict(extra="allow", frozen=True, strict=False)

    interface: str | None = None
    channel: str | None = None
    bitrate: Annotated[int, Field(gt=0)] | None = None  # nominal (arbitration) bit/s
    fd: bool | None = None  # open the interface in CAN FD mode (the DBC may stay classic)
    data_bitrate: Annotated[int, Field(gt=0)] | None = None  # CAN FD data phase, bit/s
    receive_own_messages: bool | None = None
    dbc: str = "dbc/kiln_hil.dbc"  # dbc/... is shipped (hil.resources); else a path

    @model_validator(mode="after")
    def _options(self) -> BusSection:
        if self.data_bitrate is not None and self.fd is False:
            raise ValueError("data_bitrate is the CAN FD data phase: it needs fd = true")
        for key in self.model_extra or {}:
            if key in _BUS_RESERVED:
                raise ValueError(f"option {key!r} cannot be set here: {_BUS_RESERVED[key]}")
            if not key.isidentifier():
                raise ValueError(f"option {key!r} is not a python-can option name")
        return self

    def options(self) -> dict[str, Any]:
        """What the file gives for ``can.Bus``: every key set, but ``dbc``."""
        given = {k: getattr(self, k) for k in type(self).model_fields if k != "dbc"}
        return {
            **{k: v for k, v in given.items() if v is not None},
            **(self.model_extra or {}),
        }


class EmulatorSection(_Strict):
    step_s: Annotated[float, Field(gt=0, le=0.1)] = 0.01
    watchdog_timeout_s: Pos = 1.0
    sensor_noise_K: NonNeg = 0.0
    sensor_quant_K: NonNeg = 0.0
    sensor_offset_K: tuple[Finite, Finite] = (0.0, 0.0)
    interlock_dT_K: Pos = 1500.0
    # an interlock reset is taken only with both kilns this far below interlock_dT_K ...
    interlock_reset_margin_K: NonNeg = 50.0
    # ... and a running controller's command at most this old (sim s)
    interlock_reset_live_s: Pos = 0.1
    heat_min_W: tuple[Finite, Finite] = (0.0, 0.0)  # the rig's heat sources: commands are
    heat_max_W: tuple[Pos, Pos] = (500_000.0, 500_000.0)  # clamped to this rating

    @model_validator(mode="after")
    def _rating(self) -> EmulatorSection:
        for i in (0, 1):
            if not self.heat_min_W[i] < self.heat_max_W[i]:
                raise ValueError(f"heat_min_W[{i}] must be below heat_max_W[{i}]")
        return self

    seed: int = 0


class RealtimeSection(_Strict):
    sched_fifo_priority: Annotated[int, Field(ge=0, le=99)] = 0  # 0 = leave the scheduler
    cpu_affinity: list[Annotated[int, Field(ge=0)]] = []
    timer_slack_ns: Annotated[int, Field(ge=0)] | None = 1
    mlockall: bool = False
    gc_freeze: bool = True


class ControllerSection(_Strict):
    stale_timeout_s: Pos = 0.5  # sim s: temperatures older than this -> SAFE, zero heat
    status_period_s: Pos = 0.1  # sim s: CtrlStatus/CtrlGains/CtrlSliding
    phase_margin_s: Annotated[float, Field(ge=0, le=0.1)] = 0.0003  # wall s after PlantTemps
    takeover_slew_W_per_s: NonNeg = 50_000.0  # bumpless takeover rate; 0 = off


class TelemetrySection(_Strict):
    enabled: bool = True
    state_rate_hz: Annotated[float, Field(gt=0, le=10000)] = 50.0  # sim: plant/controller state
    zenoh_config: str = "zenoh-peer.json5"
    queue_size: Annotated[int, Field(ge=16, le=1_000_000)] = 4096
    # wall: at start, wait this long at most for a subscriber (the recorder) to match
    subscriber_wait_s: Annotated[float, Field(ge=0, le=60, allow_inf_nan=False)] = 5.0
    # wall: the recorder writes each entity's samples at least this often (a killed
    # recorder loses up to this much); shorter makes more, smaller chunks: a larger file
    # and a recorder whose memory grows faster (the .rrd footer indexes every chunk)
    record_flush_s: Annotated[float, Field(gt=0, le=3600, allow_inf_nan=False)] = 30.0
    record_footer: bool = True


class ValiditySection(_Strict):
    """When a run's figures count (:mod:`hil.runtime.validity`): beyond these bounds the
    machine did not keep real time and the run is INVALID."""

    max_skipped_share: Annotated[float, Field(ge=0, le=1)] = 0.2  # of a daemon's cycles
    max_stale_episodes: Annotated[int, Field(ge=0)] = 0  # SAFE on stale data, not injected
    max_watchdog_trips: Annotated[int, Field(ge=0)] = 0  # besides those of faults and the end
    fault_recovery_s: NonNeg = 3.0  # sim s after a fault in which its effects are its own
    check_s: Annotated[float, Field(ge=0, le=600, allow_inf_nan=False)] = 5.0  # wall: early


class E2ESection(_Strict):
    """The daemons' E2E receive side for their peer's cyclic frames (``hil.protocol.e2e_sm``):
    the Profile 1 receiver's parameters that the DBC does not carry, the arrival-time
    check and the E2E state machine.  MaxDeltaCounterInit stays the DBC's, per frame."""

    max_no_new_or_repeated_data: Annotated[int, Field(ge=0, le=14)] = 0
    sync_counter_init: Annotated[int, Field(ge=1, le=14)] = 2
    # a frame this many of its sender's periods after the previous one is EARLY; 0 = off
    min_gap_cycles: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] = 0.1
    window_size: Annotated[int, Field(ge=1, le=64)] = 6
    min_ok_state_init: Annotated[int, Field(ge=1, le=64)] = 2
    max_error_state_init: Annotated[int, Field(ge=0, le=63)] = 1
    min_ok_state_valid: Annotated[int, Field(ge=1, le=64)] = 2
    max_error_state_valid: Annotated[int, Field(ge=0, le=63)] = 2
    min_ok_state_invalid: Annotated[int, Field(ge=1, le=64)] = 4
    max_error_state_invalid: Annotated[int, Field(ge=0, le=63)] = 1

    @model_validator(mode="after")
    def _window(self) -> E2ESection:
        for state in ("init", "valid", "invalid"):
            if getattr(self, f"min_ok_state_{state}") > self.window_size:
                raise ValueError(f"min_ok_state_{state} must not exceed window_size")
            if getattr(self, f"max_error_state_{state}") >= self.window_size:
                raise ValueError(f"max_error_state_{state} must be below window_size")
        return self

    def sm(self) -> SMConfig:
        """The state machine's configuration."""
        return SMConfig(**{f: getattr(self, f) for f in SMConfig.__dataclass_fields__})

    def p01(self, max_delta_counter_init: int) -> P01Config:
        """The Profile 1 receiver's configuration for a frame with that DBC delta."""
        return P01Config(
            max_delta_counter_init=max_delta_counter_init,
            max_no_new_or_repeated_data=self.max_no_new_or_repeated_data,
            sync_counter_init=self.sync_counter_init,
        )


class Rig(_Strict):
    rig: RigSection = RigSection()
    bus: BusSection = BusSection()
    emulator: EmulatorSection = EmulatorSection()
    controller: ControllerSection = ControllerSection()
    realtime: RealtimeSection = RealtimeSection()
    telemetry: TelemetrySection = TelemetrySection()
    security: SecuritySection = SecuritySection()
    validity: ValiditySection = ValiditySection()
    e2e: E2ESection = E2ESection()


# ----------------------------------------------------------------------------- loading


def _read_toml(path: Path) -> dict:
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None


def _format(path: Path, exc: ValidationError) -> str:
    problems = []
    for err in exc.errors():
        loc = list(err["loc"])
        if len(loc) > 2 and loc[0] == "faults" and loc[2] in FAULT_KINDS:
            del loc[2]  # the union's tag: faults.0.offset_K, not faults.0.sensor_offset...
        if err["type"] in ("union_tag_invalid", "union_tag_not_found"):
            loc.append("kind")
        key = ".".join(str(p) for p in loc) or "(top level)"
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key (a typo?)"
        elif err["type"] == "missing":
            msg = "required key missing"
        got = err.get("input")
        if err["type"] not in ("missing", "extra_forbidden") and not isinstance(got, dict):
            msg += f" (got {got!r})"
        problems.append(f"key '{key}': {msg}")
    return f"{path}: " + "; ".join(problems)


def load_scenario_file(path: Path) -> Scenario:
    try:
        sc = Scenario.model_validate(_read_toml(path))
    except ValidationError as exc:
        raise ConfigError(_format(path, exc)) from None
    if sc.plant.fmu is not None:  # relative to the scenario file, absolute from here on
        plant = sc.plant.model_copy(update={"fmu": fmu_path(sc.plant.fmu, path)})
        sc = sc.model_copy(update={"plant": plant})
    return sc


def load_rig(path: Path | None = None) -> Rig:
    """The rig configuration (the shipped ``rig.toml`` when no path is given)."""
    path = path or RIG_FILE
    try:
        rig = Rig.model_validate(_read_toml(path))
    except ValidationError as exc:
        raise ConfigError(_format(path, exc)) from None
    check_rig(rig, str(path))
    return rig


# ----------------------------------------------------------------------------- cross-checks


def check_rig(rig: Rig, where: str) -> None:
    """Values of one rig file that must agree; a ConfigError names both keys.

    The controller must go SAFE on stale temperatures before the plant's watchdog
    drops it, or a stale episode ends in a watchdog trip instead of a safe stop; a
    reset margin as large as the threshold could never be met."""
    c, em = rig.controller, rig.emulator
    if not c.stale_timeout_s < em.watchdog_timeout_s:
        raise ConfigError(
            f"{where}: key 'controller.stale_timeout_s' ({c.stale_timeout_s:g} s) must be "
            f"below key 'emulator.watchdog_timeout_s' ({em.watchdog_timeout_s:g} s): the "
            "controller goes safe on stale data before the plant's watchdog trips"
        )
    if not em.interlock_reset_margin_K < em.interlock_dT_K:
        raise ConfigError(
            f"{where}: key 'emulator.interlock_reset_margin_K' ({em.interlock_reset_margin_K:g}"
            f" K) must be below key 'emulator.interlock_dT_K' ({em.interlock_dT_K:g} K)"
        )


#: 0 K in degrees Celsius.
ABSOLUTE_ZERO_C = -273.15


def check_setup(rig: Rig, sc: Scenario, *, rig_where: str, scenario_where: str) -> None:
    """A rig and a scenario that must agree before anything runs; a ConfigError names a
    key of each (and its file).

    - the interlock lies above the scenario's envelope and its references: a design
      meant to run there would trip it;
    - the initial state is physically possible (no kiln below 0 K) and below the
      interlock (the plant would start latched)."""
    thr = rig.emulator.interlock_dT_K
    ilk = f"{rig_where}: key 'emulator.interlock_dT_K' ({thr:g} K)"
    if sc.envelope is not None:
        for ch in ("dT1", "dT2"):
            top = getattr(sc.envelope, ch)[1]
            if not top < thr:
                raise ConfigError(
                    f"{scenario_where}: key 'envelope.{ch}' reaches {top:g} K, not below {ilk}: "
                    "the design's envelope must lie below the over-temperature interlock"
                )
    for i, ref in enumerate(sc.references):
        if not ref.value < thr:
            raise ConfigError(
                f"{scenario_where}: key 'references.{i}.value' ({ref.value:g} K) is not "
                f"below {ilk}: following it would trip the interlock"
            )
    floor = ABSOLUTE_ZERO_C - sc.plant.kiln.Tamb_C
    for ch in ("dT1", "dT2"):
        v = getattr(sc.initial, ch)
        if not v > floor:
            raise ConfigError(
                f"{scenario_where}: key 'initial.{ch}' ({v:g} K above ambient) is at or below "
                f"0 K with key 'plant.kiln.Tamb_C' = {sc.plant.kiln.Tamb_C:g} °C "
                f"(it must exceed {floor:g} K)"
            )
        if not v < thr:
            raise ConfigError(
                f"{scenario_where}: key 'initial.{ch}' ({v:g} K) is not below {ilk}: "
                "the plant would start latched in its interlock"
            )


def resolve_scenario(name_or_path: str) -> Path:
    """A bare name is a shipped scenario (``NAME.toml``); anything with a / or .toml is a path."""
    if "/" in name_or_path or name_or_path.endswith(".toml"):
        return Path(name_or_path)
    path = SCENARIO_DIR / f"{name_or_path}.toml"
    if not path.exists():
        known = sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))
        raise ConfigError(
            f"no scenario named '{name_or_path}' ({path} not found); known: {', '.join(known)}"
        )
    return path


def load_scenario(name_or_path: str) -> Scenario:
    return load_scenario_file(resolve_scenario(name_or_path))


def dbc_path(rig: Rig) -> Path:
    """``bus.dbc``: ``dbc/NAME`` is the shipped DBC folder; any other path is the user's
    own, absolute or relative to the current directory."""
    return shipped_path(rig.bus.dbc)


#: Overrides every process's Zenoh config file: ``hil up`` sets it for the rig in the
#: sandbox when the recorder runs on the host (the roles' addresses on the host link).
ZENOH_CONFIG_ENV = "KILN_HIL_ZENOH_CONFIG"


def zenoh_config_path(rig: Rig) -> Path:
    """The Zenoh config file: $KILN_HIL_ZENOH_CONFIG if set, else the rig file's."""
    override = os.environ.get(ZENOH_CONFIG_ENV)
    if override:
        return Path(override)
    p = Path(rig.telemetry.zenoh_config)
    # a bare name is a shipped config; a path (with a folder) is the user's own
    return CONFIG_DIR / p if len(p.parts) == 1 else p
