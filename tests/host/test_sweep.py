"""``hil sweep`` (batched Monte Carlo over plant variants), the structured bound and
``hil analyze --map``.

Expected behaviour: the batched loop is the offline loop of
:func:`hil.analysis.simulation.simulate` run for N plants at once, so N identical variants
reproduce N copies of the scalar run, and each varied plant reproduces the scalar
loop with that plant (same design).  The structured majorant is derived in
docs/sweep.md, "eq. 29 vs the structured bound" (every row of (f, B) carries 1/c: the
true Δ = (ĉ/c - 1)·I).
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controller.law.batch import BatchSMC
from controller.law.kiln import KilnSMC, Uncertainty, bounds, majorant_2x2
from hil.analysis import batch, sweep, variants
from hil.analysis.metrics import METRIC_KEYS
from hil.analysis.simulation import simulate
from hil.cli import main
from hil.config.schema import Reference, Scenario, load_scenario
from hil.errors import EXIT_CONFIG, ConfigError
from hil.resources import SCENARIO_DIR
from plant_emulator.model.kiln import KilnParams

HIL = Path(sys.executable).parent / "hil"
ROOT = Path(__file__).resolve().parents[2]
SHORT = 30.0  # s: covers the step at 10 s, the rise and most of the settling

TRACE_KEYS = (
    "x1",
    "x2",
    "w1",
    "w2",
    "u1",
    "u2",
    "s1",
    "s2",
    "k1",
    "k2",
    "k10",
    "k20",
    "k1_min",
    "sigma",
    "eps",
)


def scenario(
    name: str, *, duration: float | None = SHORT, design: dict | None = None, **upd
) -> Scenario:
    sc = load_scenario(name)
    if duration is not None:
        upd["duration_s"] = duration
    if design:
        upd["design"] = sc.design.model_copy(update=design)
    return sc.model_copy(update=upd)


def same_metrics(a: dict, b: dict) -> None:
    assert set(a) == set(b) == set(METRIC_KEYS)
    for k in METRIC_KEYS:
        if a[k] is None or isinstance(a[k], bool):
            assert a[k] == b[k], k
        else:
            assert b[k] is not None, k
            assert a[k] == pytest.approx(b[k], rel=1e-9, abs=1e-12, nan_ok=True), k


# ----------------------------------------------------------------- the batched twin

CASES = {
    "paper-set1": {},
    "paper-set2": {},
    "paper-set2 delay_samples=1": {"name": "paper-set2", "delay_samples": 1},
    "rig-saturation": {},
    "rig-transport-delay": {},
    "paper-set2 structured": {"name": "paper-set2", "design": {"bound": "structured"}},
}


@pytest.mark.parametrize("case", list(CASES))
def test_identical_variants_equal_copies_of_the_single_run(case):
    kw = dict(CASES[case])
    sc = scenario(kw.pop("name", case), **kw)
    ref = simulate(sc)
    n = 3
    run = batch.run_batch(sc, variants.draw_variants(sc, {}, n), record=True)
    assert run.traces is not None
    np.testing.assert_array_equal(run.traces["t"], ref.traces["t"])
    for key in TRACE_KEYS:
        got = run.traces[key]
        assert got.shape == (ref.traces[key].size, n), key
        for i in range(n):
            np.testing.assert_allclose(
                got[:, i], ref.traces[key], rtol=1e-9, atol=1e-9, err_msg=key
            )
    for i in range(n):
        same_metrics(run.metrics_of(i), ref.metrics)
    assert run.length.tolist() == [ref.traces["t"].size] * n
    assert run.feasible.all() == ref.feasible


def test_varied_plants_equal_the_scalar_loop_with_that_plant():
    sc = scenario("paper-set2")
    vary = variants.parse_vary(
        "c=772:1127,S12=±20%,V1=±20%,V2=±20%,S1=±10%,S2=±10%,Rw=±10%,"
        "d0=±5%,tau_a1=±40%,tau_a2=±40%",
        variants.nominal(sc),
    )
    p = variants.draw_variants(sc, vary, 4, seed=3)
    sw = sweep.run_sweep(sc, p)
    for i in range(4):
        ref = simulate(sc, true_plant=variants.variant_plant(sc, p, i))
        same_metrics(sw.run.metrics_of(i), ref.metrics)


def test_per_variant_heat_limits_and_delays_equal_the_scalar_loop():
    sc = scenario("rig-saturation")
    vary = variants.parse_vary(
        "c=772:1127,p_max1=90000:140000,p_max2=60000:90000,delay=0:0.35", variants.nominal(sc)
    )
    p = variants.draw_variants(sc, vary, 3, seed=2)
    p["delay"][0] = 0.0  # one without a delay among delayed ones
    sw = sweep.run_sweep(sc, p)
    for i in range(3):
        ref = simulate(sc, true_plant=variants.variant_plant(sc, p, i))
        same_metrics(sw.run.metrics_of(i), ref.metrics)
    # the limits bite: the variant with the lowest Tf1 limit peaks just under it (lag)
    lo = int(np.argmin(p["p_max1"]))
    assert 0.98 * p["p_max1"][lo] < sw.run.metrics["Tf1_peak_W"][lo] <= p["p_max1"][lo]


@pytest.mark.parametrize("ramp_s", [0.0, 40.0])
def test_stopped_variants_equal_the_scalar_loop(ramp_s):
    """Infeasible design, no command limit: temperatures leave ±5000 K at different times
    (inside the ramp for ramp_s = 40 s, where the sweep re-runs the scalar loop)."""
    sc = scenario(
        "paper-set1-wide",
        duration=30.0,
        design={"command_limit_W": 1e12},
        references=[Reference(channel=1, t=10.0, value=650.0, ramp_s=ramp_s)],
    )
    p = variants.draw_variants(sc, variants.parse_vary("c=300:2000", {}), 4, grid=True)
    sw = sweep.run_sweep(sc, p, force=True)
    assert sw.run.metrics["diverged"].all()
    assert (sw.run.length < 3001).all()  # every one stopped early
    assert bool(sw.rerun) == (ramp_s > 0)
    for i in range(4):
        ref = simulate(sc, force=True, true_plant=variants.variant_plant(sc, p, i))
        assert ref.traces["t"].size == sw.run.length[i]
        same_metrics(sw.run.metrics_of(i), ref.metrics)


def test_batch_law_flags_what_the_scalar_law_refuses():
    sc = load_scenario("paper-set1")
    from hil.analysis import build

    smc = build.design(sc)
    v = BatchSMC(smc)
    out = v.step(np.array([500.0, -300.0]), np.array([700.0, 700.0]), 650.0, 700.0)
    assert out.fail.tolist() == [False, True]
    with pytest.raises(ValueError):
        smc.step(-300.0, 700.0, 650.0, 700.0)


def test_sweep_refuses_an_infeasible_design():
    from hil.errors import InfeasibleDesign

    sc = scenario("paper-set1-wide")
    with pytest.raises(InfeasibleDesign):
        sweep.run_sweep(sc, variants.draw_variants(sc, {}, 2))


# ----------------------------------------------------------------- variants


def test_vary_specs_and_draws():
    base = variants.nominal(load_scenario("paper-set2"))
    v = variants.parse_vary(["c=772:1127, S12=±20%", "tau_a2=+-50%", "Rw=10%"], base)
    assert (v["c"].lo, v["c"].hi) == (772.0, 1127.0)
    assert v["S12"].lo == pytest.approx(3.2) and v["S12"].hi == pytest.approx(4.8)
    assert (v["tau_a2"].lo, v["tau_a2"].hi) == pytest.approx((2.5, 7.5))
    assert (v["Rw"].lo, v["Rw"].hi) == pytest.approx((0.18, 0.22))
    sc = load_scenario("paper-set2")
    a = variants.draw_variants(sc, v, 500, seed=7)
    b = variants.draw_variants(sc, v, 500, seed=7)
    for k in variants.PARAMS:
        np.testing.assert_array_equal(a[k], b[k])
    assert a["c"].min() >= 772.0 and a["c"].max() <= 1127.0
    assert np.all(a["V1"] == 8.0)  # not varied: nominal
    g = variants.draw_variants(sc, v, 5, grid=True)
    np.testing.assert_allclose(g["c"], np.linspace(772.0, 1127.0, 5))


@pytest.mark.parametrize(
    "spec, names",
    [
        ("x=1:2", "x=1:2"),
        ("c=1127:772", "c=1127:772"),
        ("c=abc", "c=abc"),
        ("S12=±120%", "S12=±120%"),
        ("c=772:1127,V1", "V1"),
        ("c=0:100", "c=0:100"),
        ("c=1:2,c=3:4", "c=3:4"),
    ],
)
def test_bad_vary_is_a_one_line_config_error(spec, names, capsys):
    with pytest.raises(ConfigError, match=f"bad item '{names}'"):
        variants.parse_vary(spec, variants.nominal(load_scenario("paper-set2")))
    rc = main(["sweep", "--scenario", "paper-set2", "--samples", "2", "--vary", spec])
    err = capsys.readouterr().err.strip()
    assert rc == EXIT_CONFIG
    assert err.startswith("error: --vary: bad item") and names in err and "\n" not in err


# ----------------------------------------------------------------- the CLI


def test_sweep_of_the_nominal_plant_equals_hil_simulate(tmp_path, capsys):
    # paper-set2 as a scenario file, shortened to 60 s to keep the test fast
    text = (SCENARIO_DIR / "paper-set2.toml").read_text()
    assert "duration_s = 200.0" in text
    path = tmp_path / "set2-60s.toml"
    path.write_text(text.replace("duration_s = 200.0", "duration_s = 60.0"))
    assert main(["simulate", "--scenario", str(path), "--json"]) == 0
    sim = json.loads(capsys.readouterr().out)
    assert (
        main(
            [
                "sweep",
                "--scenario",
                str(path),
                "--samples",
                "1",
                "--vary",
                "none",
                "--json",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    row = out["worst"][0]
    same_metrics({k: row[k] for k in METRIC_KEYS}, {k: sim[k] for k in METRIC_KEYS})
    with (tmp_path / "sweep.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 1
    for k in METRIC_KEYS:
        if k == "diverged":
            assert rows[0][k] == str(sim[k])
        elif sim[k] is None:
            assert rows[0][k] == ""
        else:
            assert float(rows[0][k]) == pytest.approx(sim[k], rel=1e-12)
    summ = json.loads((tmp_path / "summary.json").read_text())
    assert summ["diverged_fraction"] == 0.0 and summ["samples"] == 1


def test_cli_sweep_json_reports_distributions():
    proc = subprocess.run(
        [str(HIL), "sweep", "--scenario", "paper-set2", "--samples", "20", "--json"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["samples"] == 20
    assert out["diverged_fraction"] == 0.0  # c over the design's own [cmin, cmax]
    assert out["vary"]["c"]["lo"] == 772.0 and out["vary"]["c"]["hi"] == 1127.0
    for k in METRIC_KEYS:
        if k == "diverged":
            continue
        d = out["metrics"][k]
        assert {"min", "p5", "median", "p95", "max", "n"} <= set(d)
        if d["n"]:
            assert d["min"] <= d["p5"] <= d["median"] <= d["p95"] <= d["max"]
    assert out["metrics"]["dT2_max_dev_K"]["max"] < 0.05
    assert len(out["worst"]) == 5 and "c" in out["worst"][0]


def test_analyze_map_writes_a_png(tmp_path, capsys):
    png = tmp_path / "map.png"
    assert main(["analyze", "--scenario", "paper-set2", "--map", "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert str(png) in capsys.readouterr().out


def test_feasibility_maps_follow_eq_72():
    from hil.analysis.feasibility import feasibility_maps

    m = feasibility_maps(load_scenario("paper-set1"), points=5)
    assert np.allclose(m.lambda_max, 0.2299222797927461)  # D11 = D22 = λmax everywhere
    lo, hi = np.meshgrid(m.cmin, m.cmax)
    ok = np.isfinite(m.plane_lambda_max)
    assert np.array_equal(m.plane_lambda_max[ok] < 1.0, (hi < 3.0 * lo)[ok])
    assert [c.x for c in m.cones] == [(500.0, 700.0), (650.0, 700.0)]
    assert m.cones[0].k10 == pytest.approx(6.79991, abs=1e-5)
    assert m.cones[0].k20 == pytest.approx(17.12972, abs=1e-5)
    assert math.isinf(m.cones_other[0].A)  # structured: no k1,max


# ----------------------------------------------------------------- the structured bound


def test_structured_bound_is_exact_diagonal_and_lowers_k2_only():
    unc = Uncertainty(772.0, 1127.0)
    kp = KilnParams()
    eq = KilnSMC(kiln=kp, unc=unc, eta=(0.1, 0.1), phi=(1.0, 1.0))
    st = KilnSMC(kiln=kp, unc=unc, eta=(0.1, 0.1), phi=(1.0, 1.0), bound="structured")
    a, b = eq.step(500.0, 700.0, 500.0, 700.0), st.step(500.0, 700.0, 500.0, 700.0)
    assert (b.d11, b.d12, b.d21, b.d22) == (unc.rel, 0.0, 0.0, unc.rel)
    assert a.d21 == pytest.approx(0.29566, abs=1e-5) and a.k20 == pytest.approx(17.12972, abs=1e-5)
    assert b.k10 == a.k10 and b.k20 < a.k20 and math.isinf(b.k1_max)
    # a valid majorant: the true Δ = (ĉ/c - 1)·I for every c in [cmin, cmax]
    for c in np.linspace(unc.cmin, unc.cmax, 11):
        assert abs(unc.c_hat / c - 1.0) <= unc.rel + 1e-15
    d = majorant_2x2(bounds(eq.coeffs, unc, 500.0, 700.0))
    assert eq.majorant(bounds(eq.coeffs, unc, 500.0, 700.0)) == d  # the default is eq. 29
    with pytest.raises(ValueError, match="bound"):
        KilnSMC(kiln=kp, unc=unc, eta=(0.1, 0.1), phi=(1.0, 1.0), bound="tight")


def test_design_bound_key_in_scenarios():
    sc = load_scenario("paper-set2")
    assert sc.design.bound == "eq29"
    data = sc.model_dump()
    data["design"]["bound"] = "structured"
    assert Scenario.model_validate(data).design.bound == "structured"
    data["design"]["bound"] = "tight"
    with pytest.raises(ValueError):
        Scenario.model_validate(data)


def test_per_variant_designs_equal_the_scalar_loop_with_that_design():
    """The design-study hook: cmin/cmax arrays give each variant its own design."""
    sc = scenario("paper-set1")
    cmin = np.array([633.0, 422.0])  # cmax/cmin = 2 and 3.5 around ĉ = 949.5
    cmax = np.array([1266.0, 1477.0])
    p = variants.draw_variants(sc, {}, 2)
    run = batch.run_batch(sc, p, cmin=cmin, cmax=cmax)
    for i in range(2):
        d = scenario("paper-set1", design={"cmin": float(cmin[i]), "cmax": float(cmax[i])})
        same_metrics(run.metrics_of(i), simulate(d, force=True).metrics)
