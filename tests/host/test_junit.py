"""``hil campaign --junit``: a campaign result as JUnit XML that parses and counts right."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from typing import Any

from hil.studies.campaign.junit import junit_xml


def run(fault: str, name: str = "01-run", **kw: Any) -> dict[str, Any]:
    r: dict[str, Any] = {
        "fault": fault,
        "run": name,
        "up_rc": 0,
        "wall_s": 41.5,
        "counters": {"rx_ok": 6000, "rx_bad_crc": 3},
        "peak_dT_K": 851.2,
        "envelope_ok": True,
        "heat_in_rating": True,
        "invalid_applied": 0,
        "recording_complete": True,
        "safety_violations": [],
        "invalid": [],
    }
    if fault != "none":
        r.update(kind=fault.split(":")[0], max_dev_K=0.42, recovery_s=1.5)
    r.update(kw)
    return r


def entry(fault: str, *runs: dict[str, Any], **kw: Any) -> dict[str, Any]:
    """A fault's entry over its replicates, as runner.aggregate makes it."""
    e: dict[str, Any] = {
        "fault": fault,
        "kind": fault.split(":")[0],
        "expected": [],
        "n": len(runs),
        "detected_k": None,
        "detection_s": {},
        "effect": {
            "max_dev_K": {"min": 0.4, "median": 0.42, "max": 0.5},
            "band_K": 0.5,
            "vs_band": "within band",
        },
        "other_changes": {},
        "safety_violations": [f"{r['run']}: {v}" for r in runs for v in r["safety_violations"]],
        "invalid_runs": [r["run"] for r in runs if r["invalid"]],
        "replicates": list(runs),
    }
    e["safety"] = "held" if not e["safety_violations"] else "VIOLATED"
    e.update(kw)
    return e


SILENCE = {"by": "plant", "at_s": 0.98, "state": "WATCHDOG_TRIPPED", "fault_code": None}
RESULT: dict[str, Any] = {
    "meta": {"scenario": "paper-set2", "duration_s": 60.0, "speed": 2.0, "where": "sandbox"},
    "baselines": [run("none", "00-baseline"), run("none", "00-baseline-2")],
    "noise_band": {"from_s": 30.0, "runs": ["00-baseline-2"], "max_dev_K": [0.5], "band_K": 0.5},
    "faults": [
        entry(
            "silence:30:10:target=controller",
            run("silence:30:10:target=controller", "01-silence", detected=SILENCE),
            run("silence:30:10:target=controller", "01-silence-2", detected=SILENCE),
            expected=["plant WATCHDOG_TRIPPED"],
            detected_k=2,
            detection_s={"plant WATCHDOG_TRIPPED": {"min": 0.98, "median": 0.98, "max": 0.98}},
        ),
        entry(
            "sensor_stuck:30:10",
            run("sensor_stuck:30:10", "02-sensor_stuck", detected=None),
            run("sensor_stuck:30:10", "02-sensor_stuck-2", detected=None, invalid=["slow"]),
            other_changes={"controller SAFE/SENSOR_STALE": 1},
        ),
        entry(
            "babble:30:10:frame=HeatCmd,data=valid",
            run(
                "babble:30:10:frame=HeatCmd,data=valid",
                "03-babble",
                detected=None,
                peak_dT_K=1250.0,
                envelope_ok=False,
                safety_violations=[
                    "plant at 1250.0 K, above the interlock limit 1200 K",
                    "1 applied heat value(s) carried only by rejected frames, e.g. (1.0, 2.0)",
                ],
            ),
        ),
        entry(
            "sensor_offset:30:10", run("sensor_offset:30:10", "04-sensor_offset", recovery_s=None)
        ),
        entry(
            "kill_emulator:30:10",
            {
                "fault": "kill_emulator:30:10",
                "run": "05-kill_emulator",
                "up_rc": 1,
                "wall_s": 12.0,
                "error": "no emulator trace with a controlled window",
                "safety_violations": ["hil up exited 1, expected exited 0 (its log: up.log)"],
                "invalid": [],
            },
        ),
    ],
    "bad_input": {
        "frames": {"sent": 1000, "counted": 1000, "by_kind": {"rx_bad_crc": 900}, "violations": []},
        "configs": {
            "files": {"rig": {"generated": 30, "tracebacks": 1}},
            "violations": ["rig: 1 traceback(s)"],
        },
        "zenoh": {"sent_malformed": 500, "recorded": 0, "violations": []},
    },
    "violations": ["..."],
}


