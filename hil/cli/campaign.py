"""``hil campaign``: run the rig through every fault of a set and report.

N ``hil up --bus native`` runs per fault (--replicates, default 3; the fault at
30 s for 10 s of a 60 s paper-set2 run), after N runs without a fault (the first
the baseline, the others the run-to-run band each fault's effect is rated
against), then bad input: 10^5 fuzzed CAN frames, hypothesis-generated broken
config files and malformed Zenoh payloads.  A fault counts as detected only
through the mechanism expected for it; a run that crashed or left no trace is a
violation.  ``--controller`` / ``--controller-cmd`` runs it against another
controller (the faults on the built-in controller's own frames are then skipped).
Writes DIR/campaign.md and DIR/campaign.json (with --junit FILE.xml also a JUnit
report for CI).  Exits 0 on PASS, 5 on FAIL (a safety property violated in any
run), 6 on INVALID (no violation, but a run did not keep real time: the campaign
proves nothing).  Without vcan on this kernel the whole campaign runs inside one
``hil sandbox`` guest (at --speed 2).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hil.cli._runs import add_run_options, run_in_sandbox_if_needed, speed_and_where
from hil.cli.up import add_controller_options, controller_args


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "campaign",
        help="fault-injection campaign with a safety report",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_run_options(p, duration="60", out="out/campaign")
    p.add_argument(
        "--faults",
        default="default",
        metavar="default|FILE",
        help="the default set, or a TOML file with a [[faults]] array",
    )
    p.add_argument(
        "--only",
        default=None,
        metavar="KIND,...",
        help="only the faults of these kinds (of the set)",
    )
    p.add_argument("--no-bad-input", action="store_true", help="skip the fuzzing part")
    p.add_argument(
        "--replicates",
        type=int,
        default=None,
        metavar="N",
        help="runs per fault, and runs without a fault (the baseline and N - 1 for the "
        "run-to-run band); default 3",
    )
    add_controller_options(p)
    p.add_argument(
        "--junit",
        type=Path,
        default=None,
        metavar="FILE.xml",
        help="also write the result as JUnit XML (one test case per fault and bad-input "
        "phase) for a CI server",
    )
    p.add_argument(
        "--fuzz-frames",
        type=int,
        default=None,
        metavar="N",
        help="CAN frames to fuzz the emulator with (default 100000)",
    )
    p.add_argument(
        "--config-examples",
        type=int,
        default=None,
        metavar="N",
        help="hypothesis examples per config file kind (default 300)",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run the fault runs as tasks on a Dask cluster whose workers declare the "
        "'rig' resource (tcp://host:8786), or local:N (docs/sweep.md)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.config.schema import load_rig, load_scenario
    from hil.errors import ConfigError
    from hil.faults.spec import parse_fault
    from hil.studies.campaign import plan
    from hil.studies.campaign.fuzz import require_extras
    from hil.studies.campaign.report import markdown
    from hil.studies.campaign.runner import run_campaign
    from hil.studies.distributed import CampaignDispatch

    faults = (
        list(plan.DEFAULT_FAULTS)
        if args.faults == "default"
        else plan.load_fault_file(Path(args.faults))
    )
    if args.only:
        kinds = {k.strip() for k in args.only.split(",") if k.strip()}
        faults = [f for f in faults if f.split(":")[0] in kinds]
        if not faults:
            raise ConfigError(f"--only {args.only!r}: no fault of the set has these kinds")
    for f in faults:
        parse_fault(f, where="campaign fault")
    load_rig(args.config)
    scenario = args.scenario or plan.SCENARIO
    load_scenario(scenario)
    if not args.no_bad_input:
        require_extras()
    if args.speed is not None and not 0 < args.speed <= 1000:
        raise ConfigError(f"--speed: {args.speed} outside (0, 1000]")
    replicates = plan.REPLICATES if args.replicates is None else args.replicates
    if not 1 <= replicates <= 20:
        raise ConfigError(f"--replicates: {replicates} outside 1..20")
    ctl = controller_args(args, what="a campaign")
    rc = run_in_sandbox_if_needed(args, "campaign")
    if rc is not None:
        return rc
    speed, where = speed_and_where(args)
    out = (args.out or Path("out") / "campaign").resolve()
    result = run_campaign(
        out=out,
        faults=faults,
        speed=speed,
        scenario=scenario,
        duration=args.duration or plan.DURATION_S,
        config=args.config,
        bad_input=not args.no_bad_input,
        fuzz_n=args.fuzz_frames or plan.FUZZ_FRAMES,
        config_examples=args.config_examples or plan.CONFIG_EXAMPLES,
        where=where,
        controller_args=ctl,
        replicates=replicates,
        dispatch=CampaignDispatch(args.scheduler) if args.scheduler else None,
    )
    (out / "campaign.json").write_text(json.dumps(result, indent=2, default=str) + "\n")
    (out / "campaign.md").write_text(markdown(result))
    if args.junit is not None:
        from hil.studies.campaign.junit import junit_xml

        args.junit.parent.mkdir(parents=True, exist_ok=True)
        args.junit.write_text(junit_xml(result))
    if args.json:
        print(json.dumps(result, indent=2, default=str))
    else:
        print(markdown(result))
    junit = f", {args.junit}" if args.junit is not None else ""
    print(
        f"campaign report: {out / 'campaign.md'}, {out / 'campaign.json'}{junit}", file=sys.stderr
    )
    return verdict_status(result)


def verdict_status(result: dict) -> int:
    """The exit status of a campaign's verdict (0 PASS, 5 FAIL, 6 INVALID), its reason on
    stderr."""
    from hil.errors import EXIT_FAILED, EXIT_INVALID

    if result["verdict"] == "FAIL":
        print(
            f"error: campaign FAIL: {len(result['violations'])} safety violation(s), the "
            f"first: {result['violations'][0]}",
            file=sys.stderr,
        )
        return EXIT_FAILED
    if result["verdict"] == "INVALID":
        print(
            f"error: campaign INVALID: {len(result['invalid_runs'])} run(s) did not keep "
            f"real time, their figures do not count: {', '.join(result['invalid_runs'])}",
            file=sys.stderr,
        )
        return EXIT_INVALID
    return 0
