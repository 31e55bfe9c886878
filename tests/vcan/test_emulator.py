"""The plant emulator daemon on a real SocketCAN vcan0, seen with can-utils and cantools.

Runs inside ``hil sandbox`` (one slow CPU: a CAN send ~130 µs, a process spawn
~0.2 s), so the emulator runs at --speed 4 at most and the runs are short.  Every
assertion is on behaviour; time figures only get generous, stated tolerances.
"""

from __future__ import annotations

import ctypes
import itertools
import os
import random
import re
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from hil.analysis import build
from hil.config.schema import load_rig, load_scenario
from hil.protocol.codec import Codec
from hil.protocol.enums import CtrlState, PlantMode
from hil.resources import DBC_PATH
from hil.studies import campaign
from plant_emulator.model.kiln import Coeffs, steady_state_input
from tests.support import rigproc

pytestmark = pytest.mark.vcan

CODEC = Codec()
RIG = load_rig()
SC = load_scenario("paper-set2")  # the emulator's default scenario: starts at (500, 700) K
STEP = RIG.emulator.step_s
WATCHDOG = RIG.emulator.watchdog_timeout_s
HOLD = steady_state_input(Coeffs.of(build.kiln_params(SC)), SC.initial.dT1, SC.initial.dT2)
#: Margin on the watchdog trip, simulated s: the trip is checked once per tick and
#: PlantStatus goes out every 0.1 s; overruns on the shared single-CPU guest can delay
#: a tick further.  0.35 s is generous against all three.
TRIP_MARGIN_S = 0.35


def _sysfs_tx_packets(channel: str) -> int:
    return int(Path(f"/sys/class/net/{channel}/statistics/tx_packets").read_text())


Recorder = rigproc.BusRecorder


# ----------------------------------------------------------------------------- candump


SIG = re.compile(r"(\w+): (-?[\d.]+|\w+)")


def test_candump_decodes_with_cantools_and_temps_arrive_at_their_cycle_time(
    tmp_path: Path, vcan_channel: str
) -> None:
    speed = 4.0
    with rigproc.running("emulator", tmp_path, "--speed", str(speed), channel=vcan_channel) as emu:
        # `candump -L` is the log format cantools' logreader reads (CandumpDefaultLogPattern):
        # "(1797077089.940372) vcan0 100#6400C02709400D03", kernel receive timestamps.
        dump = subprocess.run(
            ["candump", "-L", "-n", "1000", vcan_channel],
            capture_output=True,
            text=True,
            timeout=60,
            check=True,
        ).stdout
        summary = emu.stop()
    assert summary["mode"] == "HOLDING"
    (tmp_path / "candump.log").write_text(dump)
    decoded = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "-s", str(DBC_PATH)],
        input=dump,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout
    lines = decoded.splitlines()
    assert len(lines) == 1000
    temps: list[tuple[float, dict[str, str]]] = []
    status: list[tuple[float, dict[str, str]]] = []
    for line in lines:
        m = re.match(r"\((\d+\.\d+)\) \S+ ([0-9A-F]{3})#[0-9A-F]* :: (\w+)\((.*)\)$", line)
        assert m, f"not decoded by cantools: {line!r}"
        fields = dict(SIG.findall(m.group(4)))
        if m.group(3) == "PlantTemps":
            temps.append((float(m.group(1)), fields))
        elif m.group(3) == "PlantStatus":
            status.append((float(m.group(1)), fields))
        else:
            assert m.group(3) in ("PlantClock", "PlantSession"), line
    assert len(temps) > 700 and len(status) > 50
    # The initial state, held: 500 / 700 K above ambient (1 mK resolution on the bus).
    for _, f in temps:
        assert f["SensorStatus"] == "ok"
        assert abs(float(f["dT1"]) - SC.initial.dT1) < 0.01
        assert abs(float(f["dT2"]) - SC.initial.dT2) < 0.01
    for _, f in status:
        assert f["PlantMode"] == "holding"
        assert abs(float(f["Tf1_act"]) - HOLD[0]) < 1.0
        assert abs(float(f["Tf2_act"]) - HOLD[1]) < 1.0
    # Cycle times: the DBC's, in simulated seconds, divided by the speed; median ±20 %.
    for frames, name in ((temps, "PlantTemps"), (status, "PlantStatus")):
        expected = CODEC.frame(name).cycle_time_s / speed
        med = float(np.median(np.diff([ts for ts, _ in frames])))
        assert abs(med - expected) <= 0.2 * expected, (
            f"{name}: median interval {1e3 * med:.2f} ms, expected {1e3 * expected:.2f} ms"
        )


