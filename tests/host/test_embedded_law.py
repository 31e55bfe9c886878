"""The C reference controller against the Python core, offline (ctypes, one call each).

- the law: 10^5 random states, references, rates and designs (uncertainty ranges,
  η, φ, cone tunings, both majorants) inside the envelope give the same commands and
  gains as :meth:`KilnSMC.step` to 1e-9 relative (in practice bit for bit);
- E2E: the CRC and the counter monitor agree with :mod:`hil.protocol.e2e`;
- the parameter file carries the scenario's design, and the program refuses an
  infeasible one naming the condition.
"""

from __future__ import annotations

import ctypes
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controller.law.cone import ConeTuning, Ramp
from controller.law.kiln import KilnSMC, Uncertainty
from hil.analysis import build as design_build
from hil.config.schema import load_rig, load_scenario
from hil.errors import EXIT_INFEASIBLE
from hil.protocol.e2e import CounterMonitor, Verdict, e2e_crc
from hil.protocol.e2e_sm import E2EReceiver, P01Config, P01Status, SMConfig, SMState
from hil.rig.embedded import params_text
from plant_emulator.model.kiln import Coeffs, KilnParams
from tests.support import embedded as emb

N = 100_000
N_DESIGNS = 64
RTOL = 1e-9
KILN = KilnParams()
COEFFS = Coeffs.of(KILN)
VERDICTS = [
    Verdict.INITIAL,
    Verdict.OK,
    Verdict.OK_SOME_LOST,
    Verdict.REPEATED,
    Verdict.WRONG_SEQUENCE,
    Verdict.INVALID,
]


def _ramp(rng: np.random.Generator, lo: float, hi: float) -> Ramp:
    e_lo = float(rng.uniform(0.0, 0.5))
    return Ramp(lo=lo, hi=hi, e_lo=e_lo, e_hi=e_lo + float(rng.uniform(0.01, 3.0)))


def _designs(rng: np.random.Generator) -> list[KilnSMC]:
    out = []
    for i in range(N_DESIGNS):
        cmin = float(rng.uniform(600.0, 950.0))
        cmax = cmin * float(rng.uniform(1.02, 3.3))  # rel up to 1.15: some infeasible
        if i % 4 == 0:
            tuning = ConeTuning(sigma=Ramp(1.0, 1.0, 0.0, 1.0), eps=Ramp(0.0, 0.0, 0.0, 1.0))
        else:
            tuning = ConeTuning(
                sigma=_ramp(rng, 1.0, float(rng.uniform(1.0, 4.0))),
                eps=_ramp(rng, float(rng.uniform(0, 1)), float(rng.uniform(0, 1))),
                sigma_on=int(rng.integers(1, 3)),
                eps_on=int(rng.integers(1, 3)),
            )
        out.append(
            KilnSMC(
                kiln=KILN,
                unc=Uncertainty(cmin, cmax),
                eta=(float(rng.uniform(0.05, 0.5)), float(rng.uniform(0.05, 0.5))),
                phi=(float(rng.uniform(0.2, 3.0)), float(rng.uniform(0.2, 3.0))),
                tuning=tuning,
                bound="structured" if i % 3 == 0 else "eq29",
            )
        )
    return out


def _c_design(smc: KilnSMC) -> emb.Design:
    t = smc.tuning
    k = smc.coeffs
    return emb.Design(
        Tamb=k.Tamb,
        a1=k.a1,
        a2=k.a2,
        A=k.A,
        B=k.B,
        C=k.C,
        cmin=smc.unc.cmin,
        cmax=smc.unc.cmax,
        eta=(ctypes.c_double * 2)(*smc.eta),
        phi=(ctypes.c_double * 2)(*smc.phi),
        sigma=emb.Ramp(t.sigma.lo, t.sigma.hi, t.sigma.e_lo, t.sigma.e_hi, t.sigma_on, 0),
        eps=emb.Ramp(t.eps.lo, t.eps.hi, t.eps.e_lo, t.eps.e_hi, t.eps_on, 0),
        sigma_override=math.nan,
        command_limit_W=4e6,
        bound=1 if smc.bound == "structured" else 0,
    )


@pytest.fixture(scope="module")
def random_law() -> dict[str, np.ndarray]:
    """10^5 rows through both laws: the C one in one call, the Python one row by row."""
    rng = np.random.default_rng(20190110)
    designs = _designs(rng)
    idx = rng.integers(0, N_DESIGNS, N)
    x1 = rng.uniform(400.0, 800.0, N)
    x2 = rng.uniform(500.0, 900.0, N)
    # errors from deep inside the boundary layer to far outside it
    e1 = rng.choice([-1, 1], N) * 10.0 ** rng.uniform(-4, 2.3, N)
    e2 = rng.choice([-1, 1], N) * 10.0 ** rng.uniform(-4, 2.3, N)
    rates = rng.uniform(-2.0, 2.0, (N, 2)) * (rng.random((N, 1)) < 0.5)
    inputs = np.column_stack([x1, x2, x1 - e1, x2 - e2, rates])
    out, rc = emb.law_batch([_c_design(d) for d in designs], idx, inputs)
    py = np.empty((N, 6))
    py_fail = np.empty(N, dtype=bool)
    for i in range(N):
        o = designs[idx[i]].step(*inputs[i])
        py[i] = (o.u1, o.u2, o.k1, o.k2, o.lambda_max, o.k1_max)
        py_fail[i] = o.failing is not None
    return {"c": out, "rc": rc, "py": py, "py_fail": py_fail}


