"""`hil record`'s resident memory under a steady stream of samples (host, loopback).

    python benchmarks/bench_recorder_memory.py [--rate 500] [--seconds 120] [--flush-s 1,30]

For each recorder --flush-s in turn, two streams (plant/state, controller/state, the
rig's fields) at --rate each are published to a `hil record` subprocess on free
loopback ports; its VmRSS is printed every 15 s and at the end, with the samples
sent so far, then the growth from the first print at or after 30 s to the end and
the file's chunk count (`rerun rrd stats`): the .rrd encoder keeps an index entry
per chunk in memory until the file is closed.
"""

from __future__ import annotations

import argparse
import math
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_telemetry import (
    controller_fields,
    paced,
    peer_config,
    plant_fields,
    publishers,
    start_recorder,
)

from hil.memory import rss_kib
from hil.telemetry import open_session


def rrd_chunks(path: Path) -> int | None:
    """Chunks in an .rrd, from `rerun rrd stats --no-decode`."""
    res = subprocess.run([str(Path(sys.executable).with_name("rerun")), "rrd", "stats",
                          "--no-decode", str(path)], capture_output=True, text=True, timeout=300)
    m = re.search(r"num_chunks = (\d[\d\s]*)", res.stdout)  # digits grouped by (thin) spaces
    return int(re.sub(r"\D", "", m.group(1))) if m else None


def run_one(rate: float, seconds: float, flush_s: float, d: Path) -> dict[str, float]:
    """One recorder at ``--flush-s flush_s``; RSS printed as it goes."""
    cfg, out, ready = peer_config(d), d / f"m-{flush_s:g}.rrd", d / f"ready-{flush_s:g}"
    rec = start_recorder(cfg, out, ready, d / f"record-{flush_s:g}.log", flush_s)
    warm = end = None
    try:
        with open_session(cfg, role="plant") as s:
            p, c = publishers(s)
            n, last = int(rate * seconds), -1
            t0 = time.perf_counter()
            for i in paced(rate, n):
                p.publish("state", i / rate, **plant_fields(i))
                c.publish("state", i / rate, **controller_fields(i))
                k = int((time.perf_counter() - t0) // 15)
                if k != last:
                    last = k
                    mib = (rss_kib(rec.pid) or 0) / 1024
                    if warm is None and k >= 2:
                        warm = mib
                    print(f"  {time.perf_counter() - t0:6.1f} s  samples {2 * i:8d}  "
                          f"recorder RSS {mib:.1f} MiB", flush=True)
            p.close(timeout=10)
            c.close(timeout=10)
            time.sleep(2.0)
            end = (rss_kib(rec.pid) or 0) / 1024
            print(f"  end: {2 * n} samples, recorder RSS {end:.1f} MiB", flush=True)
        rec.send_signal(signal.SIGTERM)
        rec.wait(60)
    finally:
        if rec.poll() is None:
            rec.kill()
    return {"flush_s": flush_s, "warm": warm or math.nan, "end": end or math.nan,
            "chunks": rrd_chunks(out) or 0, "MB": out.stat().st_size / 1e6}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rate", type=float, default=500.0, help="samples/s per stream")
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--flush-s", default="1,30", help="comma-separated recorder --flush-s")
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for f in (float(x) for x in a.flush_s.split(",")):
            print(f"--flush-s {f:g}", flush=True)
            rows.append(run_one(a.rate, a.seconds, f, Path(tmp)))
    print(f"\n{'flush':>6} {'RSS@30s':>8} {'RSS end':>8} {'growth':>7} {'chunks':>7} "
          f"{'KiB/chunk':>9} {'rrd MB':>7}")
    for r in rows:
        g = r["end"] - r["warm"]
        print(f"{r['flush_s']:>5g}s {r['warm']:>7.1f}M {r['end']:>7.1f}M {g:>+6.1f}M "
              f"{r['chunks']:>7} {1024 * g / max(r['chunks'], 1):>9.2f} {r['MB']:>7.1f}")


if __name__ == "__main__":
    main()