# ----------------------------------------------------------------------------- cansend


def test_cansend_heatcmd_moves_the_delivered_heat_then_the_watchdog_cuts_it(
    tmp_path: Path, vcan_channel: str
) -> None:
    # Speed 1: each cansend is a process spawn (~0.2 s in the guest), well inside the
    # 1 s watchdog only at real time.
    speed = 1.0
    target = (200000.0, 30000.0)
    last = (200000.5, 30000.5)  # the last command is distinct, to find it in the trace
    n = 6
    enc = CODEC.encoder("HeatCmd")
    frames = [
        enc.encode(CtrlState=CtrlState.RUNNING, Tf1_cmd=u[0], Tf2_cmd=u[1]).data
        for u in [target] * (n - 1) + [last]
    ]
    assert [f[1] & 0x0F for f in frames] == list(range(n))  # incrementing counters
    with rigproc.running(
        "emulator", tmp_path, "--speed", str(speed), trace=True, channel=vcan_channel
    ) as emu:
        rec = Recorder(vcan_channel, ("PlantStatus", "HeatCmd"))
        try:
            time.sleep(0.3)
            for data in frames:
                subprocess.run(
                    ["cansend", vcan_channel, f"110#{data.hex().upper()}"], check=True, timeout=30
                )
            time.sleep(WATCHDOG + 1.5)
            summary = emu.stop()
        finally:
            rec.close()
    tr = emu.trace()
    t, u1, u2, mode, w1 = tr["t"], tr["u1"], tr["u2"], tr["mode"], tr["w1"]
    # The first two confirm the sequence (the E2E state machine's start-up): not used.
    assert (summary["rx_ok"], summary["rx_ignored"]) == (n - 2, 2)
    assert summary["rx_bad_crc"] == summary["rx_bad_counter"] == 0

    cmds = rec.decoded("HeatCmd")
    assert len(cmds) == n
    gaps = np.diff([ts for ts, _ in cmds]) * speed
    assert gaps.max() < WATCHDOG, f"cansend too slow to keep the watchdog fed: {gaps}"

    # The commands were applied as sent and the delivered heat moved towards them.
    running = np.flatnonzero(mode == PlantMode.RUNNING)
    assert running.size
    assert set(zip(u1[running], u2[running], strict=True)) == {target, last}
    i0, i1 = running[0], running[-1]
    assert w1[i1] - w1[i0] > 10000.0, "Tf1 should rise towards the 200 kW command"
    st = rec.decoded("PlantStatus")
    run_st = [s for _, s in st if s["PlantMode"] == PlantMode.RUNNING]
    assert run_st and max(s["Tf1_act"] for s in run_st) > HOLD[0] + 10000.0
    tf1 = [s["Tf1_act"] for s in run_st]
    assert all(b >= a for a, b in itertools.pairwise(tf1)), "Tf1_act rises monotonically"

    # Commands stopped: the watchdog trips one timeout after the last one ...
    t_last = t[np.flatnonzero((u1 == last[0]) & (u2 == last[1]))[0]]
    t_trip = t[np.flatnonzero(mode == PlantMode.WATCHDOG_TRIPPED)[0]]
    assert WATCHDOG - STEP <= t_trip - t_last <= WATCHDOG + TRIP_MARGIN_S
    after = t >= t_trip
    assert np.all(u1[after] == 0) and np.all(u2[after] == 0)
    assert summary["watchdog_trips"] == 1 and summary["mode"] == "WATCHDOG_TRIPPED"
    # ... and its events say so: the mode changes, and how long it went without a command.
    assert [(e["from"], e["to"]) for e in emu.events("mode")] == [
        ("HOLDING", "RUNNING"),
        ("RUNNING", "WATCHDOG_TRIPPED"),
    ]
    (ev,) = emu.events("watchdog_trip")
    assert ev["source"] == "emulator" and ev["t"] == pytest.approx(t_trip, abs=1e-6)
    assert WATCHDOG < ev["silent_s"] <= WATCHDOG + TRIP_MARGIN_S
    # ... and the bus says so: PlantMode 2, delivered heat decaying.
    first_trip = next(ts for ts, s in st if s["PlantMode"] == PlantMode.WATCHDOG_TRIPPED)
    seen = (first_trip - cmds[-1][0]) * speed
    assert seen <= WATCHDOG + TRIP_MARGIN_S, f"PlantMode 2 seen {seen:.3f} s after the last cmd"
    tripped = [s["Tf1_act"] for ts, s in st if ts >= first_trip]
    assert all(s["PlantMode"] == PlantMode.WATCHDOG_TRIPPED for ts, s in st if ts >= first_trip)
    assert len(tripped) >= 5 and tripped[-1] < tripped[0]
    print(
        f"\nwatchdog: trip {t_trip - t_last:.3f} s (trace) / {seen:.3f} s (bus) after the "
        f"last command; timeout {WATCHDOG} s"
    )


