"""The built-in Python controller and the C reference controller side by side on vcan0.
A script, not a test.

    .venv/bin/hil sandbox -- .venv/bin/python benchmarks/bench_embedded.py   # UML guest
    .venv/bin/python benchmarks/bench_embedded.py                            # native vcan0

Options: ``--seconds`` (wall per run, default 8), ``--speeds`` (default 1,2),
``--search`` (also find the highest speed-up each sustains with < 1 % skipped cycles:
doubling from 1 while it holds, then one bisection step), ``--max-speed`` (default 64),
``--json FILE`` (``-``: stdout), ``--channel`` (default vcan0).

Each run: a plant and one controller at the same speed-up (the scenario's 100 Hz is
``100 * speed`` Hz wall): ``hil controller`` or ``kiln-ctrl``, with the rig's real-time
settings.  The plant of the ``--speeds`` runs is ``hil emulator`` (scenario paper-set1,
``--no-telemetry``, closed loop).  The plant of the ``--search`` runs is a small C frame
player replaying the plant's frames at the speed-up (15 PlantTemps frames with their
counters 0..14 and CRCs at the initial state, the status frames every tenth period, on
absolute deadlines): the Python emulator cannot send 100 Hz x speed beyond a few x in the
sandbox, the player costs a few µs a frame, so the limit found is the controller's.  A
third socket (``candump -L``, else a python-can socket in a separate process) keeps the
kernel receive timestamps of PlantTemps and HeatCmd, and
:func:`hil.analysis.wire.wire_timing` gives, over the controller's RUNNING commands:

- on-wire command jitter: |HeatCmd interval - period|, p50/p99/max;
- sensor-to-command latency: each HeatCmd since the newest PlantTemps before it;
- skipped cycles: the controller's own count (its summary's ``overruns``) and the
  wire's (intervals > 1.5 periods), as a share of the cycles;
- CPU per cycle: the cycle's compute time (wake to end of the cycle, p50/p99, from the
  controller's own summary: on one CPU at SCHED_FIFO that is its CPU time), and the
  process's CPU time over the window (``/proc/PID/task/*/schedstat``, else ``stat``)
  divided by the HeatCmd frames it sent in it -- in the UML guest the latter is
  sampled by the timer tick and only a rough figure.

The plant emulator is Python in every run: where it cannot keep up (its own skipped
ticks are printed), the figure says so rather than the controller's limit.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from loop_common import (  # a sibling module, not a package
    US,
    Receiver,
    have_socketcan,
    machine_info,
    print_machine,
    running_commands,
    stop_process,
    write_json_out,
)

from hil.analysis.wire import wire_timing
from hil.config.schema import load_rig, load_scenario
from hil.protocol.codec import Codec
from hil.rig.embedded import build, write_params

SCENARIO = "paper-set1"
CONTROLLERS = ("builtin", "embedded")
SKIP_LIMIT = 0.01
WARMUP_S = 1.0  # wall s after the first RUNNING command before the window opens


def _cpu_s(pid: int) -> float:
    """CPU time of a process and its threads (s): the scheduler's run time from
    ``/proc/PID/task/*/schedstat`` (ns), else utime + stime from ``/proc/PID/stat``
    (clock ticks: too coarse for a few seconds of a light process)."""
    tasks = list(Path(f"/proc/{pid}/task").glob("*/schedstat"))
    if tasks:
        total = 0
        for t in tasks:
            try:
                total += int(t.read_text().split()[0])
            except (OSError, ValueError, IndexError):
                continue
        if total:
            return total / 1e9
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _wait_file(path: Path, proc: subprocess.Popen[bytes], timeout: float) -> None:
    end = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None:
            raise RuntimeError(f"{proc.args} exited with {proc.returncode} before ready")
        if time.monotonic() > end:
            raise RuntimeError(f"{path.name} not written within {timeout:.0f} s")
        time.sleep(0.05)


def _summary(path: Path) -> dict[str, Any]:
    import json

    return json.loads(path.read_text()) if path.exists() else {}