def _rel(c: np.ndarray, p: np.ndarray) -> np.ndarray:
    both_inf = np.isinf(c) & np.isinf(p) & (np.sign(c) == np.sign(p))
    with np.errstate(invalid="ignore"):
        err = np.abs(c - p) / np.maximum(np.abs(p), 1e-300)
    return np.where(both_inf | (c == p), 0.0, err)


def test_law_heat_commands_match_python_to_1e9(random_law: dict[str, np.ndarray]) -> None:
    c, py = random_law["c"], random_law["py"]
    assert (random_law["rc"] == 0).all()
    for j, name in enumerate(("u1", "u2")):
        rel = _rel(c[name], py[:, j])
        assert rel.max() <= RTOL, f"{name}: max relative difference {rel.max():.3g}"
    # the sample exercises both sides of the boundary layer and of feasibility
    assert 0 < random_law["py_fail"].sum() < N


def test_law_gains_and_feasibility_match_python(random_law: dict[str, np.ndarray]) -> None:
    c, py = random_law["c"], random_law["py"]
    for j, name in ((2, "k1"), (3, "k2"), (4, "lambda_max"), (5, "k1_max")):
        rel = _rel(c[name], py[:, j])
        assert rel.max() <= RTOL, f"{name}: max relative difference {rel.max():.3g}"
    assert ((c["failing"] != 0) == random_law["py_fail"]).all()


def test_law_is_bitwise_identical(random_law: dict[str, np.ndarray]) -> None:
    """Same operations in the same order: no operation differs, so the doubles are equal."""
    c, py = random_law["c"], random_law["py"]
    assert np.array_equal(c["u1"], py[:, 0]) and np.array_equal(c["u2"], py[:, 1])


def test_law_below_absolute_zero_is_an_error_not_a_command() -> None:
    smc = design_build.design(load_scenario("paper-set2"))
    _out, rc = emb.law_batch([_c_design(smc)], np.zeros(1), np.array([[-300.0, 700, 0, 0, 0, 0]]))
    assert rc[0] == 1
    with pytest.raises(ValueError):
        smc.step(-300.0, 700.0, 0.0, 0.0)


def test_e2e_crc_matches_python() -> None:
    lib = emb.library()
    rng = np.random.default_rng(7)
    for _ in range(2000):
        data_id = int(rng.integers(0, 0x10000))
        data = bytes(rng.integers(0, 256, 8, dtype=np.uint8))
        assert lib.kh_e2e_crc(lib.kh_e2e_seed(data_id), data) == e2e_crc(data_id, data)


def test_e2e_counter_monitor_matches_python_on_random_sequences() -> None:
    lib = emb.library()
    rng = np.random.default_rng(11)
    for max_delta in (1, 2, 3, 14):
        mon = (ctypes.c_int32 * 3)()
        lost = ctypes.c_int32()
        lib.kh_monitor_init(mon, max_delta)
        ref = CounterMonitor(max_delta)
        counter = 0
        for _ in range(3000):
            # mostly in sequence, with repeats, losses, jumps and the invalid 15
            counter = int(
                rng.choice(
                    [(counter + 1) % 15, counter, (counter + 2) % 15, int(rng.integers(0, 16))],
                    p=[0.6, 0.15, 0.1, 0.15],
                )
            )
            got = lib.kh_monitor_check(mon, counter, ctypes.byref(lost))
            want = ref.check(counter)
            assert VERDICTS[got] is want.verdict, (max_delta, counter)
            if want.accepted:
                assert lost.value == want.lost


P01_ORDER = list(P01Status)  # the C enum follows the Python one
SM_ORDER = [SMState.DEINIT, SMState.NODATA, SMState.INIT, SMState.VALID, SMState.INVALID]


