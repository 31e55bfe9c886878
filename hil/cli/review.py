"""``hil review``: metrics (and optionally a plot or the viewer) of a recorded run.

Any controller: a recording without the built-in controller's telemetry is reviewed
from the bus and the plant, with the references of ``--scenario``; the controller's
timing on the wire (the tap's) is shown beside its own where both are recorded.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from hil.config.schema import Scenario
    from hil.recording.review import Traces


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "review", help="metrics of a recorded run (.rrd)", description=__doc__
    )
    p.add_argument(
        "recording", type=Path, metavar="FILE.rrd", help="a recording of hil record / hil up"
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="print one JSON object (the metric keys, samples, duration_s; wire and "
        "controller_timing where recorded)",
    )
    p.add_argument(
        "--plot",
        type=Path,
        default=None,
        metavar="FILE.png",
        help="write the run's figure (temperatures, ΔT − ref, heat in kW, gains): the "
        "layout of hil simulate --plot",
    )
    p.add_argument(
        "--scenario",
        metavar="NAME_OR_PATH",
        help="the scenario the recording ran (the recording does not name it): its ±φ "
        "band on --plot's figure, the offline run of --compare-offline, and the "
        "references of a run without the built-in controller's telemetry (another "
        "controller: reviewed from the bus and the plant)",
    )
    p.add_argument(
        "--compare-offline",
        action="store_true",
        help="lay the offline hil simulate of --scenario under the recorded run on "
        "--plot's figure (wide pale lines)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="FILE.csv|FILE.mat",
        help="write the aligned traces the metrics are computed from (units in the "
        "names) as CSV or MATLAB .mat",
    )
    p.add_argument("--open", action="store_true", help="also open the recording in the viewer")
    p.set_defaults(func=run)


def _open_viewer(path: Path) -> None:
    from hil.recording.rrd import rerun_cli

    args = [rerun_cli(), "--bind", "127.0.0.1"]
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        args.append("--web-viewer")  # prints its loopback URL
    subprocess.Popen([*args, str(path)], stdin=subprocess.DEVNULL, start_new_session=True)


def _plot_scenario(args: argparse.Namespace) -> Scenario | None:
    """The scenario of ``--scenario`` (None without it), checked with the plot options
    before the recording is read."""
    from hil.config.schema import load_scenario
    from hil.errors import ConfigError

    if args.compare_offline and args.plot is None:
        raise ConfigError("--compare-offline: draws on --plot's figure; give --plot FILE.png")
    if args.compare_offline and args.scenario is None:
        raise ConfigError(
            "--compare-offline: needs --scenario NAME_OR_PATH (the recording does not "
            "name the scenario it ran)"
        )
    return None if args.scenario is None else load_scenario(args.scenario)


def _plot(args: argparse.Namespace, traces: Traces, sc: Scenario | None) -> None:
    """The figure of ``hil simulate --plot`` for the recorded run, with the offline run
    of ``sc`` underneath when ``compare``."""
    from hil.recording.run_traces import run_traces
    from hil.reports.figures import HIL_LABEL, OFFLINE_LABEL, plot_run

    overlay = None
    if args.compare_offline and sc is not None:
        from hil.analysis.simulation import simulate

        overlay = simulate(sc).traces
    name = f"{sc.name}: " if sc is not None else ""
    plot_run(
        run_traces(traces),
        args.plot,
        phi=sc.design.phi if sc is not None else None,
        overlay=overlay,
        label=HIL_LABEL,
        overlay_label=OFFLINE_LABEL,
        title=f"{name}HIL run, recording {args.recording.name}"
        + (" (the offline run underneath)" if overlay is not None else ""),
    )


def run(args: argparse.Namespace) -> int:
    from hil.recording.review import format_table, load_traces, summarize

    scenario = _plot_scenario(args)

    if args.out is not None:
        from hil.reports.export import check_suffix

        check_suffix(args.out)
    traces = load_traces(args.recording, scenario)
    result = summarize(traces, faults=scenario.faults if scenario is not None else ())
    if args.json:
        # Strict JSON: a diverged run's inf/nan metrics become null.
        finite = {
            k: None if isinstance(v, float) and not math.isfinite(v) else v
            for k, v in result.items()
        }
        print(json.dumps(finite))
    else:
        print(format_table(result))
    if args.out is not None:
        from hil.reports.export import review_columns, write_traces

        write_traces(args.out, review_columns(traces.t, traces.signals))
    if args.plot is not None:
        _plot(args, traces, scenario)
    if args.open:
        _open_viewer(args.recording)
    return 0
