"""The telemetry path never takes the control path down, on vcan0.

Runs in ``hil sandbox``, paper-set1, with the emulator and the controller started here
(telemetry on), not by `hil up`: at --speed 1, 60 s of control, with ``hil record``
SIGKILLed mid-run and a warm replacement released after it; and the session's paper-set1
run with no Zenoh peer at all (tests/vcan/conftest.py: 80 s at 2x, which
tests/vcan/test_rig.py holds to the offline model).  Killing the recorder must change no
control figure against the no-peer run's first 60 s; the replacement records the rest of
the run at the documented rate.
"""

from __future__ import annotations

import contextlib
import math
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.recording.review import read_scalars
from hil.recording.rrd import partial_path
from plant_emulator.safety import PlantMode
from tests.support import closed_loop, rigproc
from tests.support.closed_loop import DaemonRun
from tests.support.uprun import (
    ENV,
    RERUN,
    RIG,
    RUNNING,
    need_vcan,
    plant_state_check,
    publishing_ticks,
    rrd_verify,
)

trace_metrics = rigproc.trace_metrics


SPAN5 = 60.0  # s of control in the recorder-kill run (and compared of the no-peer run)
#: Real time: at 2x on a slow guest the daemons skip a tenth of their cycles even without
#: a recorder, and the recorders, rightly last in line (nice 10), lag seconds behind.
SPEED = 1.0
#: Wall s between the killed recorder's taking in the plant's samples and its SIGKILL:
#: its file must then hold them to within the flush period.
KILL_AFTER_S = 5.0


def unstarved(make: Callable[[int], DaemonRun], what: str) -> DaemonRun:
    """rigproc.unstarved for a DaemonRun: the note goes into its ``load``."""
    run, note = rigproc.unstarved(make, lambda r: r.starved(), what, lambda r: r.load)
    run.earlier = note
    return run


@contextlib.contextmanager
def publishing(role: str, tmp: Path, *args: str, trace: bool = False) -> Iterator[rigproc.Daemon]:
    """Like ``rigproc.running(role, ..., ready=False)`` but with telemetry on (no
    ``--no-telemetry``): the daemon publishes over Zenoh as the rig file says."""
    wd = tmp / f"{role}-telemetry"
    wd.mkdir(parents=True)
    argv = [
        sys.executable,
        "-m",
        "hil.cli",
        "--log-level",
        "INFO",
        role,
        "--interface",
        "socketcan",
        "--channel",
        "vcan0",
        "--ready-file",
        str(wd / "ready"),
        "--summary",
        str(wd / "summary.json"),
        *(["--trace", str(wd / "trace.npz")] if trace else []),
        *args,
    ]
    d = rigproc.Daemon(role, wd, argv, trace=trace)
    try:
        yield d
    finally:
        d.cleanup()


KILLED_RECORDER_FLUSH_S = 1.0  # wall: what the killed recorder loses at most


def start_recorder(tmp: Path, out: Path, *, standby: bool = False) -> rigproc.Daemon:
    """`hil record --out OUT --rig kiln` as a rigproc.Daemon (ready once subscribed);
    ``standby``: warm, waiting for SIGUSR1 (see :func:`release`)."""
    wd = tmp / f"recorder-{out.stem}"
    wd.mkdir(parents=True)
    argv = [
        sys.executable,
        "-m",
        "hil.cli",
        "--log-level",
        "INFO",
        "record",
        "--out",
        str(out),
        "--rig",
        RIG.rig.name,
        "--ready-file",
        str(wd / "ready"),
        "--flush-s",
        str(KILLED_RECORDER_FLUSH_S),
        *(["--standby"] if standby else []),
    ]
    return rigproc.Daemon("recorder", wd, argv, trace=False)


