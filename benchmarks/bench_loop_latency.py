"""The real controller's sensor-to-command latency on vcan0, on its own clock and on the
wire.  A script, not a test.

    .venv/bin/hil sandbox -- .venv/bin/python benchmarks/bench_loop_latency.py   # UML guest
    .venv/bin/python benchmarks/bench_loop_latency.py                            # native vcan0

Options: ``--seconds`` (of control per rate, default 15), ``--rates`` (wall Hz, default
100,1000), ``--json FILE`` (``-`` for stdout), ``--channel`` (default vcan0),
``--no-wire``, ``--save-raw DIR``.

What is measured: ``hil emulator`` + ``hil controller`` (``--no-telemetry``, scenario
paper-set1, speed = rate / 100 Hz) for ``--seconds`` each: the controller's
``--summary`` JSON (lateness, compute, latency = sensor-to-command on its own clock,
overruns) and, on a third socket (kernel timestamps), each PlantTemps frame paired
with the next HeatCmd frame (CtrlState RUNNING) before the following PlantTemps
("unanswered" when none comes in between), and also with the next HeatCmd even when
it comes after the following PlantTemps.

The loop's own timing against the kernel's BCM: bench_loop_senders.py.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from loop_common import (
    US,
    Receiver,
    base_parser,  # a sibling module, not a package
    fmt3,
    have_socketcan,
    machine_info,
    pct,
    print_machine,
    running_commands,
    stop_process,
    write_json_out,
)

from hil.config.schema import load_rig, load_scenario
from hil.protocol.codec import Codec
from hil.runtime.loop import apply_realtime

SCENARIO = "paper-set1"


def _wait_file(path: Path, proc: subprocess.Popen, timeout: float) -> None:
    end = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None:
            raise RuntimeError(f"{proc.args[2]} exited with {proc.returncode} before ready")
        if time.monotonic() > end:
            raise RuntimeError(f"{path.name} not written within {timeout:.0f} s")
        time.sleep(0.05)


def _stop(proc: subprocess.Popen, timeout: float = 15.0) -> int:
    return stop_process(proc, signal.SIGINT, timeout)


def wire_latency(tp: np.ndarray, th: np.ndarray) -> tuple[np.ndarray, int]:
    """Each PlantTemps time paired with the first HeatCmd after it and before the next
    PlantTemps; returns (latencies, unanswered)."""
    if tp.size == 0 or th.size == 0:
        return np.zeros(0), int(tp.size)
    j = np.searchsorted(th, tp, side="right")
    nxt = np.append(tp[1:], np.inf)
    ok = j < th.size
    jj = np.minimum(j, th.size - 1)
    ok &= th[jj] < nxt
    return th[jj][ok] - tp[ok], int(np.sum(~ok))


def _wire(
    rx: Receiver, codec: Codec, temps_id: int, heat_id: int, rate: float
) -> tuple[np.ndarray, int, np.ndarray, np.ndarray]:
    """Wire latency from the tap: PlantTemps -> next HeatCmd sent while RUNNING
    (CtrlState decoded with the codec's passive tap, not from an assumed layout)."""
    th = running_commands(rx, codec, heat_id)
    tp = rx.of(temps_id)
    if th.size:
        tp = tp[(tp >= th[0] - 1.0 / rate) & (tp <= th[-1])]
    lat, unanswered = wire_latency(tp, th)
    return lat, unanswered, tp, th


def next_any(tp: np.ndarray, th: np.ndarray) -> np.ndarray:
    """Each PlantTemps to the first HeatCmd after it, even past the next PlantTemps."""
    if tp.size == 0 or th.size == 0:
        return np.zeros(0)
    j = np.searchsorted(th, tp, side="right")
    ok = j < th.size
    return th[j[ok]] - tp[ok]


def bench_controller(
    channel: str,
    rates: list[float],
    seconds: float,
    codec: Codec,
    workdir: Path,
    *,
    wire: bool = True,
    save_raw: Path | None = None,
) -> dict[str, dict[str, object]]:
    hil = Path(sys.executable).with_name("hil")
    hil_cmd = [str(hil)] if hil.exists() else [sys.executable, "-m", "hil.cli"]
    sc = load_scenario(SCENARIO)
    base_rate = sc.design.rate_hz
    step_hz = 1.0 / load_rig().emulator.step_s
    if abs(base_rate - step_hz) > 1e-9:
        raise RuntimeError(f"controller {base_rate} Hz != emulator {step_hz} Hz")
    temps_id, heat_id = codec.frame_id("PlantTemps"), codec.frame_id("HeatCmd")
    out: dict[str, dict[str, object]] = {}
    for rate in rates:
        speed = rate / base_rate
        d = workdir / f"ctl-{rate:g}"
        d.mkdir(parents=True, exist_ok=True)
        common = [
            "--no-telemetry",
            "--scenario",
            SCENARIO,
            "--speed",
            f"{speed:g}",
            "--channel",
            channel,
        ]
        emu_cmd = [
            *hil_cmd,
            "--log-level",
            "WARNING",
            "emulator",
            *common,
            "--ready-file",
            str(d / "emu.ready"),
            "--summary",
            str(d / "emu.json"),
        ]
        ctl_cmd = [
            *hil_cmd,
            "--log-level",
            "WARNING",
            "controller",
            *common,
            "--duration",
            f"{seconds * speed:g}",
            "--ready-file",
            str(d / "ctl.ready"),
            "--summary",
            str(d / "ctl.json"),
        ]
        rx = Receiver(channel, [temps_id, heat_id], keep_data=[heat_id]) if wire else None
        t_start = time.monotonic()
        ctl = None
        with open(d / "emu.log", "w") as emu_log, open(d / "ctl.log", "w") as ctl_log:
            emu = subprocess.Popen(emu_cmd, stdout=emu_log, stderr=subprocess.STDOUT)
            try:
                _wait_file(d / "emu.ready", emu, 60)
                ctl = subprocess.Popen(ctl_cmd, stdout=ctl_log, stderr=subprocess.STDOUT)
                ctl.wait(seconds + 120)
                ctl_rc = ctl.returncode
            finally:
                if ctl is not None:
                    _stop(ctl)
                emu_rc = _stop(emu)
                if rx is not None:
                    rx.stop()
        wall = time.monotonic() - t_start
        if ctl_rc != 0 or emu_rc not in (0, 130):
            for name in ("emu.log", "ctl.log"):
                tail = (d / name).read_text().splitlines()[-15:] if (d / name).exists() else []
                print(f"--- {name} (last lines) ---", *tail, sep="\n", file=sys.stderr)
        ctl_sum = json.loads((d / "ctl.json").read_text()) if (d / "ctl.json").exists() else {}
        emu_sum = json.loads((d / "emu.json").read_text()) if (d / "emu.json").exists() else {}
        if rx is None:
            lat, unanswered, tp, th = np.zeros(0), 0, np.zeros(0), np.zeros(0)
        else:
            lat, unanswered, tp, th = _wire(rx, codec, temps_id, heat_id, rate)
        if save_raw is not None and rx is not None:
            save_raw.mkdir(parents=True, exist_ok=True)
            np.savez(
                save_raw / f"controller-{rate:g}.npz",
                ts=rx.ts,
                fid=rx.fid,
                temps=tp,
                heat_running=th,
            )
        out[f"{rate:g}"] = {
            "speed": speed,
            "wall_s": wall,
            "controller_rc": ctl_rc,
            "emulator_rc": emu_rc,
            "controller": {
                k: ctl_sum.get(k)
                for k in (
                    "state",
                    "cycles",
                    "overruns",
                    "realigns",
                    "tx_errors",
                    "rx_rejected",
                    *(
                        f"{n}_{q}"
                        for n in ("lateness", "compute", "latency")
                        for q in ("p50", "p99", "max")
                    ),
                )
            },
            "emulator": {
                k: emu_sum.get(k)
                for k in (
                    "cycles",
                    "overruns",
                    "lateness_p50_s",
                    "lateness_p99_s",
                    "lateness_max_s",
                    "watchdog_trips",
                    "mode",
                    "rx_bad_counter",
                    "tx_errors",
                )
            },
            "wire": wire,
            "wire_latency_us": pct(lat),
            "wire_next_any_us": pct(next_any(tp, th)),
            "wire_pairs": int(lat.size),
            "wire_unanswered": unanswered,
            "wire_temps": int(tp.size),
            "wire_heatcmd_running": int(th.size),
        }
    return out


def print_controller(res: dict[str, dict[str, object]], seconds: float) -> None:
    print()
    print(
        f"hil emulator + hil controller, --no-telemetry, scenario {SCENARIO}, "
        f"~{seconds:g} s of control each (controller --duration); wire = third socket, "
        "kernel timestamps, PlantTemps -> next HeatCmd (RUNNING)"
    )
    print(
        f"{'rate':>7}  {'speed':>5}  {'source':<32}{'p50/p99/max µs':>21}"
        f"{'lateness p50/p99/max':>22}{'compute p50/p99/max':>21}{'overruns':>9}{'cycles':>8}"
    )
    for rate, r in res.items():
        c, e = r["controller"], r["emulator"]

        def tri(prefix: str, src: dict[str, object], suffix: str = "") -> dict[str, float] | None:
            vals = [src.get(f"{prefix}_{q}{suffix}") for q in ("p50", "p99", "max")]
            if any(v is None for v in vals):
                return None
            return {"p50": vals[0] * US, "p99": vals[1] * US, "max": vals[2] * US}

        head = f"{rate + ' Hz':>7}  {r['speed']:>5g}  "
        print(
            f"{head}{'controller summary (latency)':<32}{fmt3(tri('latency', c))}"
            f"{fmt3(tri('lateness', c), 22)}{fmt3(tri('compute', c))}"
            f"{c.get('overruns', '-')!s:>9}{c.get('cycles', '-')!s:>8}"
        )
        if not r["wire"]:
            print(f"{'':>7}  {'':>5}  wire: not measured (--no-wire)")
        else:
            print(
                f"{'':>7}  {'':>5}  {'wire PlantTemps->HeatCmd':<32}{fmt3(r['wire_latency_us'])}"
                f"   pairs {r['wire_pairs']}, unanswered {r['wire_unanswered']} of "
                f"{r['wire_temps']} PlantTemps"
            )
            print(
                f"{'':>7}  {'':>5}  {'wire, next HeatCmd even if late':<32}"
                f"{fmt3(r['wire_next_any_us'])}"
            )
        print(
            f"{'':>7}  {'':>5}  {'emulator summary':<32}{'':>21}"
            f"{fmt3(tri('lateness', e, '_s'), 22)}{'-':>21}"
            f"{e.get('overruns', '-')!s:>9}{e.get('cycles', '-')!s:>8}"
        )
        print(
            f"{'':>7}  {'':>5}  wall {r['wall_s']:.1f} s; controller state {c.get('state')}, "
            f"exit {r['controller_rc']}, realigns {c.get('realigns')}, tx_errors "
            f"{c.get('tx_errors')}; emulator mode {e.get('mode')}, watchdog trips "
            f"{e.get('watchdog_trips')}, exit {r['emulator_rc']}"
        )


def main(argv: list[str] | None = None) -> int:
    ap = base_parser(__doc__, seconds=15.0, seconds_help="seconds of control per rate")
    ap.add_argument("--channel", default="vcan0")
    ap.add_argument(
        "--no-wire", action="store_true", help="no third socket (to see what the tap itself costs)"
    )
    ap.add_argument(
        "--save-raw",
        type=Path,
        metavar="DIR",
        help="save the tap's receive timestamps as .npz here",
    )
    args = ap.parse_args(argv)
    if not have_socketcan(args.channel, "bench_loop_latency.py"):
        return 2

    rig = load_rig()
    failed = apply_realtime(**rig.realtime.model_dump())  # as the daemons do
    codec = Codec()
    info = machine_info(f"socketcan:{args.channel}")
    info["realtime_not_applied"] = failed
    t0 = time.monotonic()
    print(f"bench_loop_latency: the controller's sensor-to-command latency on {args.channel}")
    print_machine(info)
    if failed:
        print("         real-time settings not applied: " + "; ".join(failed))
    result: dict[str, object] = {
        "machine": info,
        "args": {"seconds": args.seconds, "rates": args.rates, "channel": args.channel},
    }
    work = Path(tempfile.mkdtemp(prefix="bench_loop_latency-"))
    try:
        res = bench_controller(
            args.channel,
            args.rates,
            args.seconds,
            codec,
            work,
            wire=not args.no_wire,
            save_raw=args.save_raw,
        )
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print_controller(res, args.seconds)
    result["controller"] = res
    result["total_s"] = time.monotonic() - t0
    print(f"total {result['total_s']:.1f} s")
    write_json_out(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
