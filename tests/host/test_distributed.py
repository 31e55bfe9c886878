"""Sweeps on a Dask cluster (:mod:`hil.studies.distributed`): a ``LocalCluster`` of two
worker processes on 127.0.0.1, shared by the module.

Expected behaviour: a variant's result depends on its parameters, its index in the
sweep and the seed only (docs/sweep.md, "Distributed sweeps"), so the blocks run as
tasks give the local sweep exactly, every metric of every variant; and a worker
process killed while blocks are running costs only its blocks (the scheduler gives
them to the other worker), never the sweep or a result.
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from hil.analysis import sweep
from hil.analysis.metrics import METRIC_KEYS
from hil.config.schema import Scenario, load_scenario
from hil.errors import ConfigError
from hil.studies import distributed

pytest.importorskip("distributed")

VARY = ["c=300:3000", "tau_a1=±40%", "delay=0:0.2", "noise=0:0.05", "p_max1=120000:200000"]


def short(duration: float = 12.0) -> Scenario:
    sc = load_scenario("paper-set2")
    return sc.model_copy(update={"duration_s": duration})


@pytest.fixture(scope="module")
def client():
    with distributed.connect("local:2") as c:
        c.wait_for_workers(2, timeout=60)
        yield c


def same_sweep(a: sweep.Sweep, b: sweep.Sweep) -> None:
    assert a.n == b.n
    for k in METRIC_KEYS:
        np.testing.assert_array_equal(a.run.metrics[k], b.run.metrics[k], err_msg=k)
        np.testing.assert_array_equal(a.run.missing[k], b.run.missing[k], err_msg=k)
    for k in a.run.extras:
        np.testing.assert_array_equal(a.run.extras[k], b.run.extras[k], err_msg=k)
    np.testing.assert_array_equal(a.run.feasible, b.run.feasible)
    np.testing.assert_array_equal(a.run.length, b.run.length)
    assert a.rerun == b.rerun
    assert sweep.summary(a) == sweep.summary(b)


def test_distributed_sweep_equals_the_local_sweep(client):
    sc = short()
    todo = sweep.plan(sc, VARY, 21, seed=5, sample="lhs")
    local = sweep.run_sweep(sc, todo.params, vary=todo.vary, seed=5)
    dist = distributed.run_sweep(client, sc, todo.params, vary=todo.vary, seed=5, block=7)
    same_sweep(local, dist)
    assert not local.run.metrics["diverged"].all()  # a real comparison, not NaN == NaN


def test_a_worker_killed_mid_sweep_costs_only_its_blocks(client):
    sc = short()
    todo = sweep.plan(sc, VARY[:2], 24, seed=2)
    local = sweep.run_sweep(sc, todo.params, vary=todo.vary, seed=2)
    pids = client.run(os.getpid)  # worker address -> pid
    assert len(pids) == 2
    futures = distributed.submit_blocks(client, sc, todo.params, block=4, seed=2)
    deadline = time.monotonic() + 60
    while not any(f.done() for f in futures):
        assert time.monotonic() < deadline, "no block finished"
        time.sleep(0.02)
    assert not all(f.done() for f in futures)  # mid-sweep: blocks still to run
    victim_addr, victim = next(iter(pids.items()))
    os.kill(victim, signal.SIGKILL)
    runs = client.gather(futures)
    dist = sweep.finish_sweep(sc, todo.params, sweep.concat_runs(runs), vary=todo.vary)
    same_sweep(local, dist)
    with pytest.raises(ProcessLookupError):
        os.kill(victim, 0)  # really gone
    assert victim_addr not in client.scheduler_info()["workers"]


def test_scheduler_address_errors_name_the_option():
    assert distributed.parse_scheduler("local:3") == 3
    assert distributed.parse_scheduler("tcp://10.0.0.1:8786") is None
    for bad in ("local:x", "local:0", " "):
        with pytest.raises(ConfigError, match="--scheduler"):
            distributed.parse_scheduler(bad)
