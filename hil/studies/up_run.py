"""One ``hil up`` run as a subprocess, for the studies (``hil campaign``, ``hil soak``).

The run is recorded and tapped, with its files in ``OUT/NAME`` (``--run-dir``); its
JSON report comes back with the exit code and the wall time.  A ``hil up`` that died
without a report (killed) gives what its run directory holds: the daemons' summaries.
An interrupted study lets its ``hil up`` stop its daemons and close its recording
before going on.
"""

from __future__ import annotations

import json
import logging
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

log = logging.getLogger("hil.studies")


#: Wall s a stopped ``hil up`` gets to stop its daemons and close its recording.
CHILD_STOP_S = 120.0


def run_child(argv: Sequence[str], *, stderr: Any, timeout: float) -> tuple[int, bytes]:
    """Run ``argv`` (its own session) to the end: (exit code, stdout); -1 on timeout.

    Interrupted (Ctrl-C, or SIGTERM while this runs), it passes one SIGINT on and waits
    up to CHILD_STOP_S for the child to stop cleanly -- `hil up` then stops its
    daemons and flushes its recording -- instead of killing it as ``subprocess.run``
    does, then re-raises.  Its own session: a terminal's Ctrl-C reaches it only once.
    """
    proc = subprocess.Popen(
        list(argv),
        stdout=subprocess.PIPE,
        stderr=stderr,
        stdin=subprocess.DEVNULL,
        start_new_session=True,
    )
    old = _term_as_interrupt()
    try:
        out, _ = proc.communicate(timeout=timeout)
        return proc.returncode, out
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        return -1, out
    except KeyboardInterrupt:
        log.warning(
            "campaign: interrupted: stopping pid %d (at most %.0f s)", proc.pid, CHILD_STOP_S
        )
        proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=CHILD_STOP_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
        raise
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)


def _term_as_interrupt() -> Any:
    """SIGTERM raises KeyboardInterrupt (in the main thread); returns the old handler."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def on_term(_signum: int, _frame: object) -> None:
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, on_term)


def run_up(
    name: str,
    out: Path,
    *,
    scenario: str,
    duration: float,
    speed: float,
    faults: Sequence[str],
    config: Path | None,
    timeout: float,
    up_args: Sequence[str] = (),
    bus: str = "native",
    record: Path | None = None,
) -> dict[str, Any]:
    """``hil up`` (recorded into ``record``, default ``OUT/NAME/run.rrd``; tapped) as a
    subprocess on ``bus`` with these faults and ``up_args``; its JSON report plus wall
    time."""
    run_dir = out / name
    run_dir.mkdir(parents=True, exist_ok=True)
    record = record if record is not None else run_dir / "run.rrd"
    argv = [
        sys.executable,
        "-m",
        "hil.cli",
        "--log-level",
        "INFO",
        "up",
        "--bus",
        bus,
        "--scenario",
        scenario,
        "--duration",
        str(duration),
        "--speed",
        str(speed),
        "--record",
        str(record),
        "--tap",
        "--run-dir",
        str(run_dir),
        "--json",
        "--no-review",
        *up_args,
    ]  # the analysis here reads the files, not the review
    if config is not None:
        argv += ["--config", str(config)]
    for f in faults:
        argv += ["--fault", f]
    t0 = time.monotonic()
    log.info("campaign: %s: %s", name, " ".join(argv[3:]))
    with (run_dir / "up.log").open("wb") as err:
        rc, out_b = run_child(argv, stderr=err, timeout=timeout)
        stdout = out_b.decode(errors="replace")
    try:
        report = json.loads(stdout[stdout.index("{") :]) if "{" in stdout else {}
    except ValueError:
        report = {}
    if not report and (run_dir / "report.json").exists():  # hil up died after the run
        report = json.loads((run_dir / "report.json").read_text())
    if not report:  # hil up died before its report: what its daemons left
        report = report_from_files(run_dir)
    report["up_rc"] = rc
    report["wall_s"] = time.monotonic() - t0
    report["run_dir"] = str(run_dir)
    return report


def report_from_files(run_dir: Path) -> dict[str, Any]:
    """What stands in for the report of a ``hil up`` that died before writing one: the
    summaries its daemons wrote (``emulator.json``, ``controller.json``, ``tap.json``)
    and the faults it had injected (its ``injected`` events, ``up.events.jsonl``)."""
    from hil.runtime.events import read_events

    report: dict[str, Any] = {"report_missing": True}
    for name in ("emulator", "controller", "tap"):
        f = run_dir / f"{name}.json"
        try:
            report[name] = json.loads(f.read_text())
        except (OSError, ValueError):
            continue
    injected = read_events(run_dir / "up.events.jsonl", event="injected")
    if injected:
        report["faults"] = {"injected": injected}
    return report
