"""Plant FMUs: the kilns exported (``hil fmu export``) and any FMU behind the bus.

- the exported FMU passes fmpy's validation, and ``fmpy.simulate_fmu`` of it agrees
  with the built-in model on the same input sequence (lags, saturation, delay);
- ``hil simulate`` with the exported FMU as the plant gives the built-in plant's run;
- a plant FMU written here with pythonfmu directly (not by the exporter), with
  another structure (walls that store heat: two more states; °C and kW), runs behind the bus:
  emulator and controller in-process on python-can's virtual bus, stepped in lockstep
  on a fake clock, against what that model gives when stepped without the FMU;
- FMUs the rig cannot use are refused at load, naming the file and what is wrong;
- an FMU that fails while stepping puts the plant in FAULT (heat off, sensors FAILED)
  and says so, and the trace is kept.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap
import uuid
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

fmpy = pytest.importorskip("fmpy")  # the [fmu] extra, part of [test]
from fmpy.validation import validate_fmu  # noqa: E402
from pythonfmu.builder import FmuBuilder  # noqa: E402

from controller.daemon import Controller  # noqa: E402
from hil.analysis import build  # noqa: E402
from hil.analysis.simulation import simulate  # noqa: E402
from hil.config.schema import Scenario, load_rig, load_scenario, load_scenario_file  # noqa: E402
from hil.errors import ConfigError  # noqa: E402
from hil.protocol.codec import Codec  # noqa: E402
from hil.protocol.enums import CtrlState, PlantMode, SensorStatus  # noqa: E402
from hil.runtime.events import EventLog, read_events  # noqa: E402
from hil.runtime.loop import Tick  # noqa: E402
from plant_emulator.daemon import Emulator  # noqa: E402
from plant_emulator.fmu.export import export_fmu  # noqa: E402
from plant_emulator.fmu.load import FmuPlant  # noqa: E402
from plant_emulator.model.kiln import PlantState, steady_state_input  # noqa: E402
from tests.support import rigproc  # noqa: E402
from tests.support.stepping import FakeClock, virtual_pair  # noqa: E402

CODEC = Codec()
RIG = load_rig()
SC = load_scenario("paper-set2")
STEP = RIG.emulator.step_s
#: The lockstep run's length (s of control) and the HIL-vs-offline tolerances of
#: tests/vcan/test_rig.py: the bus quantises dT to 1 mK and the heat to 0.5 W, and the
#: controller's bumpless takeover slews from the delivered heat.
SPAN = 60.0
RISE_TOL_S = 0.5
DT2_DEV_TOL_K = 0.05
HEAT_TOL = 0.02


def with_plant(sc: Scenario, **plant: Any) -> Scenario:
    return sc.model_copy(update={"plant": sc.plant.model_copy(update=plant)})


def build_slave(tmp: Path, module: str, source: str) -> Path:
    """An FMU built by pythonfmu from ``source`` (module name unique per test run)."""
    d = tmp / f"src-{module}"
    d.mkdir()
    script = d / f"{module}.py"
    script.write_text(textwrap.dedent(source))
    try:
        return Path(FmuBuilder.build_FMU(script, dest=tmp))
    finally:
        while str(d) in sys.path:
            sys.path.remove(str(d))


def scenario_file(fmu: Path, body: str = "", base: str = "paper-set2") -> Path:
    """The shipped scenario ``base`` with ``[plant] fmu = "../<folder>/<name>.fmu"`` (a
    path relative to the scenario file) and ``body`` appended (a [plant.fmu_map] table,
    say), written in a folder beside the FMU's."""
    text = (Path(build.__file__).parents[2] / "config" / "scenarios" / f"{base}.toml").read_text()
    rel = Path("..") / fmu.parent.name / fmu.name
    text = text.replace("[plant]", f'[plant]\nfmu = "{rel}"', 1)
    sdir = fmu.parent.parent / f"sc-{uuid.uuid4().hex[:6]}"  # beside the FMU's folder
    sdir.mkdir()
    path = sdir / "scenario.toml"
    path.write_text(text + "\n" + textwrap.dedent(body))
    return path


