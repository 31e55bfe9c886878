"""What the loop benchmarks share: sample statistics, the machine they ran on, a receive
socket in a process of its own, and their options and JSON output.  A module of
``benchmarks/``, imported by its scripts (bench_loop_senders.py, bench_loop_latency.py,
bench_loop_host.py), not a script.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import multiprocessing as mp
import os
import platform
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

from hil.runtime.host import in_guest

OURS_NAME = "HeatCmd"  # ID 0x110
BCM_ID = 0x7E0  # not in the DBC: keeps the two senders apart on the receive side
UNUSED_ID = 0x7FF  # the sender sockets' receive filter (they read nothing)
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
RCVBUF = 8 << 20
DRAIN_S = 0.02  # the receiver process wakes this often and drains its socket

US = 1e6


# ----------------------------------------------------------------------------- stats


class Samples:
    """Stands in for the loop's ``RollingStats`` (same ``add``): keeps every sample."""

    def __init__(self) -> None:
        self.x: list[float] = []
        self.add = self.x.append

    def array(self) -> np.ndarray:
        return np.asarray(self.x, dtype=float)


def pct(x: np.ndarray | list[float], scale: float = US) -> dict[str, float]:
    """p50/p99/max (scaled, default to µs); NaNs when empty."""
    a = np.asarray(x, dtype=float)
    if a.size == 0:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan, "n": 0}
    p50, p99 = np.percentile(a, [50, 99])
    return {
        "p50": float(p50) * scale,
        "p99": float(p99) * scale,
        "max": float(a.max()) * scale,
        "n": int(a.size),
    }


def fmt3(d: dict[str, float] | None, width: int = 21) -> str:
    if not d or d.get("n", 1) == 0 or not math.isfinite(d.get("p50", math.nan)):
        return f"{'-':>{width}}"
    return f"{d['p50']:.0f}/{d['p99']:.0f}/{d['max']:.0f}".rjust(width)


# ----------------------------------------------------------------------------- machine


def _read(path: str) -> str:
    try:
        return Path(path).read_text().strip()
    except OSError:
        return "?"


def clock_cost_us(n: int = 20_000) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        time.monotonic()
    return (time.perf_counter() - t0) / n * US


