"""The tap's raw CAN log read back: what the controller did, seen from the wire.

Whoever the controller is, its HeatCmd frames (and CtrlStatus, where it sends one)
are on the wire, and the tap logged every frame with its kernel receive timestamp
(``bus.log`` in a ``hil up`` run directory).  :func:`read_bus_log` gathers the frames
with a right CRC that judge a controller: the HeatCmd and PlantTemps times for
:func:`hil.analysis.wire.wire_timing`, the CtrlState of every HeatCmd and the
FaultCode of every CtrlStatus, mapped onto the plant's clock through its PlantClock
frames (the same pass).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil.analysis.wire import WireTiming, wire_timing
from hil.protocol.enums import CtrlState, FaultCode

#: Wall s: a CtrlStatus this soon after a HeatCmd that changed the state gives that
#: change's fault code (it follows at the next status period, 100 ms at speed 1).
STATUS_MERGE_S = 0.15
#: The frames read back (the others are skipped without decoding).
FRAMES = ("HeatCmd", "PlantTemps", "PlantClock", "CtrlStatus")


@dataclass(frozen=True)
class WireLog:
    """One run's frames from the tap's log (kernel receive timestamps, wall s)."""

    cmd_ts: np.ndarray
    cmd_state: np.ndarray  # CtrlState of each HeatCmd
    cmd_u: np.ndarray  # (2, n) Tf1_cmd, Tf2_cmd
    temps_ts: np.ndarray
    status_ts: np.ndarray
    status_fault: np.ndarray  # FaultCode of each CtrlStatus
    status_state: np.ndarray
    clock_ts: np.ndarray  # PlantClock: kernel timestamp -> the plant's SimTime
    clock_sim: np.ndarray

    def sim(self, ts: np.ndarray) -> np.ndarray:
        """Kernel timestamps on the plant's clock (NaN without PlantClock frames)."""
        if self.clock_ts.size == 0:
            return np.full(np.shape(ts), math.nan)
        return np.interp(ts, self.clock_ts, self.clock_sim)

    def controlled(self) -> tuple[float, float] | None:
        """(first, last) HeatCmd with CtrlState RUNNING: the controlled window (wall)."""
        run = self.cmd_ts[self.cmd_state == int(CtrlState.RUNNING)]
        return (float(run[0]), float(run[-1])) if run.size else None

    def timing(self, period_s: float) -> WireTiming:
        """On-wire timing over the controlled window (every HeatCmd without one)."""
        return wire_timing(self.cmd_ts, self.temps_ts, period_s=period_s, window=self.controlled())

    def transitions(self) -> list[tuple[float, str, str]]:
        """(plant time, state, fault) at every change of the controller's state (its
        HeatCmd's CtrlState) or fault code (its CtrlStatus' FaultCode, where it sends
        one): a controller's decisions as the bus shows them."""
        ev: list[tuple[float, int, int | None]] = []
        ev += [(float(t), int(s), None) for t, s in zip(self.cmd_ts, self.cmd_state, strict=True)]
        ev += [
            (float(t), int(s), int(f))
            for t, s, f in zip(self.status_ts, self.status_state, self.status_fault, strict=True)
        ]
        ev.sort(key=lambda e: e[0])
        out: list[tuple[float, int, int]] = []
        now: tuple[int, int] | None = None
        for ts, s, f in ev:
            new = (s, (now[1] if now else int(FaultCode.NONE)) if f is None else f)
            if new == now:
                continue
            if out and f is not None and out[-1][1] == s and ts - out[-1][0] <= STATUS_MERGE_S:
                # The CtrlStatus saying why, just after the HeatCmd that changed the state:
                # one change, at the HeatCmd's time, with the status' fault code.
                out[-1] = (out[-1][0], s, f)
            else:
                out.append((ts, *new))
            now = new
        sims = self.sim(np.array([t for t, _, _ in out], dtype=float))
        return [
            (float(t), _name(CtrlState, s), _name(FaultCode, f))
            for t, (_, s, f) in zip(sims, out, strict=True)
        ]


def _name(enum: Any, v: int) -> str:
    try:
        return str(enum(v).name)
    except ValueError:
        return str(v)


def read_bus_log(paths: Iterable[Path], codec: Any) -> WireLog:
    """The frames of :data:`FRAMES` with a right CRC in the logs ``paths`` (a killed
    tap's replacement writes ``bus.2.log``), in time order; a missing file is empty."""
    import can

    from hil.errors import FrameError

    ids = {codec.frame_id(n): n for n in FRAMES}
    cols: dict[str, list[Any]] = {n: [] for n in FRAMES}
    for path in paths:
        if not Path(path).exists():
            continue
        for msg in can.LogReader(str(path)):
            name = ids.get(msg.arbitration_id)
            if name is None or msg.is_extended_id:
                continue
            try:
                d = codec.decode_unchecked(msg)
            except FrameError:
                continue
            if not d.crc_ok:
                continue
            s = d.signals
            ts = float(msg.timestamp)
            if name == "HeatCmd":
                cols[name].append(
                    (ts, int(s["CtrlState"]), float(s["Tf1_cmd"]), float(s["Tf2_cmd"]))
                )
            elif name == "PlantTemps":
                cols[name].append((ts,))
            elif name == "PlantClock":
                cols[name].append((ts, float(s["SimTime"])))
            else:
                cols[name].append((ts, int(s["State"]), int(s["FaultCode"])))

    def arr(name: str, width: int) -> np.ndarray:
        rows = sorted(set(cols[name]))
        return np.array(rows, dtype=float).reshape(-1, width).T

    hc, pt, pc, cs = (
        arr("HeatCmd", 4),
        arr("PlantTemps", 1),
        arr("PlantClock", 2),
        arr("CtrlStatus", 3),
    )
    return WireLog(
        cmd_ts=hc[0],
        cmd_state=hc[1].astype(int),
        cmd_u=hc[2:4],
        temps_ts=pt[0],
        status_ts=cs[0],
        status_state=cs[1].astype(int),
        status_fault=cs[2].astype(int),
        clock_ts=pc[0],
        clock_sim=pc[1],
    )


def run_bus_logs(run_dir: Path) -> list[Path]:
    """The tap's logs of a run directory: ``bus.log`` and its replacements'."""
    return sorted(Path(run_dir).glob("bus*.log"))
