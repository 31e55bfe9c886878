"""``hil campaign --scheduler local:1``: the fault runs as tasks on a Dask worker (inside
the guest, on vcan0), judged into the same report as a local campaign.

Expected behaviour (docs/sweep.md, "Campaigns on a cluster"): the runs are independent,
so a campaign whose fault runs are Dask tasks gives each fault the verdict the local
campaign gives it.  Short, for the sandbox's budget: a baseline and one fault, 2 s in
a 10 s run, no bad input: kiln 1's sensor out of range, which the local campaign
judges detected by the controller (it goes SAFE, heat off) with the plant inside its
envelope and no safety violation.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support import rigproc

pytestmark = pytest.mark.vcan
pytest.importorskip("distributed")

FAULTS = """\
[[faults]]
kind = "sensor_out_of_range"
start_s = 4.0
duration_s = 2.0
channel = 1
"""


def campaign(tmp: Path) -> tuple[subprocess.CompletedProcess, Path]:
    tmp.mkdir()
    faults = tmp / "faults.toml"
    faults.write_text(FAULTS)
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
            "10",
            "--speed",
            "2",
            "--no-bad-input",
            "--replicates",
            "1",
            "--scheduler",
            "local:1",
        ],
        cwd=rigproc.ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    return res, out


def invalid(run: tuple[subprocess.CompletedProcess, Path]) -> str | None:
    """The campaign INVALID (exit 6): a run did not keep real time, the host starved
    the guest (rigproc.unstarved makes it again)."""
    f = run[1] / "campaign.json"
    if not f.exists():
        return None
    report = json.loads(f.read_text())
    return f"INVALID runs {report['invalid_runs']}" if report.get("verdict") == "INVALID" else None


def test_distributed_campaign_gives_the_local_verdict(tmp_path: Path) -> None:
    (res, out), note = rigproc.unstarved(
        lambda n: campaign(tmp_path / f"attempt{n}"), invalid, "campaign", lambda r: str(r[1])
    )
    print(note)
    assert (out / "campaign.json").exists(), res.stderr[-3000:]
    report = json.loads((out / "campaign.json").read_text())
    assert res.returncode == 0, (report["violations"], res.stderr[-3000:])
    assert report["violations"] == []
    (entry,) = report["faults"]
    assert entry["fault"] == "sensor_out_of_range:4:2:channel=1,value_K=2500"
    assert entry["detected_k"] == 1 and entry["safety"] == "held", entry
    (oor,) = entry["replicates"]
    d = oor.get("detected")
    assert d and d["by"] == "controller" and d["state"] == "SAFE", oor
    assert d["fault_code"] == "SENSOR_INVALID", oor  # the mechanism expected for it
    assert oor["envelope_ok"] and oor["safety_violations"] == []
    # the run's directory is under the campaign's, as a local campaign's
    assert (out / "01-sensor_out_of_range" / "up.log").is_file()