def release(d: rigproc.Daemon, timeout: float = rigproc.READY_TIMEOUT_S) -> None:
    """SIGUSR1 to a daemon started with --standby, once it says it stands by."""
    flag = d.ready_file.with_name(d.ready_file.name + ".standby")
    deadline = time.monotonic() + timeout
    while not flag.exists():
        assert d.alive() and time.monotonic() < deadline, f"no standby:\n{d.log_tail()}"
        time.sleep(0.05)
    d.signal(signal.SIGUSR1)


def wait_for_publisher(
    d: rigproc.Daemon, source: str, timeout: float = rigproc.READY_TIMEOUT_S
) -> None:
    """Until the recorder ``d`` has seen publisher ``source`` join (its events)."""
    deadline = time.monotonic() + timeout
    while not any(e["publisher"] == source and e["present"] for e in d.events("publisher")):
        assert d.alive() and time.monotonic() < deadline, f"no {source} joined:\n{d.log_tail()}"
        time.sleep(0.05)


def stop_recorder(rec: rigproc.Daemon) -> int:
    rec.signal(signal.SIGTERM)
    return rec.wait(rigproc.STOP_TIMEOUT_S)


@dataclass
class KillRun(DaemonRun):
    rec1: Path
    rec2: Path
    rec1_rc: int
    rec2_rc: int
    rec2_log: str
    kill_sim: float  # plant time at the recorder's SIGKILL (from the wall clock)
    restart_sim: float  # plant time when the second recorder was ready

    def starved(self) -> str | None:
        """Also: the replacement recorder (warm: its imports and rerun's blueprint code
        loaded before it stood by; ready 6-7 s wall after its release beside the daemons
        on a slow guest, 20-27 s before the blueprint was built ahead) ready too late to
        record the run's last 20 s."""
        why = super().starved()
        if why is None and self.restart_sim > rigproc.control_end(self.ctl, SPAN5) - 20:
            why = (
                f"the replacement recorder ready only at {self.restart_sim:.1f} s, "
                f"{self.restart_sim - self.kill_sim:.1f} s after the kill"
            )
        return why


@pytest.fixture(scope="module")
def kill_run(tmp_path_factory: pytest.TempPathFactory) -> KillRun:
    """Recorder, then emulator + controller (telemetry on, paper-set1, 60 s); the recorder
    SIGKILLed ~10 s (sim) into the control and a new one started into a second file."""
    need_vcan()
    base = tmp_path_factory.mktemp("reckill")
    return unstarved(lambda n: _kill_run(base / f"attempt{n}"), "recorder-kill run")


def _kill_run(tmp: Path) -> KillRun:
    tmp.mkdir()
    rec1_f, rec2_f = tmp / "first.rrd", tmp / "second.rrd"
    common = ("--scenario", "paper-set1", "--speed", str(SPEED))
    rec1 = start_recorder(tmp, rec1_f)
    # The replacement starts warm, on standby (its Python start-up in the single-CPU guest
    # is 15-25 s, under real-time daemons): released right after the kill.
    rec2 = start_recorder(tmp, rec2_f, standby=True)
    try:
        rec1.wait_ready()
        with (
            publishing("emulator", tmp, *common, trace=True) as emu,
            publishing("controller", tmp, *common, "--duration", str(SPAN5)) as ctl,
        ):
            emu.wait_ready()
            t0_wall = float(emu.ready_file.read_text())  # wall time of the plant's tick 0
            ctl.wait_ready()
            wait_for_publisher(rec1, "plant")
            time.sleep(KILL_AFTER_S)
            kill_wall = time.time()
            rec1_rc = rec1.kill()
            time.sleep(0.5)
            release(rec2)
            rec2.wait_ready()
            restart_wall = time.time()
            rc = ctl.wait(SPAN5 / SPEED + 120)
            assert rc == 0, f"controller exit {rc}:\n{ctl.log_tail()}"
            cs = ctl.summary()
            es = emu.stop()
            time.sleep(0.5)
            rec2_rc = stop_recorder(rec2)
            return KillRun(
                trace=emu.trace(),
                emu=es,
                ctl=cs,
                ctl_log=ctl.log_text(),
                ctl_events=ctl.events("state"),
                telemetry=emu.events("telemetry") + ctl.events("telemetry"),
                emu_log=emu.log_text(),
                rec1=rec1_f,
                rec2=rec2_f,
                rec1_rc=rec1_rc,
                rec2_rc=rec2_rc,
                rec2_log=rec2.log_text(),
                kill_sim=(kill_wall - t0_wall) * SPEED,
                restart_sim=(restart_wall - t0_wall) * SPEED,
                speed=SPEED,
                duration=SPAN5,
            )
    finally:
        rec1.cleanup()
        rec2.cleanup()


