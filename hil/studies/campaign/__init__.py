"""``hil campaign``: the rig through every fault of a set, plus bad input; a report.

N ``hil up`` runs without a fault (the first the baseline, the others the run-to-run
band) and N per fault (:mod:`~hil.studies.campaign.runner`), each judged from its run
directory (:mod:`~hil.studies.campaign.judge`: how the run ended, detection by the
mechanism expected for the fault, deviation from the baseline, recovery, the safety
envelope, commands applied against the frames on the wire, the recording); then bad
input, counted (:mod:`~hil.studies.campaign.fuzz`: CAN frames at an emulator, never
armed and armed, broken config files, malformed Zenoh payloads); the Markdown report
(:mod:`~hil.studies.campaign.report`).  What is run, the tolerances and the mechanism
expected per fault are in :mod:`~hil.studies.campaign.plan`.

The verdict: PASS with no violation and every run VALID; FAIL (exit 5) on a safety
property violated in any run (a crashed or trace-less run, an expected detection
missing, the envelope left, an invalid command applied, a fuzzed frame applied or
unaccounted for, a traceback on a config file, a malformed payload recorded);
otherwise INVALID (exit 6: a run did not keep real time).
"""

from __future__ import annotations

from hil.faults.spec import parse_fault
from hil.recording.rrd import rrd_verify
from hil.studies.campaign.fuzz import crafted_frames, fuzz_configs, fuzz_frames, fuzz_zenoh
from hil.studies.campaign.judge import analyze_run, deviation
from hil.studies.campaign.plan import (
    CONFIG_EXAMPLES,
    DEFAULT_FAULTS,
    DETECT_WINDOW_S,
    DURATION_S,
    FUZZ_FRAMES,
    RECOVERY_TOL_K,
    REPLICATES,
    SCENARIO,
    ZENOH_MALFORMED,
    expected,
    load_fault_file,
)
from hil.studies.campaign.report import markdown, readme_table
from hil.studies.campaign.runner import run_campaign, verdict
from hil.studies.rundir import (
    controller_transitions,
    heatcmd_on_wire,
    load_trace,
    recorder_counts,
    watchdog_trips,
)
from hil.studies.up_run import run_child, run_up

__all__ = [
    "CONFIG_EXAMPLES",
    "DEFAULT_FAULTS",
    "DETECT_WINDOW_S",
    "DURATION_S",
    "FUZZ_FRAMES",
    "RECOVERY_TOL_K",
    "REPLICATES",
    "SCENARIO",
    "ZENOH_MALFORMED",
    "analyze_run",
    "controller_transitions",
    "crafted_frames",
    "deviation",
    "expected",
    "fuzz_configs",
    "fuzz_frames",
    "fuzz_zenoh",
    "heatcmd_on_wire",
    "load_fault_file",
    "load_trace",
    "markdown",
    "parse_fault",
    "readme_table",
    "recorder_counts",
    "rrd_verify",
    "run_campaign",
    "run_child",
    "run_up",
    "verdict",
    "watchdog_trips",
]