# ----------------------------------------------------------------------------- export

#: A true plant with everything the exporter carries: c_real off the design's ĉ,
#: unequal lags, saturation on both sources and a transport delay.
RICH = with_plant(
    SC,
    c_real=900.0,
    tau_a=(4.0, 7.0),
    p_min=(0.0, 0.0),
    p_max=(130_000.0, 200_000.0),
    transport_delay_s=0.2,
)


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_fmu(SC, tmp_path_factory.mktemp("export") / "kiln.fmu")


def test_exported_fmu_passes_validation_and_carries_the_scenario(exported: Path) -> None:
    assert validate_fmu(str(exported)) == []  # schema, names, structure, units
    md = fmpy.read_model_description(str(exported))
    assert md.fmiVersion == "2.0" and md.coSimulation is not None and md.modelExchange is None
    v = {x.name: x for x in md.modelVariables}
    assert {n for n, x in v.items() if x.causality == "input"} == {"Tf1_cmd", "Tf2_cmd"}
    assert {n for n, x in v.items() if x.causality == "output"} == {
        "dT1",
        "dT2",
        "Tf1_act",
        "Tf2_act",
    }
    assert (v["dT1"].unit, v["Tf1_cmd"].unit, v["c_real"].unit) == ("K", "W", "J/(kg.K)")
    assert float(v["dT1_0"].start) == SC.initial.dT1 and float(v["dT2_0"].start) == SC.initial.dT2
    assert float(v["c_real"].start) == SC.plant.c_real
    assert (v["c_real"].variability, v["V1"].variability) == ("tunable", "fixed")
    # The inputs start at the heat that holds the initial state.
    hold = build.true_plant(SC).state
    assert (float(v["Tf1_cmd"].start), float(v["Tf2_cmd"].start)) == (hold.w1, hold.w2)
    with zipfile.ZipFile(exported) as z:
        shim = z.read("resources/kilnplant.py").decode()
    assert "from plant_emulator.fmu.slave import KilnPlant" in shim  # the emulator's model


#: ``fmpy.simulate_fmu`` in a process of its own: pythonfmu 0.7's instantiate releases a
#: reference it does not own (see plant_emulator.fmu.load), which ``FmuPlant`` makes good
#: but fmpy cannot; a later use of the slave's module in the same process would crash it.
SIMULATE_FMU = """
import sys
import fmpy
import numpy as np

fmu, data, out = sys.argv[1:]
with np.load(data) as z:
    u1, u2, dt = z["u1"], z["u2"], float(z["dt"])
n = u1.size
t = np.arange(n) * dt
sig = np.zeros(2 * n, dtype=[("time", float), ("Tf1_cmd", float), ("Tf2_cmd", float)])
sig["time"][0::2], sig["time"][1::2] = t, t + dt  # zero-order hold
for name, u in (("Tf1_cmd", u1), ("Tf2_cmd", u2)):
    sig[name][0::2] = sig[name][1::2] = u
res = fmpy.simulate_fmu(
    fmu, stop_time=n * dt, output_interval=dt, input=sig,
    output=["dT1", "dT2", "Tf1_act", "Tf2_act"],
)
np.savez(out, **{k: res[k] for k in res.dtype.names})
"""


