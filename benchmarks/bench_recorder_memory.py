"""`hil record`'s resident memory under a steady stream of samples (host, loopback).

    python benchmarks/bench_recorder_memory.py [--rate 500] [--seconds 120]

Two streams (plant/state, controller/state, the rig's fields) at --rate each are
published to a `hil record` subprocess on free loopback ports; its VmRSS is
printed every 15 s and at the end, with the samples sent so far.
"""

from __future__ import annotations

import argparse
import signal
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_telemetry import (
    controller_fields,
    peer_config,
    plant_fields,
    publishers,
    start_recorder,
)

from hil.memory import rss_kib
from hil.telemetry import open_session


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rate", type=float, default=500.0, help="samples/s per stream")
    ap.add_argument("--seconds", type=float, default=120.0)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        cfg, out, ready = peer_config(d), d / "m.rrd", d / "ready"
        rec = start_recorder(cfg, out, ready, d / "record.log")
        try:
            with open_session(cfg, role="plant") as s:
                p, c = publishers(s)
                n, last = int(a.rate * a.seconds), -1
                t0 = time.perf_counter()
                for i in range(n):
                    delay = t0 + i / a.rate - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
                    p.publish("state", i / a.rate, **plant_fields(i))
                    c.publish("state", i / a.rate, **controller_fields(i))
                    k = int((time.perf_counter() - t0) // 15)
                    if k != last:
                        last = k
                        print(f"{time.perf_counter() - t0:6.1f} s  samples {2 * i:8d}  "
                              f"recorder RSS {(rss_kib(rec.pid) or 0) / 1024:.1f} MiB",
                              flush=True)
                p.close(timeout=10)
                c.close(timeout=10)
                time.sleep(2.0)
                print(f"end: {2 * n} samples, recorder RSS "
                      f"{(rss_kib(rec.pid) or 0) / 1024:.1f} MiB", flush=True)
            rec.send_signal(signal.SIGTERM)
            rec.wait(60)
        finally:
            if rec.poll() is None:
                rec.kill()


if __name__ == "__main__":
    main()
