"""Sweeps on a Dask cluster: ``hil sweep --scheduler ADDRESS`` (and ``local:N``).

The variants are drawn here, in full, before anything runs; they are cut into blocks
(:func:`hil.analysis.sweep.blocks`) and each block is one task running
:func:`hil.analysis.sweep.run_block` on a worker.  A block's result depends on its
variants, their indices and the seed only, so the gathered sweep is the local one,
whatever the cluster and the split.  Dask re-runs the blocks of a worker that is
lost (the scheduler notices, the tasks go to another worker); a task that raises is
retried too (``retries``).  Progress is Dask's own text bar, on stderr.

``local:N`` starts a ``LocalCluster`` of N single-threaded worker processes on
127.0.0.1 (no dashboard); any other address is an existing scheduler
(``tcp://host:8786``; clusters from dask-jobqueue or dask-kubernetes give one).
Dask is imported only here and only when asked (``pip install 'kiln-hil[distributed]'``).
"""

from __future__ import annotations

import contextlib
import logging
import sys
import uuid
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.analysis import sweep as sweep_mod
from hil.analysis.batch import BatchRun
from hil.analysis.simulation import check_design
from hil.analysis.variants import PARAMS, VaryRange, draw_variants
from hil.config.schema import Scenario
from hil.errors import ConfigError

Arr = NDArray[np.float64]
#: Variants per task by default: big enough that the compiled loop's lanes stay full
#: and the scheduler's per-task cost (a few ms) is noise, small enough to spread.
DEFAULT_BLOCK = 5_000
#: How often a block is retried when its task raises (a lost worker is separate).
RETRIES = 2

_MALLOC_TUNED = False


def tune_malloc() -> None:
    """Keep glibc from returning freed heap to the OS after every numpy temporary.

    A batched step allocates and frees a few hundred 80 kB arrays; with the
    default 128 kB trim threshold glibc gives the pages back and faults them in
    again, which makes the control law ~5x slower.  No-op where mallopt is missing.
    """
    global _MALLOC_TUNED
    if _MALLOC_TUNED:
        return
    _MALLOC_TUNED = True
    try:
        import ctypes
        import ctypes.util

        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt(-1, 512 * 1024 * 1024)  # M_TRIM_THRESHOLD
        libc.mallopt(-3, 32 * 1024 * 1024)  # M_MMAP_THRESHOLD
    except (OSError, AttributeError):
        pass


def block_task(
    sc: Scenario,
    params: Mapping[str, Arr],
    start: int,
    seed: int,
    engine: str,
    design: Mapping[str, Arr] | None = None,
) -> BatchRun:
    """One block on a worker (the worker's malloc tuned once)."""
    tune_malloc()
    return sweep_mod.run_block(
        sc, params, start=start, seed=seed, engine=engine, force=True, design=design
    )


def warm(sc: Scenario, engine: str) -> bool:
    """Run the loop once on a worker (two samples of the nominal plant: imports, and the
    compiled loop loaded from numba's cache), so that no block is slowed by it."""
    tune_malloc()
    short = sc.model_copy(update={"duration_s": 2.0 / sc.design.rate_hz})
    sweep_mod.run_block(short, draw_variants(short, {}, 1), engine=engine, force=True)
    return True


def parse_scheduler(address: str) -> int | None:
    """``local:N`` -> N (worker processes of a local cluster); an address -> None.
    Raises ConfigError naming what is wrong."""
    a = address.strip()
    if not a:
        raise ConfigError("--scheduler: empty address (give HOST:PORT, tcp://..., or local:N)")
    if a.startswith("local"):
        _, _, n = a.partition(":")
        try:
            workers = int(n)
        except ValueError:
            raise ConfigError(
                f"--scheduler: bad '{address}': local:N needs a number of workers"
            ) from None
        if workers < 1:
            raise ConfigError(f"--scheduler: bad '{address}': need at least 1 worker")
        return workers
    return None


def _dask() -> Any:
    try:
        import distributed
    except ImportError:
        raise ConfigError(
            "--scheduler needs Dask distributed (pip install 'kiln-hil[distributed]')"
        ) from None
    return distributed


@contextlib.contextmanager
def connect(
    address: str, *, resources: Mapping[str, float] | None = None, processes: bool = True
) -> Iterator[Any]:
    """A Dask client for ``address`` (closed, and a local cluster shut down, on exit).

    ``resources`` are what each worker of a ``local:N`` cluster declares (e.g.
    ``{"rig": 1}`` for campaign runs); an existing cluster's workers declare their own.
    ``processes=False`` makes a local cluster's workers threads of this process (for
    tasks whose work is in subprocesses of their own, as a campaign's runs).
    """
    workers = parse_scheduler(address)
    dd = _dask()
    logging.getLogger("distributed").setLevel(logging.WARNING)
    if workers is not None:
        cluster = dd.LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=processes,
            # worker processes talk TCP on loopback; thread workers in-process
            **({"host": "127.0.0.1"} if processes else {}),
            dashboard_address=None,
            silence_logs=logging.ERROR,
            resources=dict(resources or {}) or None,
        )
        try:
            with dd.Client(cluster) as client:
                yield client
        finally:
            cluster.close()
        return
    try:
        client = dd.Client(address, timeout="10s")
    except (OSError, TimeoutError) as exc:
        raise ConfigError(f"--scheduler: cannot reach {address}: {exc}") from None
    try:
        yield client
    finally:
        client.close()