class Candump:
    """Kernel receive timestamps of ``ids`` from can-utils' ``candump -L`` (C: cheap enough
    not to be the limit at thousands of frames per second on the guest's one CPU), with
    the interface of :class:`loop_common.Receiver`."""

    def __init__(self, channel: str, ids: list[int], keep_data: list[int] = ()) -> None:
        filt = ",".join(f"{i:03X}:7FF" for i in ids)
        self._out = tempfile.TemporaryFile()  # noqa: SIM115 (read back in stop())
        self._proc = subprocess.Popen(
            ["candump", "-L", f"{channel},{filt}"], stdout=self._out, stderr=subprocess.DEVNULL
        )
        time.sleep(0.3)
        self.ts = self.fid = np.zeros(0)
        self.data: list[bytes] = []

    def stop(self) -> None:
        self._proc.send_signal(signal.SIGINT)
        self._proc.wait(10)
        self._out.seek(0)
        ts, fid, data = [], [], []
        for line in self._out.read().decode(errors="replace").splitlines():
            parts = line.split()
            if len(parts) != 3 or "#" not in parts[2]:
                continue
            i, d = parts[2].split("#", 1)
            ts.append(float(parts[0].strip("()")))
            fid.append(int(i, 16))
            data.append(bytes.fromhex(d))
        self._out.close()
        self.ts, self.fid, self.data = np.asarray(ts), np.asarray(fid, dtype=np.int32), data

    def of(self, frame_id: int, t0: float = -np.inf, t1: float = np.inf) -> np.ndarray:
        sel = (self.fid == frame_id) & (self.ts >= t0) & (self.ts <= t1)
        return np.sort(self.ts[sel])


#: A periodic frame player in C for the search runs: each group of frames (one CAN ID)
#: goes out one frame per ``every`` periods, in turn, on absolute CLOCK_MONOTONIC
#: deadlines (no drift).  The kernel's BCM would cost nothing, but its timer runs 3-4 %
#: slow in the UML guest (10.37 ms for 10 ms), which no phase lock follows.
PLAYER_C = r"""
#define _GNU_SOURCE
#include <linux/can.h>
#include <linux/can/raw.h>
#include <net/if.h>
#include <sched.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>
static volatile sig_atomic_t stop;
static void on_sig(int s) { (void)s; stop = 1; }
int main(int argc, char **argv) {
    static struct can_frame fr[64];
    static int every[64], group[64];
    int n = 0, ng = 0, idx[16] = {0}, cnt[16] = {0}, first[16];
    unsigned id, e; char hex[17]; FILE *f = fopen(argv[3], "r");
    double period = atof(argv[2]);
    struct sockaddr_can a; struct ifreq ifr; struct timespec t;
    int s = socket(PF_CAN, SOCK_RAW, CAN_RAW);
    struct can_filter none = {0x7FF, 0x7FF};
    setsockopt(s, SOL_CAN_RAW, CAN_RAW_FILTER, &none, sizeof none);
    memset(&ifr, 0, sizeof ifr); strncpy(ifr.ifr_name, argv[1], IFNAMSIZ - 1);
    ioctl(s, SIOCGIFINDEX, &ifr);
    memset(&a, 0, sizeof a); a.can_family = AF_CAN; a.can_ifindex = ifr.ifr_ifindex;
    bind(s, (struct sockaddr *)&a, sizeof a);
    while (n < 64 && fscanf(f, "%u %x %16s", &e, &id, hex) == 3) {
        int g, i;
        for (g = 0; g < ng && fr[first[g]].can_id != id; g++) {}
        if (g == ng) { first[ng++] = n; }
        fr[n].can_id = id; fr[n].can_dlc = 8; every[n] = (int)e; group[n] = g;
        for (i = 0; i < 8; i++) {
            unsigned b;
            sscanf(hex + 2 * i, "%2x", &b);
            fr[n].data[i] = (unsigned char)b;
        }
        cnt[g]++; n++;
    }
    struct sched_param sp = {20};  /* as the rig's emulator (rig.toml [realtime]) */
    sched_setscheduler(0, SCHED_FIFO, &sp);
    signal(SIGTERM, on_sig); signal(SIGINT, on_sig);
    clock_gettime(CLOCK_MONOTONIC, &t);
    for (long k = 0; !stop; k++) {
        int g;
        for (g = 0; g < ng; g++) {
            int j = first[g] + idx[g];
            if (k % every[j] == 0) {
                (void)!write(s, &fr[j], sizeof fr[j]);
                idx[g] = (idx[g] + 1) % cnt[g];
            }
        }
        t.tv_nsec += (long)(period * 1e9);
        while (t.tv_nsec >= 1000000000L) { t.tv_nsec -= 1000000000L; t.tv_sec++; }
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &t, NULL);
    }
    (void)group;
    return 0;
}
"""


def player(workdir: Path) -> Path:
    """The frame player, compiled once into ``workdir``."""
    exe = workdir / "frame-player"
    if not exe.exists():
        src = workdir / "frame-player.c"
        src.write_text(PLAYER_C)
        subprocess.run(["gcc", "-O2", "-o", str(exe), str(src)], check=True)
    return exe


