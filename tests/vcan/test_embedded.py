"""The C reference controller (kiln-ctrl) on vcan0 against the Python plant emulator.

One closed loop (paper-set2, 36 s under control at 2x in the sandbox): it takes over,
follows the 150 K step with the offline model's rise time, ΔT2 deviation and final heat
flows (the built-in controller's bounds, tests/support/closed_loop.py), sends only valid,
finite HeatCmd frames and says SAFE with zero heat at its stop.  (The same controller
under ``hil up --controller embedded``, with faults: tests/vcan/test_any_controller.py.)
The infeasible paper-set1-wide is refused naming the condition, and no heat command
ever reaches the bus.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import pytest

from hil.config.schema import load_rig, load_scenario
from hil.errors import EXIT_INFEASIBLE
from hil.protocol.enums import CtrlState, PlantMode
from hil.rig.embedded import build, write_params
from tests.support import rigproc
from tests.support.closed_loop import held_to_offline

pytestmark = pytest.mark.vcan

RIG = load_rig()
SPEED = 2.0
DURATION = 36.0  # the step at 10 s and its rise (offline 18.6 s)


def c_controller(tmp: Path, scenario: str, *args: str) -> rigproc.Daemon:
    workdir = tmp / f"kiln-ctrl-{scenario}-{time.monotonic_ns()}"
    workdir.mkdir(parents=True)
    params = write_params(load_scenario(scenario), RIG, workdir / "embedded.params")
    argv = [
        str(build().program),
        "--params",
        str(params),
        "--channel",
        "vcan0",
        "--speed",
        str(SPEED),
        "--ready-file",
        str(workdir / "ready"),
        "--summary",
        str(workdir / "summary.json"),
        *args,
    ]
    return rigproc.Daemon("kiln-ctrl", workdir, argv, trace=False)


@pytest.fixture(scope="module")
def closed_loop(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    from tests.support.vcan import VCAN, vcan_present

    if not vcan_present():
        pytest.skip("needs vcan0")
    tmp = tmp_path_factory.mktemp("embedded")
    build()  # before the clock starts

    def attempt(n: int) -> dict[str, Any]:
        rec = rigproc.BusRecorder(VCAN, ("HeatCmd", "CtrlStatus", "PlantStatus"))
        common = ("--scenario", "paper-set2", "--speed", str(SPEED))
        try:
            with rigproc.running("emulator", tmp / f"a{n}", *common, trace=True) as emu:
                ctl = c_controller(tmp / f"a{n}", "paper-set2", "--duration", str(DURATION))
                try:
                    ctl.wait_ready()
                    rc = ctl.wait(DURATION / SPEED + 60)
                    cs = ctl.summary()
                finally:
                    ctl.cleanup()
                es = emu.stop()
                tr = emu.trace()
        finally:
            rec.close()
        log = ctl.log_file.read_text(errors="replace")
        return {"rc": rc, "cs": cs, "es": es, "tr": tr, "rec": rec, "log": log}

    run, note = rigproc.unstarved(
        attempt, lambda r: rigproc.starved(r["es"], r["cs"], []), "embedded closed loop"
    )
    run["note"] = note
    return run


def test_c_controller_runs_and_stops_cleanly(closed_loop: dict[str, Any]) -> None:
    cs = closed_loop["cs"]
    assert closed_loop["rc"] == 0, closed_loop["log"]
    assert cs["controller"] == "embedded" and cs["state"] == "SAFE"
    assert cs["t0"] is not None and cs["takeovers"] == 1 and cs["infeasible_cycles"] == 0
    # (a counter jump from the plant's skipped ticks is no error of the bus: not asserted)
    assert cs["rx_bad_crc"] == cs["rx_bad_length"] == cs["tx_errors"] == 0
    assert "state WAITING -> RUNNING" in closed_loop["log"]


def test_c_controller_follows_the_step_like_the_offline_model(
    closed_loop: dict[str, Any],
) -> None:
    tr, cs = closed_loop["tr"], closed_loop["cs"]
    why = (
        f"skipped: emulator {rigproc.skipped_share(closed_loop['es']):.1%}"
        f", controller {rigproc.skipped_share(cs):.1%}{closed_loop['note']}"
    )
    # Rise time, ΔT2 deviation and final heat flows: the built-in controller's bounds.
    hil, off, msg = held_to_offline(tr, cs, "paper-set2", DURATION, why)
    print(f"\nembedded paper-set2: HIL {hil}\noffline {off}\n{msg}")
    assert hil["dT1_rise_time_s"] is not None, msg
    # On its way to the reference alike (36 s: the step's tail, 1.75 K offline).
    assert abs(hil["dT1_final_error_K"] - off["dT1_final_error_K"]) <= 0.5, msg
    window = (tr["t"] >= tr["control_start"]) & (tr["t"] <= rigproc.control_end(cs, DURATION))
    assert (tr["mode"][window] == PlantMode.RUNNING).all()


def test_every_heat_command_on_the_wire_is_valid_and_the_last_is_safe(
    closed_loop: dict[str, Any],
) -> None:
    cmds = closed_loop["rec"].decoded("HeatCmd")  # each with a valid CRC
    # one every cycle, none failed; the test's own listener (a Python thread) drops some
    # when the guest is starved (10 % seen at a host load of 8), so only a share is asked
    assert closed_loop["cs"]["tx_errors"] == 0
    assert len(cmds) > 0.5 * closed_loop["cs"]["cycles"]
    assert all(math.isfinite(s["Tf1_cmd"]) and math.isfinite(s["Tf2_cmd"]) for _, s in cmds)
    last = cmds[-1][1]
    assert (last["CtrlState"], last["Tf1_cmd"], last["Tf2_cmd"]) == (CtrlState.SAFE, 0, 0)
    states = {s["CtrlState"] for _, s in cmds}
    assert CtrlState.RUNNING in states and CtrlState.FAULT not in states


def test_c_controller_refuses_the_infeasible_design_on_the_bus(tmp_path: Path) -> None:
    from tests.support.vcan import VCAN

    rec = rigproc.BusRecorder(VCAN, ("HeatCmd",))
    try:
        ctl = c_controller(tmp_path, "paper-set1-wide")
        try:
            rc = ctl.wait(30)
        finally:
            ctl.cleanup()
        time.sleep(0.2)
    finally:
        rec.close()
    assert rc == EXIT_INFEASIBLE
    assert "SMC design not feasible: D11 < 1 (eq. 25)" in ctl.log_file.read_text()
    assert rec.decoded("HeatCmd") == []  # heat never sent
