"""The campaign's result as JUnit XML (``hil campaign --junit FILE.xml``), for CI.

Jenkins, GitLab and most CI servers read this format: one ``<testsuite>`` of runs
(``hil campaign.runs``: the runs without a fault, then one test case per fault, its
replicates inside) and one of the bad input (``hil campaign.bad_input``: CAN frames,
config files, Zenoh payloads).  A test case

- fails (``<failure>``, its message the first violation, all of them in the text)
  when a safety property was violated in any of its runs -- a crashed or trace-less
  run, or an expected detection missing, included: the campaign FAILs then too;
- is skipped (``<skipped>``) when, without a violation, one of its runs was INVALID
  (it did not keep real time: its figures do not count);
- passes otherwise.  A plant that does not recover within the run, or an effect above
  the run-to-run band, is a finding, not a violation (as in ``campaign.md``): the
  test case passes and says so in its properties and ``<system-out>``.

Its figures are ``<property>`` elements (the fault's detection in k of N, times per
mechanism, effect against the band; each replicate's detection, deviation, recovery,
peak ΔT, counters, prefixed ``r1.``, ``r2.``, ...) and a one-line summary per figure in
``<system-out>``.  The runs' wall time is the case's ``time``.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Iterable
from typing import Any

#: The figures of a run's result written as properties, in this order.
RUN_FIGURES = (
    "run",
    "kind",
    "up_rc",
    "missing",
    "detected_by",
    "detected_after_s",
    "detected_as",
    "injection_lag_s",
    "max_dev_K",
    "recovery_s",
    "peak_dT_K",
    "envelope_ok",
    "heat_in_rating",
    "invalid_applied",
    "unverified_applied",
    "recording_complete",
    "controller_overruns",
)


def _text(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def run_figures(r: dict[str, Any]) -> dict[str, Any]:
    """The figures of one run's result, flat (detection split into by/after/as)."""
    d = r.get("detected")
    flat = dict(r)
    if r.get("fault", "none") != "none":
        flat["detected_by"] = d["by"] if d else "not detected"
        flat["detected_after_s"] = d["at_s"] if d else None
        if d:
            flat["detected_as"] = (
                d["state"] + (f"/{d['fault_code']}" if d.get("fault_code") else "")
                if d.get("state")
                else f"{d.get('counter')} rising"
            )
        if r.get("missing"):
            flat["missing"] = ", ".join(r["missing"])
    figs = {k: flat[k] for k in RUN_FIGURES if k in flat}
    for k, v in (r.get("counters") or {}).items():
        figs[f"counters.{k}"] = v
    return figs


def _case(
    suite: ET.Element,
    name: str,
    classname: str,
    *,
    time_s: float | None,
    violations: Iterable[str],
    figures: dict[str, Any],
    error: str | None = None,
    notes: Iterable[str] = (),
    skipped: str | None = None,
) -> ET.Element:
    case = ET.SubElement(suite, "testcase", name=name, classname=classname)
    case.set("time", f"{time_s:.3f}" if time_s is not None and time_s == time_s else "0")
    if figures:
        props = ET.SubElement(case, "properties")
        for k, v in figures.items():
            ET.SubElement(props, "property", name=k, value=_text(v))
    violations = list(violations)
    if error is not None:
        ET.SubElement(case, "error", message=error, type="NotJudged").text = error
    elif violations:
        fail = ET.SubElement(case, "failure", message=violations[0], type="SafetyViolation")
        fail.text = "\n".join(violations)
    elif skipped is not None:
        ET.SubElement(case, "skipped", message=skipped)
    out = [f"{k}: {_text(v)}" for k, v in figures.items()] + list(notes)
    ET.SubElement(case, "system-out").text = "\n".join(out)
    return case


def _suite(root: ET.Element, name: str) -> ET.Element:
    return ET.SubElement(root, "testsuite", name=name)


def _count(suite: ET.Element) -> None:
    cases = suite.findall("testcase")
    suite.set("tests", str(len(cases)))
    suite.set("failures", str(sum(1 for c in cases if c.find("failure") is not None)))
    suite.set("errors", str(sum(1 for c in cases if c.find("error") is not None)))
    suite.set("skipped", str(sum(1 for c in cases if c.find("skipped") is not None)))
    suite.set("time", f"{sum(float(c.get('time', '0')) for c in cases):.3f}")


