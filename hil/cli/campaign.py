"""``hil campaign``: run the rig through every fault of a set and report (issue 7).

One ``hil up --bus native`` run per fault (fault at 30 s for 10 s of a 60 s
paper-set2 run, after a baseline run without a fault), then bad input: 10^5
fuzzed CAN frames, hypothesis-generated broken config files and malformed
Zenoh payloads.  Writes DIR/campaign.md and DIR/campaign.json; exits 1 when a
safety property is violated.  Without vcan on this kernel the whole campaign
runs inside one ``hil sandbox`` guest (at --speed 2).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

from hil import PROJECT_ROOT

log = logging.getLogger("hil.campaign")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("campaign", help="fault-injection campaign with a safety report",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, metavar="RIG.toml")
    p.add_argument("--scenario", default=None, metavar="NAME_OR_PATH",
                   help="default paper-set2")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="simulated s of control per run (default 60)")
    p.add_argument("--speed", type=float, default=None, metavar="N",
                   help="default 2 (the sandbox's single CPU), 10 on native vcan")
    p.add_argument("--faults", default="default", metavar="default|FILE",
                   help="the default set, or a TOML file with a [[faults]] array")
    p.add_argument("--only", default=None, metavar="KIND,...",
                   help="only the faults of these kinds (of the set)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="runs and report (default out/campaign)")
    p.add_argument("--no-bad-input", action="store_true", help="skip the fuzzing part")
    p.add_argument("--fuzz-frames", type=int, default=None, metavar="N",
                   help="CAN frames to fuzz the emulator with (default 100000)")
    p.add_argument("--config-examples", type=int, default=None, metavar="N",
                   help="hypothesis examples per config file kind (default 300)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil import campaign, sandbox
    from hil.config import load_rig, load_scenario
    from hil.errors import ConfigError

    faults = (list(campaign.DEFAULT_FAULTS) if args.faults == "default"
              else campaign.load_fault_file(Path(args.faults)))
    if args.only:
        kinds = {k.strip() for k in args.only.split(",") if k.strip()}
        faults = [f for f in faults if f.split(":")[0] in kinds]
        if not faults:
            raise ConfigError(f"--only {args.only!r}: no fault of the set has these kinds")
    for f in faults:
        campaign.parse_fault(f, where="campaign fault")
    load_rig(args.config)
    scenario = args.scenario or campaign.SCENARIO
    load_scenario(scenario)
    if args.speed is not None and not 0 < args.speed <= 1000:
        raise ConfigError(f"--speed: {args.speed} outside (0, 1000]")
    in_guest = os.environ.get("KILN_HIL_SANDBOX") == "1"
    if not sandbox.vcan_available("vcan0") and not in_guest:
        inner = [sys.executable, "-m", "hil.cli", *sys.argv[1:]]
        if args.speed is None:
            inner += ["--speed", "2"]
        log.info("no vcan0 on this kernel: running the campaign inside the UML sandbox")
        return sandbox.run_in_sandbox(inner, cwd=Path.cwd(), timeout=None)
    speed = args.speed or (2.0 if in_guest else 10.0)
    out = (args.out or PROJECT_ROOT / "out" / "campaign").resolve()
    result = campaign.run_campaign(
        out=out, faults=faults, speed=speed, scenario=scenario,
        duration=args.duration or campaign.DURATION_S, config=args.config,
        bad_input=not args.no_bad_input, fuzz_n=args.fuzz_frames or campaign.FUZZ_FRAMES,
        config_examples=args.config_examples or campaign.CONFIG_EXAMPLES,
        where="UML sandbox, vcan0" if in_guest else "native vcan0")
    (out / "campaign.json").write_text(json.dumps(result, indent=2, default=str) + "\n")
    (out / "campaign.md").write_text(campaign.markdown(result))
    if args.json:
        print(json.dumps(result, indent=2, default=str))
    else:
        print(campaign.markdown(result))
    print(f"campaign report: {out / 'campaign.md'}, {out / 'campaign.json'}", file=sys.stderr)
    if result["violations"]:
        print(f"error: {len(result['violations'])} safety violation(s)", file=sys.stderr)
        return 1
    return 0