def test_simulate_fmu_agrees_with_the_built_in_model(tmp_path: Path) -> None:
    fmu = export_fmu(RICH, tmp_path / "rich.fmu")
    dt, n = 0.01, 3000
    rng = np.random.default_rng(7)
    # Piecewise-constant commands, 0.5 s each, beyond the sources' ratings at times.
    u1 = np.repeat(rng.uniform(-2e4, 2.0e5, n // 50), 50)
    u2 = np.repeat(rng.uniform(-2e4, 2.5e5, n // 50), 50)
    t = np.arange(n) * dt
    np.savez(tmp_path / "u.npz", u1=u1, u2=u2, dt=dt)
    (tmp_path / "sim.py").write_text(SIMULATE_FMU)
    run = subprocess.run(
        [
            sys.executable,
            str(tmp_path / "sim.py"),
            str(fmu),
            str(tmp_path / "u.npz"),
            str(tmp_path / "res.npz"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    with np.load(tmp_path / "res.npz") as z:
        res = {k: z[k] for k in z.files}
    plant = build.true_plant(RICH)
    ref = [plant.state]
    for k in range(n):
        ref.append(plant.step(dt, float(u1[k]), float(u2[k]), t=float(t[k])))
    x = np.array([[s.x1, s.x2, s.w1, s.w2] for s in ref])
    assert res["time"].size == n + 1
    err_k = max(np.abs(res["dT1"] - x[:, 0]).max(), np.abs(res["dT2"] - x[:, 1]).max())
    err_w = max(np.abs(res["Tf1_act"] - x[:, 2]).max(), np.abs(res["Tf2_act"] - x[:, 3]).max())
    print(f"\nfmpy.simulate_fmu vs the built-in model, {n} steps: {err_k:.2e} K, {err_w:.2e} W")
    assert err_k <= 1e-9 and err_w <= 1e-6
    # The run exercised what the FMU carries: the ratings clip the commands, and for the
    # first 0.2 s (the delay) the sources still deliver the holding heat.
    assert x[:, 2].min() >= 0.0 > u1.min() and x[:, 2].max() <= 130_000.0 < u1.max()
    assert np.all(x[:21, 2] == x[0, 2]) and x[21, 2] != x[0, 2]
    assert abs(x[-1, 0] - x[0, 0]) > 1.0


def test_hil_simulate_with_the_exported_fmu_is_the_built_in_run(
    exported: Path, tmp_path: Path
) -> None:
    sc = load_scenario_file(scenario_file(exported))
    assert sc.plant.fmu == str(exported.absolute())  # relative to the scenario file
    short = sc.model_copy(update={"duration_s": 40.0})
    with FmuPlant(short) as plant:
        got = simulate(short, true_plant=plant)
    want = simulate(SC.model_copy(update={"duration_s": 40.0}))
    assert not got.why
    for key in ("x1", "x2", "w1", "w2", "u1", "u2"):
        assert np.abs(got.traces[key] - want.traces[key]).max() <= 1e-9, key
    assert got.metrics == want.metrics
    # The pure core never loads it silently: the built-in model is refused for it.
    with pytest.raises(ConfigError, match=r"key .plant\.fmu."):
        build.true_plant(sc)


def test_hil_fmu_cli(exported: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from hil.cli import main

    out = tmp_path / "cli.fmu"
    assert main(["fmu", "export", "--scenario", "rig-unequal-lags", "-o", str(out)]) == 0
    assert validate_fmu(str(out)) == []
    capsys.readouterr()
    assert main(["fmu", "check", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    starts = {v["name"]: v["start"] for v in info["variables"]}
    assert (
        tuple(float(starts[k]) for k in ("tau1", "tau2"))
        == load_scenario("rig-unequal-lags").plant.tau_a
    )
    assert info["mapping"]["dT1"] == "dT1" and info["structure_problems"] == []
    assert main(["fmu", "export", "--scenario", "paper-set2", "-o", str(tmp_path / "x.zip")]) == 3
    assert "must end in .fmu" in capsys.readouterr().err


# ----------------------------------------------------------------------------- a third-party plant

FURNACE = """
    \"\"\"Two kilns written without kiln-hil, with walls that store heat: each outer wall a
    node of its own (capacity CW, half its resistance on either side), so two more
    states than the rig's model; temperatures in degrees Celsius, heat in kW.\"\"\"

    from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real


    class Furnace:
        \"\"\"The model itself, steppable without the FMU.\"\"\"

        V1, V2, S1, S2, S12, D0, RW, TAMB_C, CW = 8.0, 15.6, 16.0, 25.0, 4.0, 1.225, 0.2, 15.0, 5e5

        def __init__(self, c, tau, t1_c, t2_c):
            self.c, self.tau = c, tau
            self.tamb = tamb = self.TAMB_C + 273.15
            self.a1, self.a2 = self.D0 * tamb * self.V1, self.D0 * tamb * self.V2
            self.g1, self.g2 = 2 * self.S1 / self.RW, 2 * self.S2 / self.RW   # each half wall
            self.g12 = self.S12 / (2 * self.RW)
            x1, x2 = t1_c - self.TAMB_C, t2_c - self.TAMB_C
            # At rest: each wall node halfway, the heat that holds the kilns there.
            w1 = 2 * (self.g1 * x1 / 2 + self.g12 * (x1 - x2))
            w2 = self.g2 * x2 / 2 + self.g12 * (x2 - x1) - w1 / 2
            self.s = [x1, x2, x1 / 2, x2 / 2, w1, w2]      # air, walls, delivered heat

        def f(self, s, u1, u2):
            x1, x2, y1, y2, w1, w2 = s
            q12 = self.g12 * (x1 - x2)
            return [
                (self.tamb + x1) / (self.a1 * self.c) * (w1 / 2 - self.g1 * (x1 - y1) - q12),
                (self.tamb + x2) / (self.a2 * self.c) * (w1 / 2 + w2 - self.g2 * (x2 - y2) + q12),
                (self.g1 * (x1 - y1) - self.g1 * y1) / self.CW,
                (self.g2 * (x2 - y2) - self.g2 * y2) / self.CW,
                (u1 - w1) / self.tau,
                (u2 - w2) / self.tau,
            ]

        def advance(self, dt, u1, u2):
            n = max(1, round(dt / 0.005))
            h = dt / n
            for _ in range(n):
                s = self.s
                k1 = self.f(s, u1, u2)
                k2 = self.f([a + h / 2 * b for a, b in zip(s, k1)], u1, u2)
                k3 = self.f([a + h / 2 * b for a, b in zip(s, k2)], u1, u2)
                k4 = self.f([a + h * b for a, b in zip(s, k3)], u1, u2)
                self.s = [a + h / 6 * (p + 2 * q + 2 * r + z)
                          for a, p, q, r, z in zip(s, k1, k2, k3, k4)]


    class FurnaceSlave(Fmi2Slave):
        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.c, self.tau, self.T1_0, self.T2_0 = 1005.0, 5.0, 515.0, 715.0
            for name in ("c", "tau", "T1_0", "T2_0"):
                self.register_variable(Real(name, causality=Fmi2Causality.parameter,
                                            variability=Fmi2Variability.fixed))
            self.model = Furnace(self.c, self.tau, self.T1_0, self.T2_0)
            self.Q1_kW, self.Q2_kW = self.model.s[4] / 1e3, self.model.s[5] / 1e3
            for name in ("Q1_kW", "Q2_kW"):
                self.register_variable(Real(name, causality=Fmi2Causality.input))
            for name, i, scale in (("T1", 0, 1), ("T2", 1, 1), ("P1_kW", 4, 1e3),
                                   ("P2_kW", 5, 1e3)):
                off = Furnace.TAMB_C if scale == 1 else 0.0
                self.register_variable(Real(
                    name, causality=Fmi2Causality.output, variability=Fmi2Variability.continuous,
                    getter=lambda i=i, scale=scale, off=off: self.model.s[i] / scale + off))

        def exit_initialization_mode(self):
            self.model = Furnace(self.c, self.tau, self.T1_0, self.T2_0)

        def do_step(self, current_time, step_size):
            self.model.advance(step_size, self.Q1_kW * 1e3, self.Q2_kW * 1e3)
            return True
"""

FURNACE_MAP = """
[plant.fmu_map]                               # rig value = scale * FMU value + offset
Tf1_cmd = { var = "Q1_kW", scale = 1000.0 }
Tf2_cmd = { var = "Q2_kW", scale = 1000.0 }
dT1 = { var = "T1", offset = -15.0 }          # ΔT (K) from °C at Tamb = 15 °C
dT2 = { var = "T2", offset = -15.0 }
Tf1_act = { var = "P1_kW", scale = 1000.0 }
Tf2_act = { var = "P2_kW", scale = 1000.0 }
"""


class Direct:
    """The third-party model stepped without the FMU, behind the rig's step interface."""

    def __init__(self, module: Any) -> None:
        self.m = module.Furnace(1005.0, 5.0, 515.0, 715.0)

    @property
    def state(self) -> PlantState:
        s = self.m.s
        return PlantState(s[0], s[1], s[4], s[5])

    def step(self, dt: float, u1: float, u2: float, *, t: float = 0.0) -> PlantState:
        self.m.advance(dt, u1, u2)
        return self.state


@pytest.fixture(scope="module")
def furnace(tmp_path_factory: pytest.TempPathFactory) -> tuple[Scenario, Any]:
    """The third-party FMU, its scenario (paper-set2's design, references and rig) and
    the module it was built from (for the model without the FMU)."""
    import importlib.util

    tmp = tmp_path_factory.mktemp("furnace")
    fmu = build_slave(tmp, "furnace_third_party", FURNACE)
    sc = load_scenario_file(scenario_file(fmu, FURNACE_MAP))
    spec = importlib.util.spec_from_file_location(
        "furnace_direct", tmp / "src-furnace_third_party" / "furnace_third_party.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return sc, mod


@pytest.fixture
def buses() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    with virtual_pair("fmu") as pair:
        yield pair


def emulator(sc: Scenario, plant: Any, bus: can.BusABC, fc: FakeClock, tmp: Path) -> Emulator:
    return Emulator(
        scenario=sc,
        rig=RIG,
        plant=plant,
        bus=bus,
        codec=CODEC,
        telemetry=None,
        speed=1.0,
        trace=True,
        events=EventLog(tmp / "emulator.events.jsonl", source="emulator"),
        clock=fc.clock(),
    )


def lockstep(
    sc: Scenario, plant: Any, buses: tuple[can.BusABC, can.BusABC], tmp: Path, span: float
) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """Emulator and controller on the virtual bus, tick by tick on one fake clock (the
    controller's cycle just after the plant's tick, as phase-locked on the rig) for
    ``span`` s of control; (the emulator's trace, its summary, the controller's)."""
    fc = FakeClock()
    emu = emulator(sc, plant, buses[0], fc, tmp)
    ctl = Controller(
        scenario=sc,
        rig=RIG,
        bus=buses[1],
        codec=CODEC,
        telemetry=None,
        speed=1.0,
        events=EventLog(tmp / "controller.events.jsonl", source="controller"),
        clock=fc.clock(),
    )
    start = emu.sim_clock.start
    k = 0
    while ctl.t0 is None or k * STEP < ctl.t0 + span + 5 * STEP:
        assert k < 1000 + span / STEP, "the controller never took over"
        fc.now = start + k * STEP
        emu.step(Tick(index=k, deadline=fc.now, wake=fc.now))
        fc.now += 0.0003  # the controller's phase margin after PlantTemps
        ctl.step(Tick(index=k, deadline=fc.now, wake=fc.now))
        k += 1
    assert emu.trace is not None
    tr: dict[str, Any] = emu.trace.arrays()
    tr["control_start"] = emu.control_start
    return tr, emu.summary(), ctl.summary()


def test_a_third_party_fmu_runs_behind_the_bus(
    furnace: tuple[Scenario, Any], buses: tuple[can.BusABC, can.BusABC], tmp_path: Path
) -> None:
    sc, mod = furnace
    with FmuPlant(sc) as plant:
        assert plant.bound["dT1"].var == "T1" and plant.state.x1 == pytest.approx(500.0)
        tr, es, cs = lockstep(sc, plant, buses, tmp_path, SPAN)
    origin = rigproc.control_origin(cs)
    hil = rigproc.trace_metrics(tr, "paper-set2", SPAN, origin=origin)
    # What the model implies: the same loop offline, the model stepped without the FMU,
    # one sample of command delay (the bus).
    offline = sc.model_copy(update={"duration_s": SPAN, "delay_samples": 1})
    implied = simulate(offline, true_plant=Direct(mod)).metrics
    builtin = simulate(SC.model_copy(update={"duration_s": SPAN, "delay_samples": 1})).metrics
    keys = (
        "dT1_rise_time_s",
        "dT2_max_dev_K",
        "Tf1_final_W",
        "Tf2_final_W",
        "dT1_overshoot_K",
        "dT1_final_error_K",
    )
    print(
        "\nthird-party FMU behind the bus: "
        + ", ".join(
            f"{k} {hil[k]:.4g} (model {implied[k]:.4g}, built-in {builtin[k]:.4g})" for k in keys
        )
    )
    assert es["mode"] == "RUNNING" and es["watchdog_trips"] == 0 and "model_error" not in es
    window = (tr["t"] >= tr["control_start"]) & (tr["t"] <= origin + SPAN)
    assert np.all(tr["mode"][window] == PlantMode.RUNNING)
    assert not hil["diverged"] and hil["dT1_final_error_K"] < 1.0
    assert abs(hil["dT1_rise_time_s"] - implied["dT1_rise_time_s"]) <= RISE_TOL_S
    assert abs(hil["dT2_max_dev_K"] - implied["dT2_max_dev_K"]) <= DT2_DEV_TOL_K
    for ch in ("Tf1_final_W", "Tf2_final_W"):
        assert abs(hil[ch] - implied[ch]) <= HEAT_TOL * abs(implied[ch]), ch
    # ... and that is not the built-in plant's: the walls soak up heat, so the step takes
    # more heat and rises later, and the law (no integral action) keeps a residual error
    # inside its boundary layer.
    assert hil["dT1_rise_time_s"] > builtin["dT1_rise_time_s"] + 10 * RISE_TOL_S
    assert hil["Tf1_final_W"] > (1 + 10 * HEAT_TOL) * builtin["Tf1_final_W"]
    assert hil["dT1_final_error_K"] > 10 * builtin["dT1_final_error_K"]


# ----------------------------------------------------------------------------- refused at load


def rewrite(src: Path, dst: Path, edit: Callable[[str], str]) -> Path:
    """A copy of an FMU with its modelDescription.xml edited."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "modelDescription.xml":
                data = edit(data.decode()).encode()
            zout.writestr(item, data)
    return dst


def _model_exchange(xml: str) -> str:
    start = xml.index("<CoSimulation")
    end = xml.index("/>", start) + 2
    return xml[:start] + '<ModelExchange modelIdentifier="KilnPlant"/>' + xml[end:]


def _no_start(xml: str) -> str:
    i = xml.index('name="Tf1_cmd"')
    j = xml.index("start=", i)
    k = xml.index('"', xml.index('"', j) + 1)
    return xml[:j] + xml[k + 1 :]


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("missing", "file not found"),
        ("not a zip", "not an FMU"),
        ("FMI 3.0", "FMI 3.0: the rig steps FMI 2.0 co-simulation FMUs only"),
        ("model exchange", "a model-exchange FMU"),
        ("invalid", 'fails fmpy\'s validation.*"Tf1_cmd".*no start value'),
        ("unmapped", "key 'plant.fmu_map.dT1': the FMU has no variable 'T_kiln1'"),
        ("wrong unit", "key 'plant.fmu_map.dT2': 'Tf2_act' is in 'W', the rig's dT2 in 'K'"),
        ("not an input", "key 'plant.fmu_map.Tf1_cmd': 'dT1' has causality 'output'"),
        ("fault parameter", "key 'plant.fmu_map.c_real'.*no variable 'cp'"),
        ("start value", "key 'plant.fmu_start.nope': the FMU has no variable 'nope'"),
    ],
)
def test_an_fmu_the_rig_cannot_use_is_refused_at_load(
    exported: Path, tmp_path: Path, case: str, message: str
) -> None:
    fmu, body = tmp_path / "bad" / "p.fmu", ""
    fmu.parent.mkdir()
    if case == "not a zip":
        fmu.write_text("not an FMU\n")
    elif case == "FMI 3.0":
        rewrite(exported, fmu, lambda x: x.replace('fmiVersion="2.0"', 'fmiVersion="3.0"'))
    elif case == "model exchange":
        rewrite(exported, fmu, _model_exchange)
    elif case == "invalid":
        rewrite(exported, fmu, _no_start)
    elif case != "missing":
        fmu.write_bytes(exported.read_bytes())
        body = {
            "unmapped": '[plant.fmu_map]\ndT1 = "T_kiln1"\n',
            "wrong unit": '[plant.fmu_map]\ndT2 = "Tf2_act"\n',
            "not an input": '[plant.fmu_map]\nTf1_cmd = "dT1"\n',
            "fault parameter": '[plant.fmu_map]\nc_real = "cp"\n',
            "start value": "[plant.fmu_start]\nnope = 1.0\n",
        }[case]
    sc = load_scenario_file(scenario_file(fmu, body))
    with pytest.raises(ConfigError, match=message) as err:
        FmuPlant(sc).close()
    assert str(fmu) in str(err.value)  # names the file


def test_the_scenario_keys_are_checked(exported: Path, tmp_path: Path) -> None:
    path = scenario_file(exported, '[plant.fmu_map]\ndT9 = "x"\n')
    with pytest.raises(ConfigError, match=r"scenario.toml: key 'plant.fmu_map.dT9': unknown key"):
        load_scenario_file(path)
    path = tmp_path / "no-fmu.toml"
    path.write_text(
        (Path(build.__file__).parents[2] / "config" / "scenarios" / "paper-set2.toml").read_text()
        + '\n[plant.fmu_map]\ndT1 = "T1"\n'
    )
    with pytest.raises(ConfigError, match=r"no-fmu.toml: key 'plant': .*need fmu"):
        load_scenario_file(path)
    # A plant fault needs its parameter mapped: the exporter's FMU has c_real.
    sc = load_scenario_file(scenario_file(exported))
    from hil.faults.spec import parse_faults

    faulty = sc.model_copy(update={"faults": parse_faults(["plant_c_step:1:5:factor=1.2"])})
    with FmuPlant(faulty) as plant:
        plant.set_params(c=1200.0)
        assert plant.c == 1200.0
        got = plant.step(1.0, *steady_state_input(plant.coeffs, 500.0, 700.0), t=0.0)
    assert got.x1 == pytest.approx(500.0, abs=1e-9)  # at rest: c changes nothing there


# ------------------------------------------------------------------- failing while stepping

FAILING = '''
    """A plant that works for 0.5 s, then raises inside its step."""

    from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real


    class Brittle(Fmi2Slave):
        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.Tf1_cmd, self.Tf2_cmd, self.dT1, self.dT2 = 76000.0, 51500.0, 500.0, 700.0
            for name in ("Tf1_cmd", "Tf2_cmd"):
                self.register_variable(Real(name, causality=Fmi2Causality.input))
            for name in ("dT1", "dT2"):
                self.register_variable(Real(name, causality=Fmi2Causality.output,
                                            variability=Fmi2Variability.continuous))

        def do_step(self, current_time, step_size):
            if current_time >= 0.5:
                raise RuntimeError("thermocouple table exhausted")
            self.dT1 += 1e-6 * (self.Tf1_cmd - 76000.0) * step_size
            return True
'''


def test_an_fmu_failing_while_stepping_puts_the_plant_in_fault(
    tmp_path: Path, buses: tuple[can.BusABC, can.BusABC], caplog: pytest.LogCaptureFixture
) -> None:
    fmu = build_slave(tmp_path, "brittle_plant", FAILING)
    sc = load_scenario_file(scenario_file(fmu))
    fc = FakeClock()
    emu_bus, bus = buses
    heat = CODEC.encoder("HeatCmd")
    decoder = CODEC.decoder(("PlantTemps", "PlantStatus", "PlantClock", "PlantSession"))
    frames: list[tuple[int, str, dict[str, Any]]] = []
    with FmuPlant(sc) as plant:
        emu = emulator(sc, plant, emu_bus, fc, tmp_path)
        start = emu.sim_clock.start
        for k in range(100):
            bus.send(heat.encode(CtrlState=int(CtrlState.RUNNING), Tf1_cmd=90e3, Tf2_cmd=50e3))
            fc.now = start + k * STEP
            emu.step(Tick(index=k, deadline=fc.now, wake=fc.now))
            while (msg := bus.recv(timeout=0.0)) is not None:
                d = decoder.decode(msg)
                frames.append((k, d.name, d.signals))
        assert plant.failure is not None and "thermocouple table exhausted" in plant.failure
    tr = emu.trace.arrays()  # type: ignore[union-attr]
    fault = np.flatnonzero(tr["mode"] == PlantMode.FAULT)
    # The step over [0.5, 0.51) failed: the tick at 0.51 s is the first in FAULT, and
    # every one after it; heat off from then on, the trace kept to the end.
    assert fault[0] == 51 and np.array_equal(fault, np.arange(51, 100))
    assert np.all(tr["u1"][fault] == 0.0) and np.all(tr["u2"][fault] == 0.0)
    assert np.all(tr["u1"][5:51] == 90e3)  # running on the commands until then
    assert np.all(tr["x1"][fault] == tr["x1"][50]) and math.isfinite(tr["x1"][-1])
    temps = [(k, s["SensorStatus"]) for k, n, s in frames if n == "PlantTemps"]
    assert {s for k, s in temps if k >= 51} == {SensorStatus.FAILED}
    assert {s for k, s in temps if k < 51} == {SensorStatus.OK}
    status = [s["PlantMode"] for k, n, s in frames if n == "PlantStatus" and k >= 60]
    assert status and set(status) == {PlantMode.FAULT}
    s = emu.summary()
    assert s["mode"] == "FAULT" and "thermocouple table exhausted" in str(s["model_error"])
    assert "the plant model failed" in caplog.text and "heat off" in caplog.text
    emu.node.events.close()  # type: ignore[union-attr]
    f = tmp_path / "emulator.events.jsonl"
    (ev,) = read_events(f, event="plant_model_failed")
    assert ev["t"] == pytest.approx(0.5) and str(fmu) in ev["error"]
    modes = [(e["from"], e["to"]) for e in read_events(f, event="mode")]
    assert modes[-1] == ("RUNNING", "FAULT")
    # Offline, the same FMU ends the run and says why, with the traces up to it.
    with FmuPlant(sc) as plant:
        res = simulate(sc.model_copy(update={"duration_s": 5.0}), true_plant=plant)
    assert res.why.startswith("the plant model failed") and res.traces["t"][-1] == 0.5


def test_hil_up_refuses_a_bad_fmu_before_anything_starts(exported: Path, tmp_path: Path) -> None:
    path = scenario_file(exported, '[plant.fmu_map]\ndT1 = "T_kiln1"\n')
    run = tmp_path / "run"
    out = subprocess.run(
        [sys.executable, "-m", "hil.cli", "up", "--scenario", str(path), "--run-dir", str(run)],
        cwd=Path(build.__file__).parents[2],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 3, out.stderr
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: {exported}: key 'plant.fmu_map.dT1'"), out.stderr
    assert "Traceback" not in out.stderr and not run.exists()  # nothing was started


def test_without_an_fmu_nothing_loads_fmpy_or_pythonfmu() -> None:
    code = (
        "import sys\n"
        "from hil.cli import main\n"
        "import plant_emulator.daemon\n"
        "from hil.config.schema import load_scenario\n"
        "from plant_emulator.fmu.load import true_plant\n"
        "true_plant(load_scenario('paper-set2'))\n"
        "assert main(['simulate', '--scenario', 'paper-set1', '--json']) == 0\n"
        "loaded = sorted(m for m in sys.modules if m.split('.')[0] in ('fmpy', 'pythonfmu'))\n"
        "assert not loaded, loaded\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=Path(build.__file__).parents[2],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    from plant_emulator.fmu.extras import MissingExtra, need

    with pytest.raises(MissingExtra, match=r"needs no_such_fmu_lib.*pip install 'kiln-hil\[fmu\]'"):
        need("no_such_fmu_lib", "a test")
