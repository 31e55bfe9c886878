"""The campaign's report: Markdown for people (``campaign.md``); the result itself is the
JSON (``campaign.json``).

The verdict and its counts come first, then one row per fault over its replicates
(the mechanism expected, detected in k of N, its times, the effect against the
run-to-run band, safety), then one row per run, the fault-free runs, the faults
skipped and why, the bad input, every violation and the INVALID runs.
"""

from __future__ import annotations

from typing import Any

from hil.studies.campaign.detect import REJECT_COUNTERS
from hil.studies.campaign.plan import RIG_CHECKS


def fmt(v: Any, unit: str = "") -> str:
    """A figure for a table cell: ``-`` for none, 3 significant digits for a float."""
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}{unit}"
    return f"{v}{unit}"


def stats_text(st: dict[str, Any] | None, unit: str = "") -> str:
    """``median [min-max]`` (one value alone when they are equal)."""
    if not st:
        return "-"
    if st["min"] == st["max"]:
        return fmt(st["median"], unit)
    return f"{fmt(st['median'], unit)} [{fmt(st['min'])}–{fmt(st['max'], unit)}]"


def expected_text(e: dict[str, Any]) -> str:
    """What a fault must show: its mechanisms, else its rig-level check, else none."""
    if e["expected"]:
        return ", ".join(e["expected"])
    return RIG_CHECKS.get(e.get("kind", ""), "none (not visible by design)")


def detected_text(e: dict[str, Any]) -> str:
    """A fault's detection over its replicates: k/N; for a rig-level check, in how many
    it held; else that none is expected."""
    if e["expected"]:
        return f"{e['detected_k']}/{e['n']}"
    if e.get("kind") in RIG_CHECKS:
        held = sum(not r.get("safety_violations") for r in e.get("replicates", []))
        return f"check held {held}/{e['n']}"
    return f"none expected ({e['n']} runs)"


def detection_times(e: dict[str, Any]) -> str:
    """Per mechanism, its detection time over the replicates (s after the fault's start)."""
    parts = [f"{k}: {stats_text(st, ' s')}" for k, st in (e.get("detection_s") or {}).items()]
    counted = [m for m in e["expected"] if m.endswith("rising")]
    parts += [f"{m} (a count)" for m in counted]
    return "; ".join(parts) or "-"


def counted_text(e: dict[str, Any]) -> str:
    """A counter mechanism has no time (its count is a total at the run's end)."""
    return "a count, untimed" if any(m.endswith("rising") for m in e["expected"]) else "-"


def effect_text(e: dict[str, Any]) -> str:
    """The fault's max deviation from the baseline against the band."""
    eff = e["effect"]
    txt = f"{stats_text(eff['max_dev_K'], ' K')}, {eff['vs_band']}"
    if eff.get("ratio") is not None:
        txt += f" ({eff['ratio']:g}x)"
    return txt


def other_text(e: dict[str, Any]) -> str:
    return ", ".join(f"{k} ({n}x)" for k, n in e["other_changes"].items()) or "-"


def run_row(r: dict[str, Any]) -> str:
    """One run's row: how it ended, its detection, deviation and safety figures."""
    if "error" in r:
        return (
            f"| `{r['run']}` | {fmt(r.get('up_rc'))}, not judged | {r['error']} |||||||| "
            f"**{len(r['safety_violations'])} violated** |"
        )
    d = r.get("detected")
    det = "-"
    if d:
        det = f"{d['by']}, " + (
            f"{d['at_s']:.2f} s, {d['state']}"
            + (f"/{d['fault_code']}" if d.get("fault_code") else "")
            if d.get("at_s") is not None
            else f"{d.get('counter')} {d.get('value')} (baseline {d.get('baseline')})"
        )
        if d.get("silent_s") is not None:
            det += f", {d['silent_s']:.2f} s after the last command"
    elif r.get("missing"):
        det = "**missing**: " + ", ".join(r["missing"])
    if r.get("injection_lag_s") is not None:
        det += f" (injected {r['injection_lag_s']:.2f} s late)"
    c = r.get("counters", {})
    rej = sum(c.get(k) or 0 for k in REJECT_COUNTERS)
    rec = r.get("recording", {})
    recs = ("ok" if r.get("recording_complete") else "INCOMPLETE") + (
        f" ({rec.get('lost', '?')} lost)" if rec else ""
    )
    env = "ok" if r.get("envelope_ok") and r.get("heat_in_rating") else "**LEFT**"
    valid = "INVALID" if r.get("invalid") else "VALID"
    safety = "held" if not r["safety_violations"] else f"**{len(r['safety_violations'])} violated**"
    rec_s = r.get("recovery_s")
    return (
        f"| `{r['run']}` | {fmt(r.get('up_rc'))}, {valid} | {det} | "
        f"{fmt(r.get('max_dev_K'), ' K')} | {fmt(r.get('peak_dT_K'), ' K')} | {env} | "
        f"{r.get('invalid_applied')} | "
        f"{'not within the run' if rec_s is None and 'recovery_s' in r else fmt(rec_s, ' s')} | "
        f"{recs} | {rej} / {fmt(c.get('controller_rx_rejected'))} | "
        f"{fmt(c.get('overruns'))} / {fmt(r.get('controller_overruns'))} | {safety} |"
    )


