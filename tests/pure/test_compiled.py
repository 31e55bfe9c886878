"""The compiled batch loop (``--engine compiled``), the samplers and the sensor noise.

Expected behaviour (docs/sweep.md, "Engines"): the compiled loop makes the numpy
path's floating-point operations in its order, so every metric of every variant
equals the numpy path's to 1e-12 relative (in practice bit for bit), with heat limits,
transport delays, bus delay and sensor noise per variant; Latin hypercube draws put
exactly one point in each of the N strata of every varied parameter; the noise of a
variant depends on (seed, its index, the sample) only, so any split into blocks
gives the same sweep.
"""

from __future__ import annotations

import numpy as np
import pytest

from hil.analysis import batch, compiled, noise, sweep, variants
from hil.analysis.metrics import METRIC_KEYS
from hil.config.schema import Scenario, load_scenario
from hil.errors import ConfigError

VARY = "c=300:3000,tau_a1=2:8,p_max1=100000:200000,delay=0:0.3,noise=0:0.2"


def scenario(name: str, duration: float, **upd) -> Scenario:
    return load_scenario(name).model_copy(update={"duration_s": duration, **upd})


def close_runs(a: batch.BatchRun, b: batch.BatchRun, rel: float = 1e-12) -> None:
    for k in METRIC_KEYS:
        np.testing.assert_array_equal(a.missing[k], b.missing[k], err_msg=k)
        np.testing.assert_allclose(
            a.metrics[k].astype(float), b.metrics[k].astype(float), rtol=rel, atol=0, err_msg=k
        )
    for k in a.extras:
        np.testing.assert_allclose(a.extras[k], b.extras[k], rtol=rel, atol=0, err_msg=k)
    np.testing.assert_array_equal(a.feasible, b.feasible)
    np.testing.assert_array_equal(a.length, b.length)
    np.testing.assert_array_equal(a.inexact, b.inexact)


@pytest.mark.parametrize(
    "name, upd",
    [("paper-set2", {}), ("rig-saturation", {"delay_samples": 2}), ("paper-set1", {})],
)
def test_compiled_loop_equals_the_numpy_loop(name, upd):
    pytest.importorskip("numba")
    sc = scenario(name, 14.0, **upd)
    vary = variants.parse_vary(VARY, variants.nominal(sc))
    p = variants.draw_variants(sc, vary, 40, seed=4)
    p["c"][:3] = (20.0, 30.0, 1e5)  # far outside the design: limit cycles, sluggish
    ids = np.arange(100, 140)
    a = compiled.run_compiled(sc, p, force=True, ids=ids, seed=9)
    b = batch.run_batch(sc, p, force=True, ids=ids, seed=9)
    close_runs(a, b)
    assert np.isfinite(a.metrics["dT2_max_dev_K"]).all()


def test_the_loop_as_plain_python_equals_numpy_when_a_variant_stops():
    """The loop's source itself (no numba), with per-variant designs: one where the law
    is undefined from the first sample (1 - D11 = 0) and one infeasible (D11 > 1)."""
    sc = scenario("paper-set2", 3.0)
    vary = variants.parse_vary("c=700:1200,delay=0:0.05,noise=0:0.5", variants.nominal(sc))
    p = variants.draw_variants(sc, vary, 4, seed=1)
    cmin = np.array([772.0, 300.0, 300.0, 772.0])
    cmax = np.array([1127.0, 1000.0, 900.0, 1127.0])
    with np.errstate(all="ignore"):
        a = compiled.run_compiled(sc, p, force=True, cmin=cmin, cmax=cmax, loop=compiled._lanes)
    b = batch.run_batch(sc, p, force=True, cmin=cmin, cmax=cmax)
    close_runs(a, b, rel=0.0)
    assert list(a.length) == [301, 301, 0, 301] and list(a.feasible) == [1, 0, 1, 1]


def test_blocks_do_not_change_a_sweep():
    sc = scenario("paper-set2", 4.0)
    todo = sweep.plan(sc, [VARY], 12, seed=3, sample="sobol")
    whole = sweep.run_sweep(sc, todo.params, seed=3, block=12)
    split = sweep.run_sweep(sc, todo.params, seed=3, block=5)
    close_runs(whole.run, split.run, rel=0.0)
    other = sweep.run_sweep(sc, todo.params, seed=4, block=12)
    noisy = todo.params["noise"] > 0.05
    dev = "dT2_max_dev_K"
    assert not np.array_equal(other.run.metrics[dev][noisy], whole.run.metrics[dev][noisy])


def test_noise_is_standard_normal_and_keyed_by_seed_and_index():
    keys = noise.stream_keys(0, np.arange(20_000))
    n1, n2 = noise.normal_pairs(keys, 7)
    for x in (n1, n2):
        assert abs(x.mean()) < 0.03 and abs(x.std() - 1.0) < 0.03
    assert abs(np.corrcoef(n1, n2)[0, 1]) < 0.03
    again = noise.normal_pairs(noise.stream_keys(0, np.arange(5, 10)), 7)
    np.testing.assert_array_equal(again[0], n1[5:10])
    assert not np.array_equal(noise.normal_pairs(noise.stream_keys(1, np.arange(5)), 7)[0], n1[:5])
    assert not np.array_equal(noise.normal_pairs(keys[:5], 8)[0], n1[:5])


def test_samplers_cover_the_ranges():
    sc = load_scenario("paper-set2")
    vary = variants.parse_vary("c=772:1127,tau_a1=±50%,noise=0:0.1", variants.nominal(sc))
    n = 64
    lhs = variants.draw_variants(sc, vary, n, seed=2, sample="lhs")
    for k, r in vary.items():
        strata = np.floor((lhs[k] - r.lo) / (r.hi - r.lo) * n).astype(int)
        assert sorted(strata) == list(range(n)), k  # one point per stratum
    sob = variants.draw_variants(sc, vary, n, seed=2, sample="sobol")
    assert all((sob[k] >= r.lo).all() and (sob[k] <= r.hi).all() for k, r in vary.items())
    np.testing.assert_array_equal(
        sob["c"], variants.draw_variants(sc, vary, n, seed=2, sample="sobol")["c"]
    )
    assert (lhs["V1"] == 8.0).all()  # not varied: nominal
    with pytest.raises(ConfigError, match="--sample"):
        variants.draw_variants(sc, vary, n, sample="halton")


def test_new_parameters_parse_and_default_to_the_scenario():
    sc = load_scenario("rig-saturation")
    base = variants.nominal(sc)
    assert base["noise"] == 0.0 and base["delay"] == sc.plant.transport_delay_s
    v = variants.parse_vary(["delay=0:0.5", "noise=0:1", "p_max2=1e5:2e5"], base)
    assert (v["delay"].lo, v["noise"].lo, v["p_max2"].hi) == (0.0, 0.0, 2e5)
    unlimited = variants.nominal(load_scenario("paper-set2"))
    assert unlimited["p_max1"] == float("inf")
    with pytest.raises(ConfigError, match="unlimited"):
        variants.parse_vary("p_max1=±10%", unlimited)
    with pytest.raises(ConfigError, match="c must stay positive"):
        variants.parse_vary("c=0:10", base)