# ----------------------------------------------------------------------------- fuzz


SO_MEMINFO = 55  # getsockopt(SOL_SOCKET): u32[] SK_MEMINFO_*; [0] rmem_alloc, [8] drops
SK_MEMINFO_RMEM_ALLOC, SK_MEMINFO_DROPS = 0, 8
SYS_PIDFD_GETFD = 438


def can_socket_of(pid: int) -> socket.socket | None:
    """A duplicate of process ``pid``'s CAN socket (pidfd_getfd), to read its kernel
    receive-queue statistics (SO_MEMINFO); None if the kernel does not allow it."""
    libc = ctypes.CDLL(None, use_errno=True)
    try:
        pidfd = os.pidfd_open(pid)
    except OSError:
        return None
    try:
        for name in os.listdir(f"/proc/{pid}/fd"):
            try:
                if not os.readlink(f"/proc/{pid}/fd/{name}").startswith("socket:"):
                    continue
            except OSError:
                continue
            fd = libc.syscall(SYS_PIDFD_GETFD, pidfd, int(name), 0)
            if fd < 0:
                return None
            s = socket.socket(fileno=fd)
            if s.getsockopt(socket.SOL_SOCKET, socket.SO_DOMAIN) == socket.AF_CAN:
                return s
            s.close()
    finally:
        os.close(pidfd)
    return None


def meminfo(s: socket.socket) -> tuple[int, ...]:
    raw = s.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, 4 * 9)
    return struct.unpack(f"{len(raw) // 4}I", raw)


def crafted_frames(rng: random.Random, n: int) -> list[can.Message]:
    """Frames aimed at what the emulator receives and at other IDs, none of them a valid
    command from a running controller: the campaign's generator (one definition)."""
    return campaign.crafted_frames(CODEC, rng, n)


