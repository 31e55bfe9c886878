#!/usr/bin/env python3
"""The README's fault-campaign table from a campaign's JSON: per fault the mechanism
expected, detected in k of N replicates, the detection time, the effect against the
run-to-run band, safety.  Usage:

    .venv/bin/python scripts/campaign_table.py out/campaign/campaign.json [--compact]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hil.studies.campaign.report import compact_table, readme_table


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("campaign_json", type=Path, metavar="CAMPAIGN.json")
    p.add_argument(
        "--compact", action="store_true", help="four columns: fault, detected, effect, safety"
    )
    args = p.parse_args(argv)
    try:
        result = json.loads(args.campaign_json.read_text())
    except (OSError, ValueError) as exc:
        print(f"error: {args.campaign_json}: {exc}", file=sys.stderr)
        return 3
    if "verdict" not in result or "noise_band" not in result:
        print(
            f"error: {args.campaign_json}: not a campaign result with replicates (no "
            "'verdict' or 'noise_band'): made by an older hil campaign?",
            file=sys.stderr,
        )
        return 3
    sys.stdout.write((compact_table if args.compact else readme_table)(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
