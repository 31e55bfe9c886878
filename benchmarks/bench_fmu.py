"""The plant FMU against the built-in model: one step, one emulator tick, the speed-up.

    .venv/bin/python benchmarks/bench_fmu.py [--seconds S] [--speeds 20,50,...]
    .venv/bin/hil sandbox -- .venv/bin/python benchmarks/bench_fmu.py   (the UML guest)

Prints, for the built-in ``Plant`` and for the exported FMU of paper-set2 stepped
through ``FmuPlant`` (fmpy -> pythonfmu -> the same model), side by side in one run:

- one 10 ms plant step (µs; RK4 inside either way);
- one emulator tick on python-can's virtual bus (read, decide, write the frames,
  trace, step), on a fake clock: the ceiling on the speed-up, step_s / tick;
- the emulator's real loop (``Emulator.run``) at each ``--speeds`` for ``--seconds``
  of simulated time: the share of ticks skipped (overruns); the highest speed with
  under 1 % skipped is what it sustains on this machine.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import statistics
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can

from hil.analysis import build
from hil.config.schema import Scenario, load_rig, load_scenario
from hil.protocol.codec import Codec
from hil.protocol.enums import CtrlState
from hil.runtime.loop import Tick
from hil.runtime.node import Clock
from hil.runtime.process import StopFlag
from plant_emulator.daemon import Emulator
from plant_emulator.fmu.export import export_fmu
from plant_emulator.fmu.load import FmuPlant

RIG = load_rig()
STEP = RIG.emulator.step_s
CODEC = Codec()


def fmu_scenario(tmp: Path) -> Scenario:
    sc = load_scenario("paper-set2")
    fmu = export_fmu(sc, tmp / "kiln.fmu")
    return sc.model_copy(update={"plant": sc.plant.model_copy(update={"fmu": str(fmu)})})


def step_us(plant: Any, n: int) -> float:
    u = (plant.state.w1 + 2e4, plant.state.w2)
    best = float("inf")
    k = 0
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            plant.step(STEP, *u, t=k * STEP)
            k += 1
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def clock(self) -> Clock:
        return Clock(lambda: self.now, lambda: 1.7e9 + self.now, lambda dt: None)


@contextlib.contextmanager
def buses() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    ch = f"bench-fmu-{uuid.uuid4().hex[:8]}"
    pair = [can.Bus(interface="virtual", channel=ch) for _ in range(2)]
    try:
        yield pair[0], pair[1]
    finally:
        for b in pair:
            b.shutdown()


def tick_us(sc: Scenario, plant: Any, n: int) -> float:
    """One emulator tick with a HeatCmd each tick, on a fake clock (µs, median of 5)."""
    fc = FakeClock()
    with buses() as (emu_bus, bus):
        emu = Emulator(
            scenario=sc,
            rig=RIG,
            plant=plant,
            bus=emu_bus,
            codec=CODEC,
            telemetry=None,
            speed=1.0,
            trace=True,
            clock=fc.clock(),
        )
        enc = CODEC.encoder("HeatCmd")
        u = (plant.state.w1, plant.state.w2)
        runs, k = [], 0
        for _ in range(5):
            t0 = time.perf_counter()
            for _ in range(n):
                bus.send(enc.encode(CtrlState=int(CtrlState.RUNNING), Tf1_cmd=u[0], Tf2_cmd=u[1]))
                fc.now = 100.0 + k * STEP
                emu.step(Tick(index=k, deadline=fc.now, wake=fc.now))
                while bus.recv(timeout=0.0) is not None:
                    pass
                k += 1
            runs.append((time.perf_counter() - t0) / n)
    return statistics.median(runs) * 1e6


def skipped(sc: Scenario, plant: Any, speed: float, seconds: float) -> float:
    """Emulator.run at ``speed`` for ``seconds`` of simulated time, a commander sending
    HeatCmd every 10 ms (wall / speed) beside it: the share of ticks skipped."""
    rig = RIG.model_copy(update={"realtime": RIG.realtime.model_copy(update={"gc_freeze": False})})
    with buses() as (emu_bus, bus):
        emu = Emulator(
            scenario=sc,
            rig=rig,
            plant=plant,
            bus=emu_bus,
            codec=CODEC,
            telemetry=None,
            speed=speed,
            duration=seconds,
            stop=StopFlag(),
        )
        enc = CODEC.encoder("HeatCmd")
        u = (plant.state.w1, plant.state.w2)
        done = threading.Event()

        def commander() -> None:
            while not done.is_set():
                bus.send(enc.encode(CtrlState=int(CtrlState.RUNNING), Tf1_cmd=u[0], Tf2_cmd=u[1]))
                while bus.recv(timeout=0.0) is not None:
                    pass
                time.sleep(STEP / speed)

        th = threading.Thread(target=commander, daemon=True)
        th.start()
        try:
            s = emu.run()
        finally:
            done.set()
            th.join()
    cycles, over = int(s["cycles"]), int(s["overruns"])  # type: ignore[call-overload]
    return over / max(1, cycles + over)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated s per speed")
    ap.add_argument("--speeds", default="10,20,50,100,200", help="speed-ups to run at")
    ap.add_argument("--steps", type=int, default=2000, help="steps per timing round")
    args = ap.parse_args()
    logging.basicConfig(
        level=logging.CRITICAL
    )  # the watchdog trips when starved: counted, not logged
    speeds = [float(s) for s in args.speeds.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        sc_fmu = fmu_scenario(Path(tmp))
        sc = load_scenario("paper-set2")
        with FmuPlant(sc_fmu) as fp:
            plants = {"built-in": (sc, build.true_plant(sc)), "FMU": (sc_fmu, fp)}
            step = {k: step_us(p, args.steps) for k, (_, p) in plants.items()}
            tick = {k: tick_us(s, p, args.steps) for k, (s, p) in plants.items()}
            print(f"python {sys.version.split()[0]}, plant step {STEP * 1e3:.0f} ms, RK4 10 ms")
            print(f"{'':34}{'built-in':>12}{'FMU':>12}{'ratio':>9}")
            print(
                f"{'one plant step (µs)':34}{step['built-in']:12.1f}{step['FMU']:12.1f}"
                f"{step['FMU'] / step['built-in']:9.1f}"
            )
            print(
                f"{'one emulator tick (µs)':34}{tick['built-in']:12.1f}{tick['FMU']:12.1f}"
                f"{tick['FMU'] / tick['built-in']:9.2f}"
            )
            ceil = {k: STEP / (v * 1e-6) for k, v in tick.items()}
            label = "speed-up ceiling (step / tick)"
            print(f"{label:34}{ceil['built-in']:11.0f}x{ceil['FMU']:11.0f}x")
            best: dict[str, float | None] = dict.fromkeys(plants)
            for speed in speeds:
                row = {}
                for k, (s, p) in plants.items():
                    fresh = build.true_plant(sc) if k == "built-in" else p
                    row[k] = skipped(s, fresh, speed, args.seconds)
                    if row[k] < 0.01:
                        best[k] = speed
                print(
                    f"{f'ticks skipped at {speed:g}x':34}{row['built-in']:12.1%}{row['FMU']:12.1%}"
                )
            fmt = {k: "none" if v is None else f"{v:g}x" for k, v in best.items()}
            print(f"{'highest speed with < 1 % skipped':34}{fmt['built-in']:>12}{fmt['FMU']:>12}")


if __name__ == "__main__":
    main()