def check_controlled(run: DaemonRun, label: str, span: float) -> dict[str, Any]:
    """The loop controlled for ``span`` s as a closed loop must (the bounds of
    tests/vcan/test_rig.py's, which the paper-set1 run also meets against the offline
    model), and both daemons had their telemetry: opened, published, closed at the end."""
    tr = run.trace
    end = rigproc.control_end(run.ctl, span)
    window = (tr["t"] >= tr["control_start"]) & (tr["t"] <= end)  # while controlled
    m = trace_metrics(tr, "paper-set1", span, origin=rigproc.control_origin(run.ctl))
    why = f"{label}: {m}; {run.load}"
    assert run.ctl["state"] == "SAFE", why
    assert tr["t"][-1] >= end - rigproc.TRACE_END_SLACK_S, (
        f"emulator stopped early: trace ends at {tr['t'][-1]:.2f} s, the controller stopped "
        f"at {end:.2f} s (control_start {tr['control_start']:.2f} s); {why}"
    )
    assert np.all(tr["mode"][window] == PlantMode.RUNNING) and run.emu["interlocks"] == 0, why
    assert not m["diverged"], why
    # The bounds of tests/vcan/test_rig.py's closed loop (offline at 60 s: 0.03 K / 2 mK; on the
    # rig 0.06-0.4 K: at 60 s the overshoot's tail still decays, and overruns move it).
    assert m["dT1_final_error_K"] < 1.0 and m["dT2_final_error_K"] < 0.1, why
    # Both daemons had their telemetry (opened, published, closed at their end).
    keys = sorted(e["key"] for e in run.telemetry if e["published"] > 0)
    assert keys == [f"{RIG.rig.name}/controller", f"{RIG.rig.name}/plant"], (run.telemetry, why)
    return m


# Run vs run: the recorder-killed run (1x, 60 s) against the first 60 s of the no-peer run
# (paper-set1 at 2x; the metrics are in simulated time, which the speed-up does not
# change, only the share of overruns), with the tolerances of the HIL-vs-offline
# comparison in tests/support/closed_loop.py and for the same reasons: the controller's
# phase against the plant's tick, overruns and 1 mK quantisation differ from run to run
# by milliseconds.
RISE_TOL_S = 0.5
DT2_DEV_TOL_K = 0.05
# The heat at 60 s is on the transient's tail, where the law's gain turns a 0.1 K
# difference in the final error into 2-3 kW: measured 0.1-3 % between the recorder-killed
# run (6-10 % of its cycles skipped) and a no-peer run (0-1 %).
HEAT_TOL = 0.05


@pytest.mark.vcan
def test_no_zenoh_peer_the_daemons_still_control(set1_no_peer: DaemonRun) -> None:
    r = set1_no_peer
    m = check_controlled(r, "no Zenoh peer", r.duration)
    print(f"\nno Zenoh peer, {r.duration:g} s at {r.speed:g}x: {m}; {r.load}")


