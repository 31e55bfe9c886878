"""The robustness study of docs/sweep.md: the paper's Set II design over six uncertain
parameters at once, 131,072 Sobol variants of 60 s runs (the ΔT1 step at 10 s and
50 s after it, where a limit cycle or a runaway shows), on a local Dask cluster of 2
workers with the compiled loop.  Prints the table and writes the figure.

    .venv/bin/python benchmarks/bench_sweep_robustness.py \\
        [--samples 131072] [--duration 60] [--scheduler local:2] \\
        [--plot docs/figures/sweep-robustness.png]

The same sweep from the command line (its CSV holds every variant):

    hil sweep --scenario paper-set2 --samples 131072 --sample sobol --seed 0 --duration 60 \\
        --vary c=150:3000 --vary tau_a1=1:10 --vary tau_a2=1:10 --vary delay=0:0.3 \\
        --vary noise=0:1 --vary p_max1=80000:300000 \\
        --engine compiled --scheduler local:2 --out out/robustness
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from hil.analysis import robustness, sweep
from hil.config.schema import load_scenario
from hil.studies import distributed

VARY = [
    "c=150:3000",
    "tau_a1=1:10",
    "tau_a2=1:10",
    "delay=0:0.3",
    "noise=0:1",
    "p_max1=80000:300000",
]


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--samples", type=int, default=131_072)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--scheduler", default="local:2")
    ap.add_argument("--plot", type=Path, default=Path("docs/figures/sweep-robustness.png"))
    ap.add_argument("--out", type=Path, metavar="DIR", help="also write sweep.csv there")
    args = ap.parse_args()
    sc = load_scenario("paper-set2").model_copy(update={"duration_s": args.duration})
    todo = sweep.plan(sc, VARY, args.samples, seed=0, sample="sobol")
    t0 = time.perf_counter()
    with distributed.connect(args.scheduler) as client:
        sw = distributed.run_sweep(
            client, sc, todo.params, vary=todo.vary, engine="compiled", seed=0, progress=True
        )
    wall = time.perf_counter() - t0
    st = robustness.study(sw)
    print(robustness.markdown(st))
    print(
        f"\n({sw.n} variants of {args.duration:g} s in {wall:.0f} s wall on {args.scheduler}, "
        "compiled loop)"
    )
    from hil.reports.sweep_figure import plot_robustness

    print(f"wrote {plot_robustness(st, args.plot)}")
    if args.out:
        from hil.reports.sweep import write_csv

        args.out.mkdir(parents=True, exist_ok=True)
        write_csv(args.out / "sweep.csv", sw)
        print(f"wrote {args.out / 'sweep.csv'}")


if __name__ == "__main__":
    main()