class PlayedPlant:
    """The plant's cyclic frames from the frame player (see the module docstring)."""

    def __init__(self, channel: str, speed: float, codec: Codec, workdir: Path) -> None:
        sc = load_scenario(SCENARIO)
        period = 1.0 / sc.design.rate_hz / speed
        x1, x2 = sc.initial.dT1, sc.initial.dT2
        frames = {
            "PlantTemps": (1, dict(SensorStatus=0, dT1=x1, dT2=x2)),
            "PlantStatus": (10, dict(PlantMode=1, Tf1_act=0.0, Tf2_act=0.0)),
            "PlantClock": (10, dict(ClockFlags=0, SimTime=1.0, RxRejected=0)),
            "PlantSession": (10, dict(SessionFlags=0, ControlStart=0.0)),
        }
        lines = []
        for name, (every, sigs) in frames.items():
            enc = codec.encoder(name)
            for _ in range(15):  # counters 0..14
                m = enc.encode(**sigs)
                lines.append(f"{every} {m.arbitration_id:X} {bytes(m.data).hex()}")
        table = workdir / f"plant-{speed:g}.frames"
        table.write_text("\n".join(lines) + "\n")
        self.proc = subprocess.Popen([str(player(workdir)), channel, repr(period), str(table)])

    def stop(self) -> None:
        stop_process(self.proc)


def one_run(
    kind: str,
    speed: float,
    seconds: float,
    channel: str,
    workdir: Path,
    codec: Codec,
    *,
    plant: str = "emulator",
) -> dict[str, Any]:
    hil = Path(sys.executable).with_name("hil")
    hil_cmd = [str(hil)] if hil.exists() else [sys.executable, "-m", "hil.cli"]
    d = workdir / f"{kind}-{speed:g}-{plant}"
    d.mkdir(parents=True, exist_ok=True)
    common = ["--scenario", SCENARIO, "--speed", f"{speed:g}", "--channel", channel]

    def files(name: str) -> list[str]:  # the ready file and the summary of process ``name``
        return ["--ready-file", str(d / f"{name}.ready"), "--summary", str(d / f"{name}.json")]

    quiet = [*hil_cmd, "--log-level", "WARNING"]
    emu_cmd = [*quiet, "emulator", "--no-telemetry", *common, *files("emu")]
    if kind == "builtin":
        ctl_cmd = [*quiet, "controller", "--no-telemetry", *common, *files("ctl")]
    else:
        params = write_params(load_scenario(SCENARIO), load_rig(), d / "embedded.params")
        ctl_cmd = [str(build().program), "--params", str(params), *common[2:], *files("ctl")]
    temps_id, heat_id = codec.frame_id("PlantTemps"), codec.frame_id("HeatCmd")
    listener = Candump if shutil.which("candump") else Receiver
    rx = listener(channel, [temps_id, heat_id], keep_data=[heat_id])
    with open(d / "emu.log", "w") as emu_log, open(d / "ctl.log", "w") as ctl_log:
        emu: Any = None
        if plant == "emulator":
            emu = subprocess.Popen(emu_cmd, stdout=emu_log, stderr=subprocess.STDOUT)
        else:
            emu = PlayedPlant(channel, speed, codec, workdir)
        ctl = None
        try:
            if plant == "emulator":
                _wait_file(d / "emu.ready", emu, 90)
            ctl = subprocess.Popen(ctl_cmd, stdout=ctl_log, stderr=subprocess.STDOUT)
            _wait_file(d / "ctl.ready", ctl, 90)
            # the takeover and the E2E start-up, then the window
            time.sleep(WARMUP_S + 0.5)
            cpu0, w0 = _cpu_s(ctl.pid), time.time()
            time.sleep(seconds)
            cpu1, w1 = _cpu_s(ctl.pid), time.time()
        finally:
            if ctl is not None:
                stop_process(ctl)
            if plant == "emulator":
                stop_process(emu)
            else:
                emu.stop()
            rx.stop()
    cs, es = _summary(d / "ctl.json"), _summary(d / "emu.json")
    th = running_commands(rx, codec, heat_id)
    th = th[(th >= w0) & (th <= w1)]
    period = 1.0 / load_scenario(SCENARIO).design.rate_hz / speed
    wt = wire_timing(th, rx.of(temps_id), period_s=period, window=(w0, w1))
    cycles = int(cs.get("cycles", 0))
    overruns = int(cs.get("overruns", 0))
    emu_skip = es.get("overruns", 0) / max(1, es.get("overruns", 0) + es.get("cycles", 0))
    expected = (w1 - w0) / period
    return {
        "controller": kind,
        "plant": plant,
        "speed": speed,
        "rate_hz_wall": 1.0 / period,
        "window_s": w1 - w0,
        "commands": wt.commands,
        "expected_commands": expected,
        "jitter_us": _spread(wt.jitter),
        "latency_us": _spread(wt.latency),
        "skipped_own": overruns / max(1, overruns + cycles),
        "skipped_wire": wt.skipped / max(1.0, expected),
        "missing_commands": max(0.0, 1.0 - wt.commands / max(1.0, expected)),
        "cpu_us_per_cycle": (cpu1 - cpu0) / max(1, wt.commands) * US,
        "cpu_share": (cpu1 - cpu0) / (w1 - w0),
        "emulator_skipped": emu_skip,
        "own_latency_us": [
            cs.get(f"latency_{q}", float("nan")) * US for q in ("p50", "p99", "max")
        ],
        "compute_us": [cs.get(f"compute_{q}", float("nan")) * US for q in ("p50", "p99", "max")],
    }