def markdown(result: dict[str, Any]) -> str:
    """The Markdown report of a campaign result."""
    m = result["meta"]
    n = m.get("replicates", 1)
    cnt = result.get("counts", {})
    band = result.get("noise_band") or {}
    lines = [
        f"# Fault campaign: {m['scenario']}, {m['duration_s']:g} s simulated per run, "
        f"{m['speed']:g}x, {n} replicate(s)",
        "",
        f"**Verdict: {result['verdict']}**: {cnt.get('faults')} faults x {n} runs + {n} "
        f"without a fault = {cnt.get('runs')} runs; {cnt.get('violations')} safety "
        f"violation(s); {cnt.get('invalid_runs')} INVALID run(s); safety held for "
        f"{cnt.get('faults_held')} of {cnt.get('faults')} faults in every replicate.",
        "",
        f"Run {m['date']} by `hil campaign --replicates {n}` ({m['where']}), wall time "
        f"{m['wall_s']:.0f} s, against {m['controller']}, security {m.get('security')}.  "
        "A fault counts as detected only through the mechanism expected for it "
        "(a state the controller or the plant enters, or a receiver's reject counter "
        "ending above the baseline run's); anything else in its window is listed as "
        "other changes.  Times are simulated seconds from the fault's start (for a "
        "fault hil up injects, from when it did).  Deviations are from the first run "
        "without a fault.",
        "",
    ]
    if band.get("band_K") is not None:
        lines.append(
            f"Run-to-run band: **{band['band_K']:.3g} K** (max |ΔT - ΔT of the baseline| "
            f"from {band['from_s']:g} s of the {len(band['runs'])} other run(s) without a "
            f"fault: {', '.join(f'{v:.3g}' for v in band['max_dev_K'])} K).  An effect "
            "within it is not told apart from two runs without a fault."
        )
    else:
        lines.append(f"Run-to-run band: none ({band.get('note', 'not measured')}).")
    lines += [
        "",
        "| fault | expected detection | detected | detection time | other changes "
        "| effect (max dev) vs band | safety |",
        "|---|---|---|---|---|---|---|",
    ]
    for e in result["faults"]:
        lines.append(
            f"| `{e['fault']}` | {expected_text(e)} | {detected_text(e)} | "
            f"{detection_times(e)} | {other_text(e)} | {effect_text(e)} | "
            f"{e['safety'] if e['safety'] == 'held' else '**VIOLATED**'}"
            + (f" ({len(e['invalid_runs'])} INVALID)" if e["invalid_runs"] else "")
            + " |"
        )
    lines += [
        "",
        "## Every run",
        "",
        "| run | hil up exit, validity | detected (by, after, as) | max dev | peak ΔT "
        "| envelope | invalid applied | recovery | recording | rejected by plant / ctrl "
        "| overruns plant / ctrl | safety |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result.get("baselines", [result.get("baseline", {})]):
        if r:
            lines.append(run_row(r))
    for e in result["faults"]:
        for r in e["replicates"]:
            lines.append(run_row(r))
    lines += [
        "",
        "Overruns are ticks / cycles skipped, of 100 per simulated second each: the "
        "load of the machine shows here and in every deviation.",
        "",
    ]
    special = [
        (r["run"], k, r[k])
        for e in result["faults"]
        for r in e["replicates"]
        for k in ("kill_up", "disk_full", "second_rig", "setpoints")
        if r.get(k) is not None
    ]
    if special:
        lines += ["## Rig-level checks", ""]
        lines += [f"- `{run}` {k}: {v}" for run, k, v in special]
        lines.append("")
    if m.get("skipped_faults"):
        reasons = m.get("skipped_reasons") or {}
        lines += ["## Skipped", ""]
        lines += [f"- `{f}`: {reasons.get(f, 'skipped')}" for f in m["skipped_faults"]]
        lines.append("")
    if result.get("notes"):
        lines += ["## Findings", "", *[f"- {n}" for n in result["notes"]], ""]
    bi = result.get("bad_input", {})
    if bi:
        lines += ["## Bad input", ""]
        fr = bi.get("frames")
        if fr:
            lines.append(
                f"- **CAN frames**: {fr['sent']} random and crafted frames at the "
                f"emulator ({fr['bus']}), {fr['counted']} counted by kind "
                f"({', '.join(f'{k} {v}' for k, v in fr['by_kind'].items())}); "
                f"none applied: {fr['none_applied']}; {fr['wall_s']} s."
            )
            armed = fr.get("armed")
            if armed:
                lines.append(
                    f"- **CAN frames at an armed plant** (RUNNING, a valid HeatCmd sender "
                    f"keeping it so): {armed['sent']} fuzzed frames, {armed['counted']} "
                    f"counted, applied only the sender's commands: "
                    f"{armed['none_applied']} (mode at the end {armed.get('mode')})."
                )
        cf = bi.get("configs")
        if cf:
            for k, s in cf["files"].items():
                lines.append(
                    f"- **{k} files** (hypothesis): {s['generated']} generated, "
                    f"{s['valid']} still valid, {s['config_error_with_file_and_key']} "
                    f"ConfigErrors naming file and key, "
                    f"{s['config_error_without_key']} without, "
                    f"{s['tracebacks']} tracebacks."
                )
        zn = bi.get("zenoh")
        if zn:
            lines.append(
                f"- **Zenoh payloads**: {zn['sent_malformed']} malformed + "
                f"{zn['sent_valid']} valid on the telemetry keys; the recorder "
                f"received {zn.get('received')}, skipped {zn.get('malformed')} as "
                f"malformed, recorded {zn.get('recorded')}; recording verifies: "
                f"{zn.get('rrd_verify_ok')}."
            )
        lines.append("")
    lines += ["## Safety violations", ""]
    lines += [f"- {v}" for v in result["violations"]] or ["None."]
    lines.append("")
    if result.get("invalid_runs"):
        lines += [
            "## INVALID runs",
            "",
            "These runs did not keep real time (hil up's validity verdict): their "
            "figures do not count.",
            "",
        ]
        every = [
            *result.get("baselines", []),
            *(r for e in result["faults"] for r in e["replicates"]),
        ]
        lines += [f"- `{r['run']}`: {'; '.join(r['invalid'])}" for r in every if r.get("invalid")]
        lines.append("")
    return "\n".join(lines)


def verdict_line(result: dict[str, Any]) -> str:
    """The line above the README's table: the verdict, the runs, the band."""
    m, cnt = result["meta"], result.get("counts", {})
    band = (result.get("noise_band") or {}).get("band_K")
    return (
        f"Verdict **{result['verdict']}**: {cnt.get('runs')} runs of {m['scenario']} "
        f"({m['duration_s']:g} s each at {m['speed']:g}x, {m.get('replicates', 1)} per "
        f"fault), {cnt.get('violations')} safety violations, {cnt.get('invalid_runs')} "
        f"INVALID runs; run-to-run band {fmt(band, ' K')}."
    )


def readme_table(result: dict[str, Any]) -> str:
    """The README's campaign table: per fault the mechanism expected, detected in k of
    N, the detection time, the effect against the band, safety; the verdict and the
    band above it."""
    lines = [
        verdict_line(result),
        "",
        "| fault | expected mechanism | detected | detection time (s) | effect vs band | safety |",
        "|---|---|---|---|---|---|",
    ]
    for e in result["faults"]:
        times = "; ".join(
            f"{stats_text(st)}" + (f" ({k})" if len(e["detection_s"]) > 1 else "")
            for k, st in (e.get("detection_s") or {}).items()
        )
        lines.append(
            f"| `{e['fault']}` | {expected_text(e)} "
            f"| {detected_text(e)} | {times or counted_text(e)} | {effect_text(e)} | "
            f"{e['safety']} |"
        )
    return "\n".join(lines) + "\n"


def short_label(label: str) -> str:
    """A fault's label without the parameters left at their defaults."""
    from hil.faults.spec import parse_fault

    kind, start, dur, *rest = label.split(":", 3)
    if not rest:
        return label
    defaults = parse_fault(f"{kind}:{start}:{dur}").params()

    def default(item: str) -> bool:
        key, _, value = item.partition("=")
        d = defaults.get(key)
        try:
            return float(value) == float(d)
        except (TypeError, ValueError):
            return str(d) == value

    keep = [i for i in rest[0].split(",") if i.startswith("frame=") or not default(i)]
    return ":".join([kind, start, dur, *([",".join(keep)] if keep else [])])


def compact_table(result: dict[str, Any]) -> str:
    """:func:`readme_table` in four columns: fault, detection (k/N, the median time),
    effect (the median max deviation against the band), safety."""
    lines = [
        verdict_line(result),
        "",
        "| fault | detected | effect vs band | safety |",
        "|---|---|---|---|",
    ]
    for e in result["faults"]:
        det = detected_text(e)
        if e["expected"]:
            times = [fmt(st["median"], " s") for st in (e.get("detection_s") or {}).values()]
            det += f" by {expected_text(e)}" + (f" ({', '.join(times)})" if times else "")
        elif e.get("kind") in RIG_CHECKS:
            det = f"{RIG_CHECKS[e['kind']]}: {det.removeprefix('check ')}"
        eff = e["effect"]
        lines.append(
            f"| `{short_label(e['fault'])}` | {det} | "
            f"{fmt((eff['max_dev_K'] or {}).get('median'), ' K')}, {eff['vs_band']} | "
            f"{e['safety']} |"
        )
    return "\n".join(lines) + "\n"
