"""The plant's receive side on vcan0: replays of every age from 1 to 32 cycles, the
interlock reset rules, heat only from a running controller's frames.

One real emulator process (`hil emulator` on socketcan, its trace and events), one run
shared by the tests.  The test process is the controller and the operator: it sends
HeatCmd every 10 ms, each with a heat value of its own, through the ``replay`` fault's
own transform (``hil.faults.transforms.BusFaults``: after each frame, the one sent
``age`` cycles before it).  The scenario's kilns are small (fast) so that an interlock
trips and cools within a second.

1. Interlock: heat kiln 2 past 720 K: INTERLOCK.  400 kW commands, then silence: a
   reset once it has cooled is refused (no live controller; today's rule applied the
   400 kW again).  SAFE frames of 400 kW, then a reset: refused.  Running frames of
   300 kW, a reset: taken, and only the commands after it heat (20 kW).  Then SAFE
   frames of 400 kW to the armed plant: no heat.
2. Replays: 25 cycles at each age 1..32, genuine heat 1000 W + 10 W per cycle: the heat
   the plant applies goes back to an older command only where the 4-bit counter
   aliases (ages 13, 14, 28, 29) and the replay escaped the arrival-time check (the
   guest paused between the two sends), at most once per age; the figures are printed.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
import tomli_w

from hil.faults.spec import parse_faults
from hil.faults.transforms import BusFaults, Frame
from hil.protocol.codec import Codec
from hil.protocol.enums import CtrlState, PlantCommandCode, PlantMode
from hil.resources import RIG_FILE, SCENARIO_DIR
from tests.support import rigproc

P = 0.01  # s: the controller's period (100 Hz) at speed 1
INTERLOCK_K, MARGIN_K = 720.0, 10.0
AGES = range(1, 33)
PER_AGE = 25  # cycles of replay at each age
OLD_W, STALE_SAFE_W, BEFORE_W, AFTER_W = 400_000.0, 400_000.0, 300_000.0, 20_000.0
CODEC = Codec()


def _toml(path: Path) -> dict[str, Any]:
    import tomllib

    with path.open("rb") as fh:
        return tomllib.load(fh)


def write_config(tmp: Path) -> tuple[Path, Path]:
    rig = _toml(RIG_FILE)
    rig["emulator"].update(interlock_dT_K=INTERLOCK_K, interlock_reset_margin_K=MARGIN_K)
    sc = _toml(SCENARIO_DIR / "paper-set2.toml")
    sc["plant"].update(tau_a=[0.1, 0.1], kiln={"V1": 0.5, "V2": 0.5})
    sc["envelope"] = {"dT1": [400.0, 700.0], "dT2": [500.0, 710.0]}
    (tmp / "rig.toml").write_text(tomli_w.dumps(rig))
    (tmp / "sc.toml").write_text(tomli_w.dumps(sc))
    return tmp / "rig.toml", tmp / "sc.toml"


@dataclass
class Session:
    trace: dict[str, Any]
    summary: dict[str, Any]
    events: Callable[[str], list[dict[str, Any]]]
    genuine_values: list[float] = field(default_factory=list)
    replayed: int = 0
    gaps: list[float] = field(default_factory=list)  # s between a frame and its replay sent


class Controller:
    """The test's controller and operator on vcan0, paced at P by the wall clock."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.heat = CODEC.encoder("HeatCmd")
        self.op = CODEC.encoder("PlantCommand")
        self.temps = CODEC.decoder(("PlantTemps",))
        self.next = time.monotonic()
        self.dT2 = float("nan")

    def _pace(self) -> None:
        """Until the next cycle; a late one is skipped, never caught up in a burst (as
        the daemons' loops do)."""
        now = time.monotonic()
        self.next = max(self.next + P, now)
        time.sleep(self.next - now)
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            with contextlib.suppress(Exception):
                self.dT2 = float(self.temps.decode_unchecked(msg).signals["dT2"])

    def command(
        self, u2: float, state: CtrlState = CtrlState.RUNNING, u1: float = 0.0
    ) -> can.Message:
        msg = self.heat.encode(CtrlState=int(state), Tf1_cmd=u1, Tf2_cmd=u2)
        self.bus.send(msg)
        self._pace()
        return msg

    def cycles(self, n: int, u2: float, state: CtrlState = CtrlState.RUNNING) -> None:
        for _ in range(n):
            self.command(u2, state)

    def idle(self, n: int) -> None:
        for _ in range(n):
            self._pace()

    def reset(self) -> None:
        self.bus.send(self.op.encode(Command=int(PlantCommandCode.RESET_INTERLOCK)))


