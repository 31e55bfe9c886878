"""``hil up`` through the machine's faults it injects itself, on vcan0 (in the sandbox's
guest, as root: the clock it steps and the interface it downs are the guest's).

One run of paper-set2 at 2x, 45 s of control, recorded onto a 32 MB tmpfs the test
mounts, with the tap, and these faults (s from the control start):

* ``clock_step`` -0.5 s at 8 s and +2 s at 14 s: no change of the controller's state and
  no watchdog trip of the plant around either (every timing decision is monotonic);
* ``iface_down`` at 20 s for 3 s: the controller SAFE on stale data, the plant's
  watchdog tripped (heat off), both back to RUNNING after it with no process restarted,
  the send failures counted;
* ``second_rig`` at 26 s: a second emulator on vcan0 refuses (another plant broadcasts);
* ``disk_full`` at 32 s: the recorder hits ENOSPC and says so, ``hil up`` fails the run
  naming the recording (exit 5), the emulator's trace (another filesystem) is whole.

Then a short run with ``kill_up``: ``hil up`` SIGKILLs itself; no process of the run
remains (:func:`hil.rig.ghosts.run_processes`), the bus goes quiet, the recording is
left as its ``.rrd.partial``.
"""

from __future__ import annotations

import json
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from hil.errors import EXIT_FAILED
from hil.rig.ghosts import run_processes
from hil.runtime.events import read_events
from tests.support.uprun import RIG, UpRun, hil_up, load_trace, need_vcan

DURATION = 45.0
STEPS = ((8.0, -0.5), (14.0, 2.0))
DOWN = (20.0, 3.0)
SECOND = (26.0, 18.0)  # long: it is SCHED_OTHER beside SCHED_FIFO daemons
FULL = (32.0, 12.0)  # to the end: the recorder meets it (SIGUSR2: now)
#: sim s a clock step lasts (it is set back at the end)
STEP_WINDOW = 2.0
#: sim s after the interface is up again by which both daemons are RUNNING again
RECOVER_S = 5.0


@pytest.fixture(scope="module")
def tmpfs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    need_vcan()
    d = tmp_path_factory.mktemp("smallfs")
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=32m", "tmpfs", str(d)], check=True)
    try:
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], check=False)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory, tmpfs: Path) -> UpRun:
    run_dir = tmp_path_factory.mktemp("machine")
    rrd = tmpfs / "machine.rrd"
    faults = [
        *(f"clock_step:{t:g}:{STEP_WINDOW - 1:g}:step_s={s:g}" for t, s in STEPS),
        f"iface_down:{DOWN[0]:g}:{DOWN[1]:g}",
        f"second_rig:{SECOND[0]:g}:{SECOND[1]:g}",
        f"disk_full:{FULL[0]:g}:{FULL[1]:g}",
    ]
    t = time.monotonic()
    r = hil_up(
        run_dir,
        "--scenario",
        "paper-set2",
        "--record",
        str(rrd),
        "--tap",
        *(a for f in faults for a in ("--fault", f)),
        duration=DURATION,
        rrd=rrd,
    )
    print(f"machine-faults run: {time.monotonic() - t:.1f} s wall, exit {r.rc}")
    (run_dir / "up.stderr.log").write_text(r.stderr)  # for a failure's post-mortem
    return r


def _t0(r: UpRun) -> float:
    return float(r.summary("controller")["t0"])


def _events(r: UpRun, name: str, event: str) -> list[dict[str, Any]]:
    return read_events(r.run_dir / f"{name}.events.jsonl", event=event)


def _within(evs: list[dict[str, Any]], lo: float, hi: float) -> list[dict[str, Any]]:
    return [e for e in evs if e.get("t") is not None and lo <= float(e["t"]) < hi]


def test_every_machine_fault_was_injected_and_ended(run: UpRun) -> None:
    inj = run.report["faults"]["injected"]
    kinds = [(e["kind"], e["phase"]) for e in inj]
    for kind, n in (("clock_step", 2), ("iface_down", 1), ("second_rig", 1), ("disk_full", 1)):
        assert kinds.count((kind, "start")) == n and kinds.count((kind, "end")) == n, (
            f"{kind}: {kinds}; {run.why()}"
        )
    assert run.report["faults"]["errors"] == [], run.report["faults"]["errors"]
    up_events = read_events(run.run_dir / "up.events.jsonl", event="injected")
    assert len(up_events) == len(inj)  # the same, as they happened


def _plant_stalls(r: UpRun) -> list[tuple[float, float]]:
    """(last tick, next tick) where the emulator ran no tick for longer than the
    controller's stale timeout (sim s): the plant sent no temperatures, so a SAFE then
    is the guest's load (its overruns), not the clock."""
    t = load_trace(r.run_dir / "emulator-trace.npz")["t"]
    gaps = np.flatnonzero(np.diff(t) > 0.9 * RIG.controller.stale_timeout_s)
    return [(float(t[i]), float(t[i + 1])) for i in gaps]


