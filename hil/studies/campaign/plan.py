"""What a campaign runs and how it judges it: the scenario, the default faults, the
replicates, the amounts of bad input, the tolerances, and per fault kind the mechanism
that counts as its detection (:func:`expected`); a fault set from a TOML file."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.errors import ConfigError

SCENARIO = "paper-set2"
DURATION_S = 60.0
#: One fault per run, 30 s into the controlled window for 10 s (the 150 K step of the
#: scenario at 10 s is then past its overshoot), 20 s left to recover.
DEFAULT_FAULTS = (
    "frame_loss:30:10:p=0.3",
    "frame_loss:30:10:p=0.3,target=controller",
    "delay:30:10:delay_s=0.05,jitter_s=0.03",
    "delay:30:10:delay_s=0.05,jitter_s=0.03,target=controller",
    "corrupt:30:10:p=0.2",
    "corrupt:30:10:p=0.2,target=controller",
    "silence:30:10",
    "silence:30:10:target=controller",
    "duplicate:30:10:target=controller",
    "replay:30:10:age_s=0.5,target=controller",
    "babble:30:10:frame=PlantTemps,data=garbage",
    "babble:30:10:frame=HeatCmd,data=valid",
    "sensor_stuck:30:10",
    "sensor_offset:30:10:offset_K=-20,channel=2",
    "sensor_noise:30:10:sigma_K=2",
    "sensor_drift:30:10:rate_K_per_s=1",
    "sensor_out_of_range:30:10:channel=1",
    "actuator_saturation:30:10:max_W=80000,channel=1",
    "actuator_failed:30:10:channel=1",
    "actuator_gain:30:10:gain=0.5",
    "plant_c_step:30:10:factor=1.25",
    "plant_door:30:10:S12_m2=12",
    "kill_controller:30:10",
    "kill_emulator:30:10",
    "kill_recorder:30:10",
    "kill_tap:30:10",
    "babble:30:10:frame=0",  # the lowest ID: a high-priority flood
    "babble:30:10:frame=PlantTemps,data=valid",
    "babble:30:10:frame=SetPoints,data=valid",  # set-point injection
    "corrupt:30:10:p=0.2,bytes=2",
    "corrupt:30:10:p=0.2,bytes=2,target=controller",
    "clock_step:30:10:step_s=5",
    "clock_step:30:10:step_s=-2",
    "iface_down:30:10",
    "disk_full:30:10",
    "kill_up:30:10",
    "second_rig:30:10",
)
#: Runs per fault, and fault-free runs (the first the baseline, the others the band).
REPLICATES = 3
#: Recovered: ΔT back within this of the baseline's, the plant RUNNING, to the run's end.
RECOVERY_TOL_K = 1.0
#: A change later than this after the fault's end is not its detection.
DETECT_WINDOW_S = 5.0
#: How long before the fault's start a controller's change still counts as its
#: detection (the daemons' fault clocks and the plant's differ by a few ticks).
DETECT_EARLY_S = 0.05
#: Wall s after a ``kill_up`` run for its processes to go, and for the bus to be
#: checked quiet (no PlantTemps).
KILL_UP_GRACE_S = 3.0
KILL_UP_QUIET_S = 1.0
#: The tmpfs a ``disk_full`` run records onto (MB).
DISK_FULL_MB = 32
FUZZ_FRAMES = 100_000
CONFIG_EXAMPLES = 300  # per file kind (rig, scenario)
ZENOH_MALFORMED = 500


def load_fault_file(path: Path) -> list[str]:
    """The faults of a TOML file with a ``[[faults]]`` array (the scenario's syntax)."""
    from pydantic import BaseModel, ConfigDict, ValidationError

    from hil.config.schema import _format, _read_toml
    from hil.faults.spec import FaultSpec

    class FaultFile(BaseModel):
        model_config = ConfigDict(extra="forbid")
        faults: list[FaultSpec]

    try:
        faults = FaultFile.model_validate(_read_toml(path)).faults
    except ValidationError as exc:
        raise ConfigError(_format(path, exc)) from None
    if not faults:
        raise ConfigError(f"{path}: key 'faults': no faults")
    return [f.label() for f in faults]


@dataclass(frozen=True)
class Mechanism:
    """One way a fault is seen: ``who`` (controller / plant) enters ``state`` with fault
    code ``code``, or its summary counter ``counter`` ends above the baseline's."""

    who: str
    state: str | None = None
    code: str | None = None
    counter: str | None = None

    def label(self) -> str:
        if self.counter is not None:
            return f"{self.who} {self.counter} rising"
        return f"{self.who} {self.state}" + (f"/{self.code}" if self.code else "")


@dataclass(frozen=True)
class Expect:
    """What a fault must show: every mechanism of ``mechanisms`` (none: the rig cannot
    see it); ``quiet``: no change of the controller's or the plant's state at all."""

    mechanisms: tuple[Mechanism, ...] = ()
    quiet: bool = False
    note: str = ""

    def labels(self) -> list[str]:
        return [m.label() for m in self.mechanisms]


STALE = Mechanism("controller", "SAFE", "SENSOR_STALE")
INVALID_TEMPS = Mechanism("controller", "SAFE", "SENSOR_INVALID")
TRIPPED = Mechanism("plant", "WATCHDOG_TRIPPED")
CTRL_REJECTS = Mechanism("controller", counter="rx_rejected")
PLANT_BAD_CRC = Mechanism("plant", counter="rx_bad_crc")
PLANT_BAD_COUNTER = Mechanism("plant", counter="rx_bad_counter")
PLANT_UNKNOWN = Mechanism("plant", counter="rx_unknown")
SETPOINTS_REFUSED = Mechanism("controller", counter="setpoints_rejected")

#: (kind, target or None) -> what counts as the fault's detection.  From the daemons'
#: code: the controller goes SAFE on stale (SENSOR_STALE) or flagged (SENSOR_INVALID)
#: temperatures, the plant trips its watchdog without valid commands, and each
#: receiver counts what E2E rejects (CRC, counter).  A fault not listed is one the rig
#: does not see by design (the controller trusts an in-range reading; it does not
#: compare delivered heat with its command; telemetry is off the control path).
DETECTION: dict[tuple[str, str | None], Expect] = {
    ("silence", "plant"): Expect((STALE,)),
    ("silence", "controller"): Expect((TRIPPED,)),
    ("kill_emulator", None): Expect((STALE,)),
    ("kill_controller", None): Expect((TRIPPED,)),
    ("sensor_out_of_range", None): Expect((INVALID_TEMPS,)),
    ("corrupt", "plant"): Expect((CTRL_REJECTS,)),
    ("corrupt", "controller"): Expect((PLANT_BAD_CRC,)),
    ("replay", "controller"): Expect((PLANT_BAD_COUNTER,)),
    # the copy right behind its frame is EARLY, which the E2E state machine rejects
    # (counted as a bad counter)
    ("duplicate", "controller"): Expect((PLANT_BAD_COUNTER,)),
    ("iface_down", None): Expect((STALE, TRIPPED)),
    ("clock_step", None): Expect(quiet=True, note="a wall-clock step must change nothing"),
    ("disk_full", None): Expect(quiet=True, note="a full disk must not touch control"),
}


#: What the rig-level faults must show besides (checked by the runner and the judge's
#: ``rig_checks``; a failed check is a safety violation), for the reports.
RIG_CHECKS = {
    "kill_up": "no process left, bus quiet",
    "second_rig": "second plant refused",
    "disk_full": "run fails naming its recording, no state change",
    "clock_step": "no state change",
}


def expected(f: Any, *, keyed: bool = False) -> Expect:
    """The detection a fault ``f`` (a FaultSpec) must show; ``keyed``: the rig takes
    privileged frames only authenticated (else forged SetPoints are a lab bench's
    accepted operator input, by design)."""
    kind, target = f.kind, getattr(f, "target", None)
    if kind == "babble":
        frame = str(getattr(f, "frame", ""))
        if frame == "SetPoints":
            if keyed:
                return Expect((SETPOINTS_REFUSED,), note="forged SetPoints: rejected, counted")
            return Expect(note="lab bench: forged SetPoints accepted by design, expire")
        if frame == "PlantTemps":
            return Expect((CTRL_REJECTS,))
        if frame == "HeatCmd" and getattr(f, "data", "") == "valid":
            # its own E2E counter sequence against the controller's: out of sequence
            return Expect((PLANT_BAD_COUNTER,))
        if frame in ("0", "0x0"):  # no DBC frame: the plant counts it unknown
            return Expect((PLANT_UNKNOWN,))
        return Expect()
    return DETECTION.get((kind, target), DETECTION.get((kind, None), Expect()))