@contextlib.contextmanager
def realtime() -> Iterator[None]:
    """SCHED_FIFO above the emulator's (the guest runs as root): nothing runs between a
    frame and its replay, as in the sender's own FaultyBus."""
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(30))
    try:
        yield
    finally:
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Session]:
    from tests.support.uprun import need_vcan
    from tests.support.vcan import VCAN

    need_vcan()
    vcan_channel = VCAN
    tmp = tmp_path_factory.mktemp("e2e-rules")
    rig, sc = write_config(tmp)
    ids = [CODEC.frame_id("PlantTemps")]
    with rigproc.running(
        "emulator", tmp, "--config", str(rig), "--scenario", str(sc), trace=True,
        channel=vcan_channel,
    ) as emu, can.Bus(
        interface="socketcan", channel=vcan_channel,
        can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids],
    ) as bus, realtime():  # fmt: skip
        ctl = Controller(bus)
        # 1. Interlock.  Heat kiln 2 until it trips (its temperature on the bus).
        ctl.cycles(5, 0.0)
        for _ in range(300):
            ctl.command(120_000.0)
            if ctl.dT2 > INTERLOCK_K + 1:
                break
        ctl.cycles(20, OLD_W)  # a running controller's last word: 400 kW
        ctl.idle(30)  # silence: the controller is gone
        for _ in range(500):  # no controller now; wait until it has cooled well
            ctl.idle(1)
            if ctl.dT2 < INTERLOCK_K - MARGIN_K - 20:
                break
        ctl.reset()  # refused: the last command is old
        ctl.idle(20)
        ctl.cycles(10, STALE_SAFE_W, CtrlState.SAFE)
        ctl.reset()  # refused: the controller says SAFE
        ctl.cycles(10, STALE_SAFE_W, CtrlState.SAFE)
        ctl.cycles(10, BEFORE_W)
        ctl.reset()  # taken: a live running controller
        ctl.cycles(30, AFTER_W)
        ctl.cycles(20, STALE_SAFE_W, CtrlState.SAFE)  # the armed plant: no heat
        # 2. Replays: the replay fault's transform, one age after the other.
        specs = [
            f"replay:{(k - 1) * PER_AGE * P:.2f}:{PER_AGE * P:.2f}:age_s={k * P:.2f},"
            "target=controller"
            for k in AGES
        ]
        faults = BusFaults(parse_faults(specs), target="controller")
        genuine: list[float] = []
        gaps: list[float] = []
        fid = CODEC.frame_id("HeatCmd")
        for i in range(len(AGES) * PER_AGE):
            u1 = 1000.0 + 10.0 * i
            msg = ctl.heat.encode(CtrlState=int(CtrlState.RUNNING), Tf1_cmd=u1, Tf2_cmd=0.0)
            genuine.append(u1)
            out = faults.send(i * P, Frame("HeatCmd", fid, bytes(msg.data)))
            sent = []
            for fr in out:  # the genuine frame, then its replay (from the 2nd cycle of an age)
                bus.send(can.Message(arbitration_id=fid, is_extended_id=False, data=fr.data))
                sent.append(time.monotonic())
            if len(sent) == 2:
                gaps.append(sent[1] - sent[0])
            ctl.idle(1)
        summary = emu.stop()
        s = Session(emu.trace(), summary, emu.events, genuine, faults.replayed, gaps)
    yield s


def replay_age(value: float) -> int:
    """The age at which the command of heat ``value`` was replayed: frame j replayed
    behind frame j + k, in the cycles of age k."""
    j = round((value - 1000.0) / 10.0)
    (k,) = [k for k in AGES if (j + k) // PER_AGE + 1 == k]
    return k


def plant_time(s: Session) -> np.ndarray:
    return np.asarray(s.trace["t"])


def test_interlock_resets_only_with_a_live_running_controller_never_reapplying(
    session: Session,
) -> None:
    tr, s = session.trace, session
    u2, mode = np.asarray(tr["u2"]), np.asarray(tr["mode"])
    refused = s.events("interlock_reset_refused")
    reasons = [e["reason"] for e in refused]
    assert len(reasons) == 2, reasons
    assert "s old" in reasons[0]  # no live controller
    assert reasons[1] == "no command from a running controller"  # it says SAFE
    resets = [e for e in s.events("mode") if e["reason"] == "interlock reset"]
    assert len(resets) == 1 and resets[0]["to"] == "RUNNING", s.events("mode")
    assert s.summary["interlocks"] == 1 and s.summary["interlock_resets_refused"] == 2
    # The old commands (400 kW running, 400 kW SAFE) and the one before the reset (300 kW)
    # never heat; after the reset only the later commands do.
    assert not np.isin(u2, [OLD_W, STALE_SAFE_W, BEFORE_W]).any(), sorted(set(u2))
    after = plant_time(s) >= resets[0]["t"]
    assert set(u2[after]) <= {0.0, AFTER_W} and AFTER_W in set(u2[after])
    assert np.all(u2[mode == PlantMode.INTERLOCK] == 0.0)


def test_no_replay_of_any_age_is_applied(session: Session) -> None:
    tr, s = session.trace, session
    u1, mode = np.asarray(tr["u1"]), np.asarray(tr["mode"])
    genuine = set(s.genuine_values)
    ours = np.isin(u1, list(genuine)) & (mode == PlantMode.RUNNING)
    applied = u1[ours]
    assert applied.size > 0
    taken = set(applied.tolist())
    e2e = s.summary["e2e"]["HeatCmd"]
    print(
        f"\n{s.replayed} replays of ages 1..32 sent; the plant's E2E: {e2e}; "
        f"{len(taken)} of {len(genuine)} genuine commands applied; frame to replay sent "
        f"{1e6 * np.median(s.gaps):.0f} us apart (median), {sum(g > 0.001 for g in s.gaps)} "
        f"more than 1 ms, max {1e3 * max(s.gaps):.1f} ms"
    )
    # A replay applied is a step down to an older command.  Arrival times catch the
    # replays sent right behind their frame; one that leaves later than the gap (the
    # guest paused between the two sends) meets the counter check and the state
    # machine, which let a stale command through only at ages 13 and 14 (mod 15), the
    # first at such an age (hil.protocol.e2e_sm, the honest limit).
    stale = [float(b) for a, b in itertools.pairwise(applied) if b < a]
    ages = [replay_age(v) for v in stale]
    print(f"stale commands applied: {len(stale)}, at ages {ages}")
    assert all(k % 15 in (13, 14) for k in ages), ages
    assert len(ages) == len(set(ages)), ages  # at most one per onset
    # The arrival-time check dropped replays (how many depends on the machine's load:
    # the rest, and the genuine commands after them, go to the counter check, which
    # refuses them: a denial of service, not stale heat).
    assert e2e["n_early"] > 0 and taken
