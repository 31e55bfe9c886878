"""Faults as data: the kinds, their parameters, and parsing them (pure).

A fault is ``kind`` + ``start_s`` + ``duration_s`` + kind-specific parameters,
given in a scenario's ``[[faults]]`` array or as ``--fault
KIND:START:DURATION[:k=v,...]`` (``hil up``, ``hil emulator``, ``hil
controller``).  Times are simulated seconds from the scenario's time origin:
the plant's ControlStart (the first command of a running controller), which
the emulator knows as ``control_start`` and the controller as ``t0``.  A fault
is active on ``[start_s, start_s + duration_s)``.

Who applies what (each publishes a start and an end event on its ``events``
stream, with the kind and the parameters):

- the **emulator**: ``sensor_*`` (its Sensor path), ``actuator_*`` (the heat fed
  to the plant), ``plant_*`` (the plant's parameters at run time), and the bus
  faults with ``target = "plant"`` (frames it sends: plant -> controller);
- the **controller**: the bus faults with ``target = "controller"`` (HeatCmd and
  its status frames: controller -> plant);
- ``hil up``: ``kill_controller`` / ``kill_emulator`` / ``kill_recorder`` /
  ``kill_tap`` (SIGKILL at the start, restarted at the end), ``babble`` (a
  ``hil babble`` process flooding one ID), and the faults of the machine the rig runs
  on: ``clock_step`` (the wall clock stepped), ``iface_down`` (the CAN interface down),
  ``disk_full`` (the recording's filesystem filled), ``kill_up`` (``hil up`` SIGKILLs
  itself) and ``second_rig`` (a second emulator started on the same bus).

:mod:`hil.faults.schedule` says which are active when; :mod:`hil.faults.transforms`
applies them to values and frames.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    ValidationInfo,
    field_validator,
)

from hil.errors import ConfigError

NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Pos = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Prob = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]
Channel = Literal[1, 2, "both"]
Target = Literal["plant", "controller"]

#: Frames each daemon sends (what a bus fault of that target may touch).
SENT_BY = {
    "plant": ("PlantTemps", "PlantStatus", "PlantClock", "PlantSession"),
    "controller": ("HeatCmd", "CtrlStatus", "CtrlGains", "CtrlSliding"),
}


class _Fault(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    start_s: NonNeg
    duration_s: Pos

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def active(self, t: float | None) -> bool:
        return t is not None and self.start_s <= t < self.end_s

    def params(self) -> dict[str, Any]:
        """The kind-specific parameters (for events and reports)."""
        d = self.model_dump(exclude={"kind", "start_s", "duration_s"})
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    def label(self) -> str:
        """``kind:start:duration[:k=v,...]``, the ``--fault`` syntax of this fault."""
        p = ",".join(f"{k}={_fmt(v)}" for k, v in self.params().items() if v is not None)
        base = f"{self.kind}:{_fmt(self.start_s)}:{_fmt(self.duration_s)}"  # type: ignore[attr-defined]
        return f"{base}:{p}" if p else base


def _fmt(v: object) -> str:
    if isinstance(v, float) and v.is_integer():
        return str(int(v))
    if isinstance(v, list | tuple):
        return "+".join(str(x) for x in v)
    return str(v)


class _BusFault(_Fault):
    target: Target = "plant"
    frames: tuple[str, ...] | None = None  # None: every frame that daemon sends

    @field_validator("frames")
    @classmethod
    def _frames_of_target(
        cls, v: tuple[str, ...] | None, info: ValidationInfo
    ) -> tuple[str, ...] | None:
        target = info.data.get("target", "plant")
        bad = [f for f in v or () if f not in SENT_BY[target]]
        if bad:
            raise ValueError(
                f"{', '.join(bad)} not sent by the {target} (it sends {', '.join(SENT_BY[target])})"
            )
        return v

    def touches(self, frame: str) -> bool:
        return self.frames is None or frame in self.frames


class FrameLoss(_BusFault):
    """Each frame of the target is lost with probability ``p``."""

    kind: Literal["frame_loss"]
    p: Prob = 1.0


class Delay(_BusFault):
    """Each frame goes out ``delay_s`` + U(0, ``jitter_s``) later (may reorder them)."""

    kind: Literal["delay"]
    delay_s: NonNeg = 0.05
    jitter_s: NonNeg = 0.0


class Corrupt(_BusFault):
    """With probability ``p`` a frame has ``bytes`` of its 8 bytes XORed with noise."""

    kind: Literal["corrupt"]
    p: Prob = 1.0
    bytes: Annotated[int, Field(ge=1, le=8)] = 1


class Silence(_BusFault):
    """The target sends nothing at all (a disconnected node, a dead transceiver)."""

    kind: Literal["silence"]


class Duplicate(_BusFault):
    """With probability ``p`` a frame is sent twice (the copy: same counter)."""

    kind: Literal["duplicate"]
    p: Prob = 1.0


class Replay(_BusFault):
    """With probability ``p``, after each frame an old one (``age_s`` ago) is resent."""

    kind: Literal["replay"]
    p: Prob = 1.0
    age_s: Pos = 0.5


class Babble(_Fault):
    """A babbling node (``hil babble``, started by ``hil up``) floods ``frame`` (a DBC
    name or an 11-bit ID) at ``rate_hz`` (0: as fast as it can) with ``data``
    garbage (random bytes) or valid (correct CRC and counter, in-range signals)."""

    kind: Literal["babble"]
    frame: str | int = "PlantTemps"
    data: Literal["garbage", "valid"] = "garbage"
    rate_hz: NonNeg = 0.0

    @field_validator("frame")
    @classmethod
    def _id(cls, v: str | int) -> str | int:
        if isinstance(v, int) and not 0 <= v <= 0x7FF:
            raise ValueError(f"frame ID {v} is not an 11-bit ID (0..2047)")
        return v


class _SensorFault(_Fault):
    channel: Channel = "both"

    def on(self, ch: int) -> bool:
        """``ch`` 0-based."""
        return self.channel == "both" or self.channel == ch + 1


class SensorStuck(_SensorFault):
    """The reading freezes at its value when the fault starts."""

    kind: Literal["sensor_stuck"]


class SensorOffset(_SensorFault):
    kind: Literal["sensor_offset"]
    offset_K: Finite = 20.0


class SensorNoise(_SensorFault):
    kind: Literal["sensor_noise"]
    sigma_K: Pos = 1.0


class SensorDrift(_SensorFault):
    """The reading drifts by ``rate_K_per_s`` x (t - start)."""

    kind: Literal["sensor_drift"]
    rate_K_per_s: Finite = 1.0


class SensorOutOfRange(_SensorFault):
    """The reading is ``value_K`` (default outside the DBC's -100..2000 K: flagged)."""

    kind: Literal["sensor_out_of_range"]
    value_K: Finite = 2500.0


class _ActuatorFault(_Fault):
    channel: Channel = 1

    def on(self, ch: int) -> bool:
        return self.channel == "both" or self.channel == ch + 1


class ActuatorSaturation(_ActuatorFault):
    """The heat source delivers at most ``max_W``."""

    kind: Literal["actuator_saturation"]
    max_W: NonNeg = 50_000.0


class ActuatorFailed(_ActuatorFault):
    """The heat source delivers 0 (its output drops at once, whatever it is asked)."""

    kind: Literal["actuator_failed"]


class ActuatorGain(_ActuatorFault):
    """The heat source delivers ``gain`` x what it is asked."""

    kind: Literal["actuator_gain"]
    gain: Annotated[float, Field(ge=0, le=10, allow_inf_nan=False)] = 0.5


class PlantCStep(_Fault):
    """The true specific heat becomes ``factor`` x c_real (a load change)."""

    kind: Literal["plant_c_step"]
    factor: Annotated[float, Field(gt=0, le=10, allow_inf_nan=False)] = 1.25


class PlantDoor(_Fault):
    """The door between the kilns opens: exchange surface S12 becomes ``S12_m2``."""

    kind: Literal["plant_door"]
    S12_m2: NonNeg = 12.0


class KillController(_Fault):
    """``hil up`` SIGKILLs the controller at the start and starts a new one at the end."""

    kind: Literal["kill_controller"]


class KillEmulator(_Fault):
    """``hil up`` SIGKILLs the emulator at the start and starts a new one at the end; the
    new emulator is a new plant session: the scenario's initial state, HOLDING, its clock
    from 0 (a real rig's power cycle), taken over by the running controller."""

    kind: Literal["kill_emulator"]


class KillRecorder(_Fault):
    """``hil up`` SIGKILLs the recorder at the start (its file keeps what was flushed, every
    second) and starts a new one at the end, recording into ``<name>.2.rrd``."""

    kind: Literal["kill_recorder"]


class KillTap(_Fault):
    """``hil up`` SIGKILLs the tap at the start and starts a new one at the end, logging
    into ``<name>.2.log``."""

    kind: Literal["kill_tap"]


class ClockStep(_Fault):
    """``hil up`` steps the wall clock (CLOCK_REALTIME) by ``step_s`` at the start and back
    at the end; it moves the clock of the whole machine, so outside the sandbox's guest
    only with ``host = true``."""

    kind: Literal["clock_step"]
    step_s: Annotated[float, Field(ge=-3600, le=3600, allow_inf_nan=False)] = -0.5
    host: bool = False

    @field_validator("step_s")
    @classmethod
    def _non_zero(cls, v: float) -> float:
        if v == 0:
            raise ValueError("a step of 0 s changes nothing: give a non-zero step_s")
        return v


class IfaceDown(_Fault):
    """``hil up`` sets the CAN interface down at the start and up again at the end."""

    kind: Literal["iface_down"]


class DiskFull(_Fault):
    """``hil up --record`` fills the recording's filesystem (a filler file beside it)
    until it is full, and deletes the filler at the end; refused on a filesystem with
    more than ``max_free_MB`` free (never a real disk)."""

    kind: Literal["disk_full"]
    max_free_MB: Annotated[float, Field(gt=0, le=65536, allow_inf_nan=False)] = 256.0


class KillUp(_Fault):
    """``hil up`` SIGKILLs itself at the start: its children must die with it."""

    kind: Literal["kill_up"]


class SecondRig(_Fault):
    """``hil up`` starts a second emulator on the same bus, which must refuse to run."""

    kind: Literal["second_rig"]


FaultSpec = Annotated[
    FrameLoss
    | Delay
    | Corrupt
    | Silence
    | Duplicate
    | Replay
    | Babble
    | SensorStuck
    | SensorOffset
    | SensorNoise
    | SensorDrift
    | SensorOutOfRange
    | ActuatorSaturation
    | ActuatorFailed
    | ActuatorGain
    | PlantCStep
    | PlantDoor
    | KillController
    | KillEmulator
    | KillRecorder
    | KillTap
    | ClockStep
    | IfaceDown
    | DiskFull
    | KillUp
    | SecondRig,
    Field(discriminator="kind"),
]

BUS_KINDS = ("frame_loss", "delay", "corrupt", "silence", "duplicate", "replay")
SENSOR_KINDS = (
    "sensor_stuck",
    "sensor_offset",
    "sensor_noise",
    "sensor_drift",
    "sensor_out_of_range",
)
ACTUATOR_KINDS = ("actuator_saturation", "actuator_failed", "actuator_gain")
PLANT_KINDS = ("plant_c_step", "plant_door")
PROCESS_KINDS = ("kill_controller", "kill_emulator", "kill_recorder", "kill_tap")
#: The machine's faults, injected by ``hil up`` (:mod:`hil.rig.machine_faults`).
MACHINE_KINDS = ("clock_step", "iface_down", "disk_full", "kill_up", "second_rig")
SUPERVISOR_KINDS = (*PROCESS_KINDS, "babble", *MACHINE_KINDS)
KINDS = (
    *BUS_KINDS,
    "babble",
    *SENSOR_KINDS,
    *ACTUATOR_KINDS,
    *PLANT_KINDS,
    *PROCESS_KINDS,
    *MACHINE_KINDS,
)

_ADAPTER: TypeAdapter[Any] = TypeAdapter(FaultSpec)


def _value(text: str) -> Any:
    """A ``--fault`` parameter value: int, float, a ``+``-separated list, or a string."""
    if "+" in text and not text.startswith("+"):
        return [_value(p) for p in text.split("+")]
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    if text.lower().startswith("0x"):
        try:
            return int(text, 16)
        except ValueError:
            pass
    return text


def parse_fault(text: str, *, where: str = "--fault") -> Any:
    """``KIND:START:DURATION[:k=v,...]`` -> a validated fault; ConfigError names the item."""
    head = f"{where} {text!r}"
    parts = text.split(":", 3)
    if len(parts) < 3 or not all(p.strip() for p in parts[:3]):
        raise ConfigError(
            f"{head}: expected KIND:START:DURATION[:k=v,...] (kinds: {', '.join(KINDS)})"
        )
    kind, start, dur = (p.strip() for p in parts[:3])
    if kind not in KINDS:
        raise ConfigError(f"{head}: unknown fault kind {kind!r} (kinds: {', '.join(KINDS)})")
    doc: dict[str, Any] = {"kind": kind}
    for key, raw in (("start_s", start), ("duration_s", dur)):
        try:
            doc[key] = float(raw)
        except ValueError:
            raise ConfigError(f"{head}: {key} {raw!r} is not a number") from None
    if len(parts) == 4 and parts[3].strip():
        for item in parts[3].split(","):
            k, eq, v = item.partition("=")
            if not eq or not k.strip():
                raise ConfigError(f"{head}: parameter {item!r} is not k=v")
            doc[k.strip()] = _value(v.strip())
    if kind in BUS_KINDS and isinstance(doc.get("frames"), str):
        doc["frames"] = [doc["frames"]]
    try:
        return _ADAPTER.validate_python(doc)
    except ValidationError as exc:
        raise ConfigError(f"{head}: {format_errors(exc, drop_tag=True)}") from None


def format_errors(exc: ValidationError, *, drop_tag: bool = False) -> str:
    out = []
    for err in exc.errors():
        loc = list(err["loc"])
        if drop_tag and loc and loc[0] in KINDS:
            loc = loc[1:]
        key = ".".join(str(p) for p in loc) or "(fault)"
        msg = "unknown parameter (a typo?)" if err["type"] == "extra_forbidden" else err["msg"]
        if err["type"] not in ("missing", "extra_forbidden") and not isinstance(
            err.get("input"), dict
        ):
            msg += f" (got {err.get('input')!r})"
        out.append(f"key '{key}': {msg}")
    return "; ".join(out)


def parse_faults(texts: Iterable[str], *, where: str = "--fault") -> list[Any]:
    return [parse_fault(t, where=where) for t in texts]
