"""``hil campaign`` end to end on vcan0, short: a baseline and one fault, a little fuzzing;
and a campaign whose runs crash, which must FAIL.

The full default campaign (every fault kind, 3 replicates, 10^5 frames) is run by hand
(docs/faults.md, "The campaign"; its current figures are in docs/results.md, "The
fault campaign"); this keeps CI's share small: one replicate (the band and the
replicates' arithmetic are tests/host/test_campaign_judge.py's), 30 s of control per
run at --speed 2, one fault only the plant can see (the controller killed: the
plant's watchdog, the mechanism expected for it), 5 s from t = 15 s.  (The
controller's own detection, e.g. a sensor out of range going SAFE, is
tests/host/test_faults.py's, in process.)
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from hil.config.schema import load_rig
from hil.studies.rundir import load_trace
from tests.support import rigproc

pytestmark = pytest.mark.vcan

FAULTS = """\
[[faults]]
kind = "kill_controller"
start_s = 15.0
duration_s = 5.0
"""


DURATION_S = 30.0  # per run
STEP_S = load_rig().emulator.step_s
WATCHDOG_S = load_rig().emulator.watchdog_timeout_s


def campaign(
    tmp: Path, *extra: str, faults_toml: str = FAULTS, duration: float = DURATION_S
) -> tuple[subprocess.CompletedProcess, Path]:
    tmp.mkdir()
    faults = tmp / "faults.toml"
    faults.write_text(faults_toml)
    out = tmp / "campaign"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "campaign",
            "--faults",
            str(faults),
            "--out",
            str(out),
            "--duration",
            str(duration),
            "--speed",
            "2",
            "--replicates",
            "1",
            "--json",
            *(extra or ("--fuzz-frames", "5000", "--config-examples", "20")),
        ],
        cwd=rigproc.ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )
    return res, out


def starved(run: tuple[subprocess.CompletedProcess, Path]) -> str | None:
    """A run of the campaign (the baseline or the fault's) that hil up judged INVALID,
    or whose emulator skipped more than rigproc.STARVED_SKIP of the controlled span's
    ticks: the host starved the guest (see rigproc.unstarved), so detection and
    recovery times say nothing."""
    f = run[1] / "campaign.json"
    if not f.exists():
        return None
    report = json.loads(f.read_text())
    if report.get("verdict") == "INVALID":  # hil up's own verdict: it did not keep real time
        return f"INVALID runs {report['invalid_runs']}"
    for r in (report["baseline"], *(x for e in report["faults"] for x in e["replicates"])):
        share = (r["counters"]["overruns"] or 0) * STEP_S / DURATION_S
        if share > rigproc.STARVED_SKIP:
            return f"{r['fault']}: {share:.0%} of the emulator's ticks skipped"
    return None


def test_short_campaign_detects_the_faults_and_keeps_the_plant_safe(tmp_path: Path) -> None:
    (res, out), note = rigproc.unstarved(
        lambda n: campaign(tmp_path / f"attempt{n}"), starved, "campaign", lambda r: str(r[1])
    )
    assert (out / "campaign.md").exists(), res.stderr[-3000:]
    report = json.loads((out / "campaign.json").read_text())
    md = (out / "campaign.md").read_text()
    print("\n" + md + note)
    assert res.returncode == 0, (report["violations"], report["invalid_runs"], res.stderr[-3000:])
    assert report["violations"] == [] and report["verdict"] == "PASS"
    assert "**Verdict: PASS**" in md
    base, (entry,) = report["baseline"], report["faults"]
    (kill,) = entry["replicates"]
    # Detected only through the mechanism expected for it, in 1 of 1 run.
    assert entry["expected"] == ["plant WATCHDOG_TRIPPED"] and entry["detected_k"] == 1
    assert set(entry["detection_s"]) == {"plant WATCHDOG_TRIPPED"}
    assert report["noise_band"]["band_K"] is None  # one run without a fault: no band
    assert entry["effect"]["vs_band"] == "unrated (no band)"
    assert base["envelope_ok"] and base["invalid_applied"] == 0
    # The recorder's counters come from its "recorder" event at exit.
    assert base["recording"].get("received", 0) > 0, base["recording"]
    # The controller killed: the plant's watchdog trips one timeout after the last valid
    # command it received, heat off; the restarted controller resumes.
    # That last command may precede the kill (CI once: a starved controller's, 0.17 s
    # before it), so "how long without a command" is the plant's own figure, from its
    # watchdog_trip event.
    # The plant trips at the first tick it ran after the timeout: a tick it missed (the
    # host took the guest's CPU) delays it, so the bound is on the ticks that ran, counted
    # from the kill (which hil up's supervisor makes at its tick, on its estimate of the
    # plant's clock: the lag is in the report).
    d = kill["detected"]
    assert d and d["by"] == "plant" and d["state"] == "WATCHDOG_TRIPPED"
    tr = load_trace(out / "01-kill_controller")
    assert tr is not None
    tf = tr["t"] - tr["control_start"]
    t_kill = next(e["t"] for e in kill["injected_events"] if e["phase"] == "start")
    t_kill -= tr["control_start"]
    ran = int(((tf > t_kill) & (tf <= t_kill + d["at_s"] + 1e-6)).sum()) * STEP_S
    why = (d, ran, kill.get("injection_lag_s"))
    assert d["at_s"] > 0 and ran <= 1.5, why
    assert d["silent_s"] is not None and d["silent_s"] > WATCHDOG_S, why
    last = d["at_s"] - d["silent_s"]  # the last valid command, from the kill
    ran_after = (
        int(((tf > t_kill + last + WATCHDOG_S) & (tf <= t_kill + d["at_s"] + 1e-6)).sum()) * STEP_S
    )
    assert ran_after <= 2 * STEP_S + 1e-9, why  # tripped at the first tick past the timeout
    assert f"{d['silent_s']:.2f} s after the last command" in md
    assert kill["envelope_ok"] and kill["counters"]["watchdog_trips"] >= 1
    phases = [(e["kind"], e["phase"]) for e in kill["injected_events"]]
    assert phases == [("kill_controller", "start"), ("kill_controller", "end")]
    # Bad input: every fuzzed frame accounted for, every broken file a ConfigError.
    bi = report["bad_input"]
    assert bi["frames"]["counted"] == 5000 and bi["frames"]["none_applied"]
    assert bi["frames"]["armed"]["counted"] == 5000 and bi["frames"]["armed"]["none_applied"]
    assert all(s["tracebacks"] == 0 for s in bi["configs"]["files"].values())
    assert bi["zenoh"]["malformed"] == bi["zenoh"]["sent_malformed"]
    assert "| `kill_controller:15:5` |" in md


def test_the_campaign_fails_a_crashed_run(tmp_path: Path) -> None:
    """A controller that exits at once: every ``hil up`` of the campaign fails as it
    starts.  Before, such runs counted as "no violation"; now each is one, naming the
    run and its log, and the campaign exits 5."""
    fault = '[[faults]]\nkind = "sensor_noise"\nstart_s = 3.0\nduration_s = 2.0\n'
    res, out = campaign(
        tmp_path / "crash",
        "--no-bad-input",
        "--controller-cmd",
        "false",
        faults_toml=fault,
        duration=8.0,
    )
    assert (out / "campaign.json").exists(), res.stderr[-3000:]
    report = json.loads((out / "campaign.json").read_text())
    assert res.returncode == 5, (res.returncode, res.stderr[-3000:])
    assert report["verdict"] == "FAIL" and "campaign FAIL" in res.stderr
    base = [v for v in report["violations"] if v.startswith("baseline [00-baseline]: ")]
    assert base and base[0].startswith("baseline [00-baseline]: hil up exited 5, expected"), base
    assert str(out / "00-baseline" / "up.log") in base[0]
    (entry,) = report["faults"]
    assert entry["safety"] == "VIOLATED"
    assert any("hil up exited 5" in v for v in entry["safety_violations"]), entry