def test_a_wall_clock_step_changes_nothing(run: UpRun) -> None:
    """From each step to 1 s (sim) after the clock is set back: no controller change
    and no watchdog trip, except a SAFE (and its recovery) while the emulator itself
    stalled longer than the stale timeout (a loaded guest; the trace has every tick)."""
    t0 = _t0(run)
    inj = run.report["faults"]["injected"]
    states = _events(run, "controller", "state")
    modes = _events(run, "emulator", "mode")
    stalls = _plant_stalls(run)
    stale = RIG.controller.stale_timeout_s

    def stalled(t: float) -> bool:
        return any(a + 0.8 * stale <= t <= b + stale for a, b in stalls)

    steps = [e for e in inj if e["kind"] == "clock_step"]
    assert len(steps) == 2 * len(STEPS)
    for begin, end in zip(steps[::2], steps[1::2], strict=True):
        lo, hi = t0 + begin["t_fault"] - 0.05, t0 + end["t_fault"] + 1.0
        changes = _within(states, lo, hi)
        unexplained = [e for e in changes if not stalled(float(e["t"]))]
        assert not unexplained, (
            f"{begin['label']}: {unexplained} (plant stalls {stalls}); {run.why()}"
        )
        assert not _within(modes, lo, hi), f"{begin['label']}: {modes}; {run.why()}"
        if changes:
            print(f"{begin['label']}: {changes} while the plant stalled ({stalls})")


def test_the_interface_down_fails_safe_and_both_recover(run: UpRun) -> None:
    t0 = _t0(run)
    start, dur = DOWN
    lo, up = t0 + start, t0 + start + dur
    states = _events(run, "controller", "state")
    to_safe = [e for e in _within(states, lo, up + 0.5) if e["to"] == "SAFE"]
    assert to_safe and to_safe[0]["fault"] == "SENSOR_STALE", f"{states}; {run.why()}"
    back = [e for e in _within(states, up, up + RECOVER_S) if e["to"] == "RUNNING"]
    assert back, f"the controller not RUNNING again after the interface came up: {states}"
    trips = _within(_events(run, "emulator", "watchdog_trip"), lo, up + 0.5)
    assert trips, f"no watchdog trip while the interface was down; {run.why()}"
    modes = _events(run, "emulator", "mode")
    assert [e for e in _within(modes, up, up + RECOVER_S) if e["to"] == "RUNNING"], modes
    # Nothing restarted: the same processes all along, both ended normally.
    assert run.report["faults"]["restarts"] == {}
    codes = run.report["exit_codes"]
    # The controller stops itself at the end (0), the emulator and the tap are stopped
    # (SIGTERM: 143).
    assert codes.get("controller") == 0 and codes.get("emulator") in (0, 143), codes
    em, ct = run.summary("emulator"), run.summary("controller")
    assert em["tx_errors"] > 0 and ct["tx_errors"] > 0, (em["tx_errors"], ct["tx_errors"])
    assert codes.get("tap") in (0, 143), f"the tap did not survive the interface down: {codes}"
    (up_wall,) = [
        e["wall"]
        for e in run.report["faults"]["injected"]
        if (e["kind"], e["phase"]) == ("iface_down", "end")
    ]
    logged = [
        float(ln.split(")")[0].lstrip("("))
        for ln in (run.run_dir / "bus.log").read_text().splitlines()
        if ln.startswith("(")
    ]
    assert sum(t > up_wall for t in logged) > 100, "the tap logged nothing after the interface up"


def test_a_second_rig_on_the_bus_is_refused(run: UpRun) -> None:
    (sr,) = run.report["faults"]["second_rig"]
    assert sr["refused"] is True and sr["rc"] not in (0, None), sr
    assert "another plant is broadcasting" in sr["message"], sr
    print(f"second rig refused after {sr['wall_s']:.2f} s wall: {sr['message']}")


def test_a_full_disk_fails_the_run_naming_the_recording(run: UpRun) -> None:
    (df,) = run.report["faults"]["disk_full"]
    assert df["filled_MB"] > 0, df
    assert not Path(str(df["filler"])).exists()  # deleted at the fault's end
    assert run.rc == EXIT_FAILED, run.why()
    rec = run.report["validity"]["recorder"]
    assert rec and any("recorder" in x for x in rec), rec
    said = [ln for ln in run.stderr.splitlines() if "recorder" in ln and "error" in ln.lower()]
    assert said, f"hil up's failure does not name the recorder; {run.why()}"
    # The control loop and the plant's trace (in the run directory) are whole.
    tr = load_trace(run.run_dir / "emulator-trace.npz")
    assert tr["t"][-1] >= _t0(run) + DURATION - 1.0, "the emulator's trace ends early"
    assert run.report["exit_codes"].get("controller") == 0, run.report["exit_codes"]


def test_kill_up_leaves_nothing_of_the_run(tmp_path: Path, tmpfs: Path, vcan_channel: str) -> None:
    run_dir = tmp_path / "killed"
    rrd = tmpfs / "killed.rrd"
    t = time.monotonic()
    r = hil_up(
        run_dir,
        "--scenario",
        "paper-set2",
        "--record",
        str(rrd),
        "--fault",
        "kill_up:4:1",
        duration=30.0,
    )
    assert r.rc == -9, r.why()
    started = read_events(run_dir / "up.events.jsonl", event="injected")
    assert [(e["kind"], e["phase"]) for e in started] == [("kill_up", "start")]
    assert not (run_dir / "report.json").exists()
    deadline = time.monotonic() + 30.0  # the children's own clean stop (SIGTERM)
    while (left := run_processes(run_dir)) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert not left, "\n".join(left)
    with can.Bus(interface="socketcan", channel=vcan_channel) as bus:
        heard = bus.recv(timeout=1.0)
    assert heard is None, f"the bus is not quiet after hil up was killed: {heard}"
    assert rrd.with_name(rrd.name + ".partial").exists() and not rrd.exists(), sorted(
        p.name for p in tmpfs.iterdir()
    )
    print(f"kill_up run: {time.monotonic() - t:.1f} s wall; {json.dumps(started[0])}")
