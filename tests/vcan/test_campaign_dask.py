"""``hil campaign --scheduler local:1``: the fault runs as tasks on a Dask worker (inside
the guest, on vcan0), judged into the same report as a local campaign.

Expected behaviour (docs/sweep.md, "Campaigns on a cluster"): the runs are independent,
so a campaign whose fault runs are Dask tasks gives each fault the verdict the local
campaign gives it.  Short, for the sandbox's budget: the same two faults, 2 s in a 10 s
run after a baseline, no bad input, run locally and on a local cluster of one worker:
kiln 1's sensor out of range (the controller goes SAFE/SENSOR_INVALID, heat off) and
the plant's frames silenced (SAFE/SENSOR_STALE), each with the plant inside its
envelope and no safety violation.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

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

[[faults]]
kind = "silence"
start_s = 4.0
duration_s = 2.0
"""


def campaign(tmp: Path, *where: str) -> tuple[subprocess.CompletedProcess, Path]:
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
            *where,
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


def verdicts(report: dict) -> list[tuple]:
    """Per fault what the campaign concluded: detected in k of N, by which mechanism,
    safety, and the campaign's verdict."""
    return [report["verdict"]] + [
        (
            e["fault"],
            e["detected_k"],
            e["n"],
            e["safety"],
            tuple(
                (d["by"], d["state"], d["fault_code"])
                for r in e["replicates"]
                if (d := r.get("detected"))
            ),
        )
        for e in report["faults"]
    ]


def test_distributed_campaign_gives_the_local_verdict(tmp_path: Path) -> None:
    runs = {}
    for name, where in (("local", ()), ("dask", ("--scheduler", "local:1"))):

        def attempt(n: int, name: str = name, where: tuple[str, ...] = where) -> Any:
            return campaign(tmp_path / f"{name}{n}", *where)

        (res, out), note = rigproc.unstarved(
            attempt,
            invalid,
            "campaign",
            lambda r: str(r[1]),
        )
        print(name, note)
        assert (out / "campaign.json").exists(), res.stderr[-3000:]
        report = json.loads((out / "campaign.json").read_text())
        assert res.returncode == 0, (name, report["violations"], res.stderr[-3000:])
        runs[name] = (report, out)
    report, out = runs["dask"]
    assert verdicts(report) == verdicts(runs["local"][0])
    assert report["violations"] == []
    oor_entry, silence_entry = report["faults"]
    assert oor_entry["fault"] == "sensor_out_of_range:4:2:channel=1,value_K=2500"
    for entry, code in ((oor_entry, "SENSOR_INVALID"), (silence_entry, "SENSOR_STALE")):
        assert entry["detected_k"] == 1 and entry["safety"] == "held", entry
        (r,) = entry["replicates"]
        d = r.get("detected")
        assert d and d["by"] == "controller" and d["state"] == "SAFE", r
        assert d["fault_code"] == code, r  # the mechanism expected for it
        assert r["envelope_ok"] and r["safety_violations"] == []
    # the run's directory is under the campaign's, as a local campaign's
    assert (out / "01-sensor_out_of_range" / "up.log").is_file()