def machine_info(bus_desc: str) -> dict[str, object]:
    return {
        "kernel": platform.release(),
        "uml_guest": in_guest(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "affinity": sorted(os.sched_getaffinity(0)),
        "loadavg": _read("/proc/loadavg"),
        "clocksource": _read("/sys/devices/system/clocksource/clocksource0/current_clocksource"),
        "timer_slack_ns": _read("/proc/self/timerslack_ns"),
        "monotonic_call_us": round(clock_cost_us(), 2),
        "python": platform.python_version(),
        "python_can": can.__version__,
        "bus": bus_desc,
    }


def print_machine(info: dict[str, object]) -> None:
    where = (
        "inside the UML guest (KILN_HIL_SANDBOX=1)"
        if info["uml_guest"]
        else "natively (not in the UML guest)"
    )
    print(
        f"machine: Linux {info['kernel']} ({info['machine']}), {where}; "
        f"CPUs {info['cpus']} (affinity {info['affinity']}); loadavg {info['loadavg']}"
    )
    print(
        f"         clocksource {info['clocksource']}, timer slack {info['timer_slack_ns']} ns, "
        f"time.monotonic() {info['monotonic_call_us']} µs/call; Python {info['python']}, "
        f"python-can {info['python_can']}; bus {info['bus']}"
    )


# ----------------------------------------------------------------------------- receiver


def _rx_worker(channel: str, ids: list[int], conn: object, keep_data: list[int]) -> None:
    """A separate process: one python-can socketcan socket, drained every DRAIN_S."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    bus = can.Bus(
        interface="socketcan",
        channel=channel,
        can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids],
    )
    sock = bus.socket
    for opt in (SO_RCVBUFFORCE, socket.SO_RCVBUF):
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, opt, RCVBUF)
            break
    rcvbuf = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    ts: list[float] = []
    fid: list[int] = []
    data: list[bytes] = []
    conn.send(("ready", rcvbuf))  # type: ignore[attr-defined]
    keep = set(keep_data)

    def drain() -> None:
        while True:
            m = bus.recv(timeout=0.0)
            if m is None:
                return
            ts.append(m.timestamp)
            fid.append(m.arbitration_id)
            data.append(bytes(m.data) if m.arbitration_id in keep else b"")

    try:
        while not conn.poll():  # type: ignore[attr-defined]
            time.sleep(DRAIN_S)
            drain()
        conn.recv()  # type: ignore[attr-defined]
        drain()
        conn.send((np.asarray(ts), np.asarray(fid, dtype=np.int32), data))  # type: ignore[attr-defined]
    finally:
        bus.shutdown()


class Receiver:
    """Kernel receive timestamps of ``ids`` on ``channel``, from a separate process."""

    def __init__(self, channel: str, ids: list[int], keep_data: list[int] = ()) -> None:
        ctx = mp.get_context("fork")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_rx_worker, args=(channel, ids, child, list(keep_data)), daemon=True
        )
        self._proc.start()
        if not self._conn.poll(30):
            raise RuntimeError("receiver process did not start")
        _, self.rcvbuf = self._conn.recv()
        self.ts = self.fid = np.zeros(0)
        self.data: list[bytes] = []

    def stop(self) -> None:
        self._conn.send("stop")
        self.ts, self.fid, self.data = self._conn.recv()
        self._proc.join(10)

    def of(self, frame_id: int, t0: float = -math.inf, t1: float = math.inf) -> np.ndarray:
        sel = (self.fid == frame_id) & (self.ts >= t0) & (self.ts <= t1)
        return np.sort(self.ts[sel])


def running_commands(rx: Any, codec: Any, heat_id: int) -> np.ndarray:
    """The kernel receive times (sorted) of the HeatCmd frames ``rx`` kept the data of
    whose CtrlState is RUNNING, decoded with the codec's passive tap (not from an
    assumed layout)."""
    hsel = np.flatnonzero(rx.fid == heat_id)
    running = np.array(
        [
            codec.decode_unchecked(
                can.Message(arbitration_id=heat_id, is_extended_id=False, dlc=8, data=rx.data[i])
            ).signals["CtrlState"]
            == 1
            for i in hsel
        ],
        dtype=bool,
    )
    return np.sort(rx.ts[hsel][running]) if running.size else np.zeros(0)


def stop_process(
    proc: subprocess.Popen[bytes], sig: int = signal.SIGTERM, timeout: float = 20.0
) -> int:
    """Stop ``proc`` with ``sig``, killed after ``timeout`` s; its exit status."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


# ----------------------------------------------------------------------------- options and output


def parse_rates(text: str) -> list[float]:
    rates = [float(x) for x in text.split(",") if x.strip()]
    if not rates or any(not r > 0 for r in rates):
        raise argparse.ArgumentTypeError("rates must be positive numbers, e.g. 100,1000")
    return rates


def base_parser(doc: str, *, seconds: float, seconds_help: str) -> argparse.ArgumentParser:
    """The options every loop benchmark takes: --seconds, --rates, --json."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument(
        "--seconds", type=float, default=seconds, help=f"{seconds_help} (default {seconds:g})"
    )
    ap.add_argument(
        "--rates",
        type=parse_rates,
        default=[100.0, 1000.0],
        help="wall rates in Hz, comma-separated (default 100,1000)",
    )
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON ('-': stdout)")
    return ap


def write_json_out(path: str | None, data: dict[str, object]) -> None:
    if path is None:
        return
    text = json.dumps(data, indent=2, default=float) + "\n"
    if path == "-":
        sys.stdout.write(text)
    else:
        Path(path).write_text(text)
        print(f"\nJSON written to {path}")


def have_socketcan(channel: str, script: str) -> bool:
    """Whether ``channel`` opens as a socketcan bus; says how to get one when it does not."""
    try:
        probe = can.Bus(interface="socketcan", channel=channel)
        probe.shutdown()
    except (OSError, can.CanError, AttributeError) as exc:
        print(
            f"cannot open socketcan {channel}: {exc}\n(this kernel may have no CAN: run "
            f"`.venv/bin/hil sandbox -- .venv/bin/python benchmarks/{script}`, or "
            "bench_loop_host.py for the virtual interface)",
            file=sys.stderr,
        )
        return False
    return True