def _spread(sp: Any) -> list[float]:
    return [float("nan") if v is None else v * US for v in (sp.p50, sp.p99, sp.max)]


def sustained(r: dict[str, Any]) -> bool:
    """< 1 % of the cycles skipped: by its own count, and commands missing on the wire.
    (The wire's ``skipped`` also counts a wake late by half a period, whose cycle is not
    lost: it is shown, not used here.)"""
    return max(r["skipped_own"], r["missing_commands"]) < SKIP_LIMIT


def search(
    kind: str, seconds: float, channel: str, workdir: Path, codec: Codec, max_speed: float
) -> tuple[float, list[dict[str, Any]]]:
    """The highest speed-up with < 1 % skipped: doubling from 1, then one bisection."""
    runs = []
    good, bad = 0.0, None  # 0: not even 1x
    s = 1.0
    while s <= max_speed:
        r = one_run(kind, s, seconds, channel, workdir, codec, plant="player")
        runs.append(r)
        _print(r)
        if not sustained(r):
            bad = s
            break
        good = s
        s *= 2
    if bad is not None:
        mid = round((max(good, 0.5 * bad) + bad) / 2, 2)
        r = one_run(kind, mid, seconds, channel, workdir, codec, plant="player")
        runs.append(r)
        _print(r)
        if sustained(r):
            good = mid
    return good, runs


def _f3(v: list[float]) -> str:
    return "/".join(f"{x:.0f}" for x in v)


HEADER = (
    f"{'controller':>10} {'plant':>8} {'speed':>6} {'Hz':>6} {'jitter p50/p99/max us':>22} "
    f"{'latency p50/p99/max us':>23} {'skip own':>8} {'wire':>6} {'compute us':>14} "
    f"{'CPU us/cyc':>10} "
    f"{'CPU %':>6} {'emu skip':>8}"
)


def _print(r: dict[str, Any]) -> None:
    print(
        f"{r['controller']:>10} {r['plant']:>8} {r['speed']:>6g} {r['rate_hz_wall']:>6.0f} "
        f"{_f3(r['jitter_us']):>22} {_f3(r['latency_us']):>23} "
        f"{r['skipped_own']:>8.2%} {r['skipped_wire']:>6.2%} {_f3(r['compute_us'][:2]):>14} "
        f"{r['cpu_us_per_cycle']:>10.0f} "
        f"{r['cpu_share']:>6.1%} {r['emulator_skipped']:>8.2%}",
        flush=True,
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=8.0, help="wall s per run (default 8)")
    ap.add_argument("--speeds", default="1,2", help="speed-ups, comma-separated (default 1,2)")
    ap.add_argument("--search", action="store_true", help="find the highest sustained speed")
    ap.add_argument("--max-speed", type=float, default=64.0)
    ap.add_argument("--channel", default="vcan0")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    if not have_socketcan(args.channel, "bench_embedded.py"):
        return 1
    codec = Codec()
    info = machine_info(f"socketcan {args.channel}")
    print_machine(info)
    build()
    speeds = [float(s) for s in args.speeds.split(",") if s.strip()]
    out: dict[str, Any] = {"machine": info, "runs": [], "sustained": {}}
    print(HEADER)
    with tempfile.TemporaryDirectory(prefix="bench-embedded-") as tmp:
        for s in speeds:
            for kind in CONTROLLERS:
                r = one_run(kind, s, args.seconds, args.channel, Path(tmp), codec)
                out["runs"].append(r)
                _print(r)
        if args.search:
            for kind in CONTROLLERS:
                best, runs = search(
                    kind, args.seconds, args.channel, Path(tmp), codec, args.max_speed
                )
                out["runs"] += runs
                out["sustained"][kind] = best
            b, e = out["sustained"]["builtin"], out["sustained"]["embedded"]
            print(
                f"\nhighest speed-up with < 1 % skipped cycles: builtin {b:g}x, embedded {e:g}x"
                f" (ratio {e / b if b else float('inf'):.1f}); capped at --max-speed "
                f"{args.max_speed:g}; 0 = not even 1x"
            )
    write_json_out(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
