"""``hil sweep`` engines and clusters side by side, in one run.

    .venv/bin/python benchmarks/bench_sweep_engines.py                 # all (~10 min)
    .venv/bin/python benchmarks/bench_sweep_engines.py --only engines  # 10,000: ~1 min
    .venv/bin/python benchmarks/bench_sweep_engines.py --only overhead # 100,000: ~5 min
    .venv/bin/python benchmarks/bench_sweep_engines.py --only scaling --max-n 100000

paper-set2, c ~ U[772, 1127], 200 s at 100 Hz per variant (20,001 samples).

- engines: 10,000 variants with the numpy loop and with the compiled loop in one
  process, then the compiled loop on a local cluster of 2 worker processes.
  Targets: compiled >= 3x the numpy throughput; 10,000 variants < 8 s wall with
  both cores (the cluster's start-up is shown apart: a user's cluster is already up).
- overhead: 100,000 variants (``--samples``), compiled, in the same blocks of 5,000:
  one process, a local cluster of ONE worker process and the local cluster of 2.  The
  distributed overhead is (1-worker cluster wall) / (one-process wall) - 1, target
  < 10 %: the same work on one core each way, so what is left is Dask's (tasks,
  transfers, the gather).  The 2 workers' speed-up (one-process wall) / (2-worker
  wall) is printed apart, as the scaling on this machine: 2x needs two free cores,
  which shared vCPUs do not give.  The former figure, 2 x (2-worker wall) /
  (one-process wall) - 1, is printed beside them; it takes that missing scaling for
  overhead.
- scaling: 10^3 .. --max-n variants on the local cluster, variants/s, variants/s per
  core and the client's peak RSS (a sweep keeps per-variant results, never traces).

Every comparison checks the results are identical (every metric of every variant).
The first compiled call of a fresh checkout pays numba's JIT (printed); later runs
load it from numba's cache.
"""

from __future__ import annotations

import argparse
import contextlib
import resource
import time
import warnings

import numpy as np

from hil.analysis import sweep, variants
from hil.analysis.metrics import METRIC_KEYS
from hil.config.schema import load_scenario
from hil.studies import distributed
from hil.studies.distributed import tune_malloc

TARGET_RATIO = 3.0
TARGET_WALL_S = 8.0
TARGET_OVERHEAD = 0.10