def test_fuzzed_bus_never_applies_a_command_and_every_frame_is_accounted_for(
    tmp_path: Path, vcan_channel: str
) -> None:
    speed = 4.0
    rng = random.Random(20240611)
    tx0 = _sysfs_tx_packets(vcan_channel)
    # cangen: classic frames, random 11-bit IDs (in and out of the DBC), random DLC
    # 0..8, random data, no gap; -p polls on ENOBUFS so exactly -n frames go out.
    # Extended and remote frames too.  (No CAN FD: the emulator's socket is classic
    # and the kernel does not hand it FD frames at all.)
    cangen = [
        ["-I", "r", "-L", "r", "-D", "r", "-n", "20000"],
        ["-e", "-I", "r", "-L", "r", "-D", "r", "-n", "2000"],
        ["-R", "-I", "r", "-L", "r", "-n", "1000"],
    ]
    n_cangen = sum(int(a[a.index("-n") + 1]) for a in cangen)
    flood = crafted_frames(rng, 2000)
    paced = crafted_frames(rng, 1500)
    with rigproc.running(
        "emulator", tmp_path, "--speed", str(speed), trace=True, channel=vcan_channel
    ) as emu:
        sock = can_socket_of(emu.pid)
        mem = (lambda: meminfo(sock)) if sock else (lambda: (0,) * 9)
        drops0 = mem()[SK_MEMINFO_DROPS]
        t0 = time.monotonic()
        # Phase 1, flood: as fast as the bus takes (the emulator cannot keep up: its
        # socket's receive buffer overflows and the kernel drops; counted below).
        for args in cangen:
            subprocess.run(
                ["cangen", vcan_channel, "-g", "0", "-p", "10", *args], check=True, timeout=120
            )
        sent_py = 0
        with can.Bus(
            interface="socketcan",
            channel=vcan_channel,
            can_filters=[{"can_id": 0x7FF, "can_mask": 0x7FF, "extended": True}],
        ) as bus:
            for msg in flood:
                try:
                    bus.send(msg, timeout=1.0)
                    sent_py += 1
                except can.CanError:
                    pass
            drops1 = mem()[SK_MEMINFO_DROPS] - drops0
            # Phase 2, paced by the receiver: wait while the emulator's receive queue is
            # over half its buffer, so every crafted frame reaches its checks.
            rcvbuf = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) if sock else 0
            for msg in paced:
                while sock is not None and mem()[SK_MEMINFO_RMEM_ALLOC] > rcvbuf // 2:
                    time.sleep(0.001)
                try:
                    bus.send(msg, timeout=1.0)
                    sent_py += 1
                except can.CanError:
                    pass
        fuzz_wall = time.monotonic() - t0
        assert emu.alive(), f"emulator died under fuzzing:\n{emu.log_tail()}"
        deadline = time.monotonic() + 30
        while mem()[SK_MEMINFO_RMEM_ALLOC] and time.monotonic() < deadline:
            time.sleep(0.05)  # let the emulator drain its receive queue
        time.sleep(0.5)
        drops = mem()[SK_MEMINFO_DROPS] - drops0
        if sock is not None:
            sock.close()
        summary = emu.stop()  # exit 143 checked by stop()
    tx1 = _sysfs_tx_packets(vcan_channel)
    sent = n_cangen + sent_py
    # Everything sent is on vcan0: the emulator's own frames plus the fuzzer's.
    assert tx1 - tx0 == summary["tx_frames"] + sent
    keys = (
        "rx_ok",
        "rx_ignored",
        "rx_bad_crc",
        "rx_bad_counter",
        "rx_bad_length",
        "rx_out_of_range",
        "rx_unknown",
        "rx_other",
    )
    counted = sum(summary[k] for k in keys)
    report = (
        f"sent {sent} ({n_cangen} cangen + {sent_py} crafted) in {fuzz_wall:.1f} s; "
        f"emulator counted {counted} ({', '.join(f'{k}={summary[k]}' for k in keys)}); "
        f"kernel dropped {drops} at its socket (receive buffer full), {drops1} of "
        f"them in the flood phase"
        + ("" if sock else " [drops not measurable: pidfd_getfd refused]")
    )
    print("\n" + report)
    assert counted + drops == sent, report
    if sock is not None:
        assert drops == drops1, "no drop while the sender waits on the receiver's queue"
        # So each kind of crafted frame reached the checks, many times over.  (Not
        # rx_ok and rx_out_of_range: in a random stream the E2E state machine rejects
        # nearly every frame before the range check; their exact counts are in
        # tests/host/test_emulator_virtual.py.)
        for k in (
            "rx_bad_crc",
            "rx_bad_counter",
            "rx_bad_length",
            "rx_ignored",
            "rx_unknown",
        ):
            assert summary[k] >= 10, (k, report)
    assert summary["rx_other"] == 0, summary["last_reject"]  # no internal/bus errors
    # Not one command applied: no valid frame came from a running controller.
    tr = emu.trace()
    assert summary["control_start"] is None and summary["watchdog_trips"] == 0
    assert np.all(tr["mode"] == PlantMode.HOLDING)
    assert np.all(tr["u1"] == HOLD[0]) and np.all(tr["u2"] == HOLD[1])
    assert summary["mode"] == "HOLDING"