@pytest.mark.parametrize(
    ("p01", "sm", "min_gap"),
    [
        (P01Config(), SMConfig(), 0.001),
        (P01Config(3, 1, 1), SMConfig(4, 1, 1, 2, 1, 3, 0), 0.0),
        (P01Config(1, 0, 3), SMConfig(8, 3, 2, 3, 3, 5, 2), 0.004),
    ],
)
def test_e2e_state_machine_matches_python_on_random_sequences(
    p01: P01Config, sm: SMConfig, min_gap: float
) -> None:
    """The C port of hil.protocol.e2e_sm against the Python one: every call's status,
    state and whether the data is used, on counters with losses, repeats, jumps, 15s,
    CRC errors, missing data and frames that come too soon."""
    lib = emb.library()
    rng = np.random.default_rng(p01.max_delta_counter_init * 100 + sm.window_size)
    buf = ctypes.create_string_buffer(lib.kh_sizeof_e2e_rx())
    cfg = (ctypes.c_int32 * 10)(
        p01.max_delta_counter_init,
        p01.max_no_new_or_repeated_data,
        p01.sync_counter_init,
        sm.window_size,
        sm.min_ok_state_init,
        sm.max_error_state_init,
        sm.min_ok_state_valid,
        sm.max_error_state_valid,
        sm.min_ok_state_invalid,
        sm.max_error_state_invalid,
    )
    lib.kh_harness_e2e_init(buf, cfg, min_gap)
    ref = E2EReceiver(p01, sm, min_gap_s=min_gap)
    status, lost = ctypes.c_int32(), ctypes.c_int32()
    counter, t, used = 0, 100.0, 0
    for _ in range(5000):
        event = rng.choice(
            ["next", "repeat", "skip", "jump", "crc", "none"], p=[0.7, 0.06, 0.08, 0.06, 0.05, 0.05]
        )
        if event == "crc":
            lib.kh_e2e_rx_crc_error(buf)
            ref.crc_error()
        elif event == "none":
            assert SM_ORDER[lib.kh_e2e_rx_no_new_data(buf)] is ref.no_new_data()
        else:
            step = {"next": 1, "repeat": 0, "skip": 2}.get(str(event))
            counter = int(rng.integers(0, 16)) if step is None else (counter + step) % 15
            t += 0.01 if rng.random() > 0.05 else 0.0005  # now and then too soon
            ok = lib.kh_e2e_rx_check(buf, counter, t, ctypes.byref(status), ctypes.byref(lost))
            before = dict(ref.counts)
            want = ref.check(counter, t)
            assert bool(ok) == want.accepted
            (grew,) = [k for k, n in ref.counts.items() if n != before.get(k, 0)]
            assert P01_ORDER[status.value].value == grew
            if want.accepted:
                assert lost.value == want.lost
                used += 1
        assert SM_ORDER[lib.kh_harness_e2e_state(buf)] is ref.state
    assert 0 < used < 5000


def test_params_carry_the_validated_design() -> None:
    sc = load_scenario("paper-set2")
    text = params_text(sc, load_rig())
    lines = dict(line.split(" ", 1) for line in text.splitlines() if not line.startswith("#"))
    assert lines["c_range"] == f"{sc.design.cmin!r} {sc.design.cmax!r}"
    assert lines["sigma"] == "1.0 3.0 0.001 0.01 2"
    assert lines["segment"] == "1 10.0 10.0 500.0 650.0"
    assert lines["coeffs"].split()[1] == repr(COEFFS.a1)


def _check(tmp_path: Path, name: str) -> subprocess.CompletedProcess[str]:
    params = tmp_path / f"{name}.params"
    params.write_text(params_text(load_scenario(name), load_rig()))
    return subprocess.run(
        [str(emb.built().program), "--params", str(params), "--check"],
        capture_output=True,
        text=True,
        timeout=30,
    )


def test_program_refuses_the_infeasible_design_naming_the_condition(tmp_path: Path) -> None:
    res = _check(tmp_path, "paper-set1-wide")
    assert res.returncode == EXIT_INFEASIBLE
    assert "SMC design not feasible: D11 < 1 (eq. 25) (value 1.0117)" in res.stderr
    assert "no heat is sent" in res.stderr


def test_program_accepts_the_feasible_designs(tmp_path: Path) -> None:
    for name in ("paper-set1", "paper-set2"):
        res = _check(tmp_path, name)
        assert res.returncode == 0, res.stderr


def test_program_names_a_bad_parameter_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.params"
    bad.write_text("scenario x\nc_rnage 1 2\n")
    res = subprocess.run(
        [str(emb.built().program), "--params", str(bad), "--check"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert res.returncode == 3
    assert "bad.params:2: unknown key 'c_rnage'" in res.stderr


def test_a_missing_compiler_is_one_clear_line(tmp_path: Path) -> None:
    env = {
        "PATH": str(tmp_path),  # no gcc, no cc
        "HOME": str(tmp_path),
        "XDG_CACHE_HOME": str(tmp_path / "cache"),
    }
    res = subprocess.run(
        [sys.executable, "-m", "hil.cli", "embedded", "build"],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert res.returncode == 1
    assert res.stderr.startswith("error: no C compiler found (gcc or cc, or $CC)")
    assert "build-essential" in res.stderr and "Traceback" not in res.stderr