@pytest.mark.vcan
def test_recorder_killed_the_loop_is_unaffected(kill_run: KillRun, set1_no_peer: DaemonRun) -> None:
    k, no_peer = kill_run, set1_no_peer
    assert k.rec1_rc == -signal.SIGKILL
    assert 0 < k.kill_sim < k.trace["control_start"] + SPAN5 - 20, k.kill_sim
    m = check_controlled(k, "recorder killed", SPAN5)
    assert no_peer.duration >= SPAN5, no_peer.duration
    base = trace_metrics(
        no_peer.trace, "paper-set1", SPAN5, origin=rigproc.control_origin(no_peer.ctl)
    )
    diff = {key: m[key] - base[key] for key in closed_loop.KEYS}
    why = f"recorder killed - no recorder: {diff}; {k.load} / {no_peer.load}"
    print(
        f"\nrecorder SIGKILLed at t = {k.kill_sim:.1f} s (sim), restarted at "
        f"{k.restart_sim:.1f} s\n  {why}"
    )
    assert abs(diff["dT1_rise_time_s"]) <= RISE_TOL_S, why
    assert abs(diff["dT2_max_dev_K"]) <= DT2_DEV_TOL_K, why
    for ch in ("Tf1_final_W", "Tf2_final_W"):
        assert abs(diff[ch]) <= HEAT_TOL * abs(base[ch]), f"{ch}: {why}"


@pytest.mark.vcan
def test_restarted_recorder_resumes_recording(kill_run: KillRun, tmp_path: Path) -> None:
    k = kill_run
    v = rrd_verify(k.rec2)
    assert v.returncode == 0, v.stderr
    assert k.rec2_rc == 0, k.rec2_log[-2000:]  # nothing lost once it was running
    d = read_scalars(k.rec2, ["/plant/state/dT1", "/controller/state/state"])
    tp = d["/plant/state/dT1"][0]
    tc, st = d["/controller/state/state"]
    end = rigproc.control_end(k.ctl, SPAN5)
    # The killed file: it says it is partial (never renamed to its name), has no footer,
    # but what was flushed (every --flush-s) is there.
    killed = partial_path(k.rec1)
    assert killed.exists() and not k.rec1.exists(), sorted(p.name for p in k.rec1.parent.iterdir())
    fixed = tmp_path / "first-fixed.rrd"
    opt = subprocess.run(
        [str(RERUN), "rrd", "optimize", str(killed), "-o", str(fixed)],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=300,
    )
    first_last = math.nan
    if opt.returncode == 0 and fixed.exists():
        t1 = read_scalars(fixed, ["/plant/state/dT1"]).get("/plant/state/dT1")
        first_last = float(t1[0][-1]) if t1 is not None and t1[0].size else math.nan
    msg = (
        f"first recording (killed at {k.kill_sim:.2f} s): last plant sample "
        f"{first_last:.2f} s (rrd optimize exit {opt.returncode}); second (ready at "
        f"{k.restart_sim:.2f} s): plant samples {tp[0]:.2f}..{tp[-1]:.2f} s ({tp.size}), "
        f"controller RUNNING samples up to {tc[st == RUNNING][-1]:.2f} s; control ends "
        f"at {end:.2f} s; {k.load}"
    )
    print("\n" + msg)
    # Only samples from after the restart (the first file had the ones before) ...
    assert k.kill_sim < tp[0] <= k.restart_sim + 2.0, msg
    # ... up to the end of the run: the emulator ran past the controller's stop, and its
    # publishing ticks are in the file up to the last 2 (in flight when it was stopped,
    # as plant_state_check allows at the ends); then at the documented rate.
    pub = publishing_ticks(k.trace)
    assert k.trace["t"][-1] >= end - rigproc.TRACE_END_SLACK_S, msg
    assert tp[-1] >= pub[-3] - 1e-6 and tc[st == RUNNING][-1] >= end - 0.5, (
        f"last publishing ticks {pub[-3:]}; {msg}"
    )
    plant_state_check("plant/state (second file)", tp, k.trace, k.load)
    assert opt.returncode == 0, opt.stderr
    assert k.kill_sim - 4.0 <= first_last <= k.kill_sim + 0.5, msg
    assert first_last < tp[0], msg
    with contextlib.suppress(OSError):
        fixed.unlink()
