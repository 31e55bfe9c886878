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


def test_distributed_campaign_gives_the_local_verdict(tmp_path: Path) -> None:
    faults = tmp_path / "faults.toml"
    faults.write_text(FAULTS)
    out = tmp_path / "campaign"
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
            "--scheduler",
            "local:1",
        ],
        cwd=rigproc.ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert (out / "campaign.json").exists(), res.stderr[-3000:]
    report = json.loads((out / "campaign.json").read_text())
    assert res.returncode == 0, (report["violations"], res.stderr[-3000:])
    assert report["violations"] == []
    (oor,) = report["faults"]
    assert oor["fault"] == "sensor_out_of_range:4:2:channel=1,value_K=2500"
    d = oor.get("detected")
    assert d and d["by"] == "controller" and d["state"] == "SAFE", oor
    assert oor["envelope_ok"] and oor["safety_violations"] == []
    # the run's directory is under the campaign's, as a local campaign's
    assert (out / "01-sensor_out_of_range" / "up.log").is_file()