def submit_blocks(
    client: Any,
    sc: Scenario,
    params: Mapping[str, Arr],
    *,
    block: int = DEFAULT_BLOCK,
    seed: int = 0,
    engine: str = "numpy",
    design: Mapping[str, Arr] | None = None,
) -> list[Any]:
    """One future per block of variants (in order)."""
    n = len(params["c"])
    run_id = uuid.uuid4().hex[:8]
    sc_f = client.scatter(sc, broadcast=True)
    out = []
    for a, b in sweep_mod.blocks(n, block):
        sub = {k: np.asarray(params[k], dtype=float)[a:b] for k in PARAMS}
        own = None if design is None else {k: np.asarray(v, float)[a:b] for k, v in design.items()}
        out.append(
            client.submit(
                block_task,
                sc_f,
                sub,
                a,
                seed,
                engine,
                own,
                key=f"sweep-{run_id}-{a}-{b}",
                retries=RETRIES,
                pure=False,
            )
        )
    return out


def run_sweep(
    client: Any,
    sc: Scenario,
    params: Mapping[str, Arr],
    *,
    force: bool = False,
    vary: Mapping[str, VaryRange] | None = None,
    engine: str = "numpy",
    seed: int = 0,
    block: int = DEFAULT_BLOCK,
    progress: bool = False,
    design: Mapping[str, Arr] | None = None,
) -> sweep_mod.Sweep:
    """:func:`hil.analysis.sweep.run_sweep` with its blocks as tasks on ``client``'s cluster;
    the same Sweep (the scalar re-runs are made here)."""
    sweep_mod.check_engine(engine)
    if not force and design is None:
        check_design(sc)
    params = {k: np.asarray(params[k], dtype=float) for k in PARAMS}
    client.run(warm, sc, engine)
    futures = submit_blocks(
        client, sc, params, block=block, seed=seed, engine=engine, design=design
    )
    if progress:
        with contextlib.redirect_stdout(sys.stderr):
            _dask().progress(futures)
            print(file=sys.stderr)
    runs = client.gather(futures)
    return sweep_mod.finish_sweep(
        sc, params, sweep_mod.concat_runs(runs), vary=vary, own_design=design is not None
    )


#: The resource a worker declares when it can run the rig (vcan0, or inside the
#: sandbox): ``dask worker --resources "rig=1"``; each campaign run takes one.
RIG_RESOURCE = "rig"


def fault_run_task(name: str, out: str, faults: list[str], run: dict[str, Any]) -> dict[str, Any]:
    """One ``hil up`` run of the campaign on a worker (:func:`hil.studies.up_run.run_up`)."""
    from pathlib import Path

    from hil.studies.up_run import run_up

    return run_up(name, Path(out), faults=faults, **run)


class CampaignDispatch:
    """The campaign's fault runs as tasks on a Dask cluster, one rig run per worker at a
    time (each task takes the worker's :data:`RIG_RESOURCE`).

    Called by :func:`hil.studies.campaign.runner.run_campaign` with the runs' names, the
    output directory, the faults and ``run_up``'s options; returns the runs' reports in
    order.  The cluster is connected (or a ``local:N`` one started, its workers
    declaring the resource, as threads: each run is ``hil up`` subprocesses anyway,
    and the sandbox's one CPU has no time for idle worker processes) for the call
    only.  The workers write the run directories under ``out``, which the judge then
    reads here: ``out`` must be the same path on every worker host (one machine, or a
    shared file system).
    """

    def __init__(self, address: str) -> None:
        parse_scheduler(address)  # a bad address fails before any run
        self.address = address

    def __call__(
        self, names: list[str], out: Any, faults: list[str], run: dict[str, Any]
    ) -> list[dict[str, Any]]:
        run_id = uuid.uuid4().hex[:8]
        with connect(self.address, resources={RIG_RESOURCE: 1}, processes=False) as client:
            futures = [
                client.submit(
                    fault_run_task,
                    name,
                    str(out),
                    [fault],
                    dict(run),
                    key=f"campaign-{run_id}-{name}",
                    resources={RIG_RESOURCE: 1},
                    pure=False,
                )
                for name, fault in zip(names, faults, strict=True)
            ]
            reports: list[dict[str, Any]] = client.gather(futures)
        return reports