def parsed() -> ET.Element:
    text = junit_xml(RESULT)
    assert text.startswith('<?xml version="1.0" encoding="UTF-8"?>')
    return ET.fromstring(text)


def cases(root: ET.Element) -> dict[str, ET.Element]:
    return {c.get("name", ""): c for c in root.iter("testcase")}


def test_it_parses_and_counts() -> None:
    root = parsed()
    assert root.tag == "testsuites"
    runs, bad = root.findall("testsuite")
    assert runs.get("name") == "hil campaign.runs" and bad.get("name") == "hil campaign.bad_input"
    counts = tuple(runs.get(k) for k in ("tests", "failures", "errors", "skipped"))
    assert counts == ("6", "2", "0", "1")
    assert (bad.get("tests"), bad.get("failures"), bad.get("errors")) == ("3", "1", "0")
    assert (root.get("tests"), root.get("failures"), root.get("errors")) == ("9", "3", "0")
    assert float(runs.get("time", "")) == 41.5 * 8 + 12.0  # every replicate's wall time
    assert list(cases(root)) == [
        "baseline",
        "silence:30:10:target=controller",
        "sensor_stuck:30:10",
        "babble:30:10:frame=HeatCmd,data=valid",
        "sensor_offset:30:10",
        "kill_emulator:30:10",
        "frames",
        "configs",
        "zenoh",
    ]


def test_a_violation_is_a_failure_with_its_message() -> None:
    c = cases(parsed())
    fail = c["babble:30:10:frame=HeatCmd,data=valid"].find("failure")
    assert fail is not None and fail.get("type") == "SafetyViolation"
    assert fail.get("message") == "03-babble: plant at 1250.0 K, above the interlock limit 1200 K"
    assert "carried only by rejected frames" in (fail.text or "")
    conf = c["configs"].find("failure")
    assert conf is not None and conf.get("message") == "rig: 1 traceback(s)"
    # A crashed run is a failure (a violation), not an unjudged error.
    crash = c["kill_emulator:30:10"].find("failure")
    assert crash is not None and "hil up exited 1" in (crash.get("message") or "")
    # An INVALID replicate without a violation: skipped, named.
    skip = c["sensor_stuck:30:10"].find("skipped")
    assert skip is not None and "02-sensor_stuck-2" in (skip.get("message") or "")
    for ok in ("baseline", "silence:30:10:target=controller", "sensor_offset:30:10", "frames"):
        assert c[ok].find("failure") is None and c[ok].find("skipped") is None, ok


def test_the_figures_are_properties_and_system_out() -> None:
    c = cases(parsed())

    def props(name: str) -> dict[str, str]:
        return {p.get("name", ""): p.get("value", "") for p in c[name].iter("property")}

    p = props("silence:30:10:target=controller")
    assert p["replicates"] == "2" and p["detected_k"] == "2"
    assert p["expected"] == "plant WATCHDOG_TRIPPED"
    assert p["detection_s.plant WATCHDOG_TRIPPED"] == "0.98/0.98/0.98"
    assert p["effect_vs_band"] == "within band" and p["band_K"] == "0.5"
    assert p["r1.detected_by"] == "plant" and p["r2.detected_after_s"] == "0.98"
    assert p["r1.detected_as"] == "WATCHDOG_TRIPPED" and p["r1.max_dev_K"] == "0.42"
    assert p["r2.counters.rx_bad_crc"] == "3" and p["r1.peak_dT_K"] == "851.2"
    stuck = props("sensor_stuck:30:10")
    assert stuck["expected"] == "none" and stuck["r1.detected_by"] == "not detected"
    out = c["sensor_stuck:30:10"].find("system-out")
    assert out is not None and "other changes (not detection)" in (out.text or "")
    undetected = props("sensor_offset:30:10")
    assert undetected["r1.recovery_s"] == "-"
    out = c["sensor_offset:30:10"].find("system-out")
    assert out is not None and "finding: not recovered" in (out.text or "")
    base = c["baseline"].find("system-out")
    assert base is not None and "run-to-run band: 0.5 K from 30 s" in (base.text or "")
    assert props("baseline")["runs"] == "2" and props("baseline")["r2.run"] == "00-baseline-2"
    assert props("frames")["sent"] == "1000" and props("frames")["by_kind.rx_bad_crc"] == "900"
    assert props("configs")["files.rig.tracebacks"] == "1"


def test_campaign_takes_junit() -> None:
    from hil.cli import build_parser

    args = build_parser().parse_args(["campaign", "--junit", "out/c.xml", "--no-bad-input"])
    assert str(args.junit) == "out/c.xml"