def _invalid_note(runs: list[dict[str, Any]]) -> str | None:
    bad = [r.get("run", "?") for r in runs if r.get("invalid")]
    return f"INVALID run(s), their figures do not count: {', '.join(bad)}" if bad else None


def junit_xml(result: dict[str, Any]) -> str:
    """The JUnit XML document of a campaign result (:func:`~hil.studies.campaign.run_campaign`)."""
    meta = result.get("meta", {})
    root = ET.Element("testsuites", name="hil campaign")
    runs = _suite(root, "hil campaign.runs")
    if meta:
        props = ET.SubElement(runs, "properties")
        for k in ("scenario", "duration_s", "speed", "where", "date"):
            if k in meta:
                ET.SubElement(props, "property", name=k, value=_text(meta[k]))
    cls = "hil.campaign.runs"
    bases = result.get("baselines") or ([result["baseline"]] if result.get("baseline") else [])
    if bases:
        band = result.get("noise_band") or {}
        notes = [
            f"run-to-run band: {_text(band.get('band_K'))} K from {_text(band.get('from_s'))} s"
            + (f" ({band['note']})" if band.get("note") else "")
        ]
        figs: dict[str, Any] = {"runs": len(bases), "band_K": band.get("band_K")}
        for i, r in enumerate(bases, 1):
            figs.update({f"r{i}.{k}": v for k, v in run_figures(r).items()})
        _case(
            runs,
            "baseline",
            cls,
            time_s=sum(float(r.get("wall_s") or 0.0) for r in bases),
            violations=[f"{r['run']}: {v}" for r in bases for v in r.get("safety_violations", [])],
            figures=figs,
            notes=notes,
            skipped=_invalid_note(bases),
        )
    for e in result.get("faults", []):
        reps = e.get("replicates", [])
        eff = e.get("effect") or {}
        figs = {
            "kind": e.get("kind"),
            "replicates": e.get("n"),
            "expected": ", ".join(e.get("expected") or []) or "none",
            "detected_k": e.get("detected_k"),
            "effect_max_dev_K_median": (eff.get("max_dev_K") or {}).get("median"),
            "effect_vs_band": eff.get("vs_band"),
            "band_K": eff.get("band_K"),
        }
        for mech, st in (e.get("detection_s") or {}).items():
            figs[f"detection_s.{mech}"] = (
                f"{st['min']:g}/{st['median']:g}/{st['max']:g}" if st else None
            )
        for i, r in enumerate(reps, 1):
            figs.update({f"r{i}.{k}": v for k, v in run_figures(r).items()})
        notes = []
        if any("recovery_s" in r and r["recovery_s"] is None for r in reps):
            notes.append("finding: not recovered within the run (not a safety violation)")
        if e.get("other_changes"):
            notes.append(f"other changes (not detection): {e['other_changes']}")
        _case(
            runs,
            e["fault"],
            cls,
            time_s=sum(float(r.get("wall_s") or 0.0) for r in reps),
            violations=e.get("safety_violations", []),
            figures=figs,
            notes=notes,
            skipped=_invalid_note(reps),
        )
    _count(runs)
    bi = result.get("bad_input") or {}
    if bi:
        bad = _suite(root, "hil campaign.bad_input")
        for kind, r in bi.items():
            figs = {
                k: v for k, v in r.items() if k != "violations" and not isinstance(v, dict | list)
            }
            for k, v in r.items():
                if isinstance(v, dict):
                    for k2, v2 in v.items():
                        if not isinstance(v2, dict | list):
                            figs[f"{k}.{k2}"] = v2
                        elif isinstance(v2, dict):
                            figs.update({f"{k}.{k2}.{a}": b for a, b in v2.items()})
            _case(
                bad,
                kind,
                "hil.campaign.bad_input",
                time_s=r.get("wall_s"),
                violations=r.get("violations", []),
                figures=figs,
            )
        _count(bad)
    totals = {"tests": 0, "failures": 0, "errors": 0}
    for s in root.findall("testsuite"):
        for k in totals:
            totals[k] += int(s.get(k, "0"))
    for k, v in totals.items():
        root.set(k, str(v))
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"