def _params(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    sc = load_scenario("paper-set2")
    vary = variants.parse_vary("c=772:1127", variants.nominal(sc))
    return variants.draw_variants(sc, vary, n, seed=seed)


def _same(a: sweep.Sweep, b: sweep.Sweep) -> bool:
    return all(
        np.array_equal(a.run.metrics[k], b.run.metrics[k], equal_nan=True) for k in METRIC_KEYS
    ) and all(
        np.array_equal(a.run.extras[k], b.run.extras[k], equal_nan=True) for k in a.run.extras
    )


def _timed(fn, *args, **kw):  # type: ignore[no-untyped-def]
    t0 = time.perf_counter()
    out = fn(*args, **kw)
    return out, time.perf_counter() - t0


def _ok(flag: bool) -> str:
    return "ok" if flag else "MISSED"


def jit_cost() -> None:
    from hil.analysis import compiled

    sc = load_scenario("paper-set2").model_copy(update={"duration_s": 0.02})
    t0 = time.perf_counter()
    compiled.run_compiled(sc, _params(1))
    print(f"compiled loop ready in {time.perf_counter() - t0:.1f} s (JIT, or numba's cache)")


def bench_engines(client: object, n: int) -> None:
    sc = load_scenario("paper-set2")
    p = _params(n)
    a, t_np = _timed(sweep.run_sweep, sc, p)
    b, t_c = _timed(sweep.run_sweep, sc, p, engine="compiled")
    c, t_d = _timed(distributed.run_sweep, client, sc, p, engine="compiled", block=n // 4)
    print(f"\n{n} variants of paper-set2 (200 s at 100 Hz each):")
    print("| engine | where | wall (s) | variants/s | variants/s per core | identical |")
    print("|---|---|---|---|---|---|")
    print(f"| numpy | 1 process | {t_np:.1f} | {n / t_np:.0f} | {n / t_np:.0f} | - |")
    print(f"| compiled | 1 process | {t_c:.1f} | {n / t_c:.0f} | {n / t_c:.0f} | {_same(a, b)} |")
    print(
        f"| compiled | local cluster, 2 workers | {t_d:.1f} | {n / t_d:.0f} | "
        f"{n / t_d / 2:.0f} | {_same(a, c)} |"
    )
    r = t_np / t_c
    print(f"compiled vs numpy: {r:.2f}x  [target >= {TARGET_RATIO:g}x: {_ok(r >= TARGET_RATIO)}]")
    print(
        f"{n} variants with both cores: {t_d:.1f} s  "
        f"[target < {TARGET_WALL_S:g} s: {_ok(t_d < TARGET_WALL_S)}]"
    )


def bench_overhead(client: object, n: int) -> None:
    """One process, a local cluster of one worker and ``client``'s of two, on the same
    variants in the same blocks: the distributed overhead and the scaling, apart."""
    sc = load_scenario("paper-set2")
    p = _params(n, seed=1)
    block = min(distributed.DEFAULT_BLOCK, max(1, n // 4))
    a, t1 = _timed(sweep.run_sweep, sc, p, engine="compiled", block=block)
    with contextlib.ExitStack() as stack:
        with warnings.catch_warnings():  # its HTTP port: the 2-worker cluster holds 8787
            warnings.simplefilter("ignore", UserWarning)
            one = stack.enter_context(distributed.connect("local:1"))
        one.wait_for_workers(1)
        one.run(distributed.warm, sc, "compiled")
        b, tc1 = _timed(distributed.run_sweep, one, sc, p, engine="compiled", block=block)
    c, tc2 = _timed(distributed.run_sweep, client, sc, p, engine="compiled", block=block)
    over = tc1 / t1 - 1.0
    scale = t1 / tc2
    former = 2.0 * tc2 / t1 - 1.0
    print(
        f"\n{n} variants, compiled, blocks of {block}: one process {t1:.1f} s, local "
        f"cluster of 1 worker {tc1:.1f} s, of 2 workers {tc2:.1f} s"
    )
    print(
        f"distributed overhead, 1 worker vs 1 process: {tc1:.1f} / {t1:.1f} - 1 = "
        f"{over * 100:+.1f} %  [target < {TARGET_OVERHEAD * 100:g} %: "
        f"{_ok(over < TARGET_OVERHEAD)}]; identical: {_same(a, b)}"
    )
    print(
        f"scaling on this machine, 2 workers vs 1 process: {t1:.1f} / {tc2:.1f} = "
        f"{scale:.2f}x (2x takes two free cores); identical: {_same(a, c)}"
    )
    print(
        f"former formula 2 x {tc2:.1f} / {t1:.1f} - 1 = {former * 100:+.1f} % (assumes two "
        "free cores: the scaling the machine lacks counted as overhead)"
    )


def bench_scaling(client: object, max_n: int) -> None:
    sc = load_scenario("paper-set2")
    print("\n| variants | wall (s) | variants/s | variants/s per core | client peak RSS (MB) |")
    print("|---|---|---|---|---|")
    n = 1000
    while n <= max_n:
        p = _params(n, seed=2)
        block = max(250, min(distributed.DEFAULT_BLOCK, n // 4))
        _, t = _timed(distributed.run_sweep, client, sc, p, engine="compiled", block=block)
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"| {n} | {t:.1f} | {n / t:.0f} | {n / t / 2:.0f} | {rss:.0f} |", flush=True)
        n *= 10


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--only", choices=["engines", "overhead", "scaling"])
    ap.add_argument(
        "--samples",
        type=int,
        default=None,
        help="variants of engines (default 10,000) and of overhead (default 100,000)",
    )
    ap.add_argument("--max-n", type=int, default=1_000_000)
    args = ap.parse_args()
    tune_malloc()
    jit_cost()
    t0 = time.perf_counter()
    with distributed.connect("local:2") as client:
        client.wait_for_workers(2)
        client.run(distributed.warm, load_scenario("paper-set2"), "compiled")
        print(f"local cluster of 2 workers up (and warm) in {time.perf_counter() - t0:.1f} s")
        if args.only in (None, "engines"):
            bench_engines(client, args.samples or 10_000)
        if args.only in (None, "overhead"):
            bench_overhead(client, args.samples or 100_000)
        if args.only in (None, "scaling"):
            bench_scaling(client, args.max_n)


if __name__ == "__main__":
    main()
