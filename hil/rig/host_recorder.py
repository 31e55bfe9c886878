"""``hil up`` in the sandbox with its recorder on the host.

In the UML sandbox the rig gets one CPU.  A recorder beside the loop there competes
with it (decoding samples, encoding the .rrd), and rerun's allocator cannot give its
freed pages back without stalling that CPU, so its memory grows (docs/telemetry.md).
Here the recorder runs on the host, on another CPU, and is a Zenoh peer of the
daemons over a point-to-point link into the guest (:mod:`hil.rig.hostlink`).  The rest
of ``hil up`` runs inside the guest as usual (``--recorder-outside``); this side
starts the recorder first, stops it last, samples its memory, and then adds its
figures and the review of the recording to the run's report.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.config.schema import ZENOH_CONFIG_ENV, Rig, zenoh_config_path
from hil.errors import EXIT_FAILED, ConfigError
from hil.rig.report import UpResult, recorder_problems, review_into, write_report
from hil.rig.supervisor import Child, ChildFailed, Supervisor, describe_exit
from hil.runtime.memory import MemoryLog
from hil.telemetry.session import relocated_config, write_relocated_config

if TYPE_CHECKING:
    from hil.rig.options import UpOptions

log = logging.getLogger("hil.up")

READY_TIMEOUT_S = 60.0
#: The recorder's stop: after the guest, whose publishers have had its word at close.
STOP_GRACE_S = 60.0


def unsuitable(args: UpOptions, rig: Rig) -> str | None:
    """Why this run keeps its recorder in the guest (None: it can go on the host)."""
    from hil.rig.hostlink import unavailable

    if args.record is None or not rig.telemetry.enabled:
        return "nothing to record"
    if any(f.kind == "kill_recorder" for f in args.faults):
        return "a kill_recorder fault (hil up kills and restarts it in the guest)"
    if any(f.kind in ("disk_full", "kill_up") for f in args.faults):
        return "a disk_full or kill_up fault (it acts on the recorder's filesystem or fate)"
    try:  # the Zenoh config must have a role table to move (not a router's)
        relocated_config(zenoh_config_path(rig), hosts={}, default_host="10.213.0.2")
    except ConfigError as exc:
        return f"the Zenoh config cannot be moved to the link: {exc}"
    reason = unavailable()
    return None if reason is None else f"no host link: {reason}"


def run(
    inner: list[str],
    args: UpOptions,
    rig: Rig,
    *,
    run_dir: Path,
    recorder_argv: list[str],
    fallback: Callable[[], int] | None = None,
    grace: float | None = None,
) -> UpResult:
    """Run ``inner`` (``hil up`` for the guest) in the sandbox with the recorder
    (``recorder_argv`` less its Zenoh config) here; how the run ended.

    Where the link cannot be made after all (say, root without CAP_NET_ADMIN), the
    run is ``fallback()`` if given (the recorder in the guest), else a SandboxError.
    ``grace``: wall s the guest's ``hil up`` has to stop after a signal (its children's
    graces, one after another) before the guest is killed.
    """
    from hil.errors import SandboxError
    from hil.rig import sandbox
    from hil.rig.cpu import guest_cpu
    from hil.rig.hostlink import host_link
    from hil.runtime.memory import WARM_S
    from hil.runtime.process import StopFlag

    run_dir.mkdir(parents=True, exist_ok=True)
    assert args.record is not None, "a host recorder has something to record"
    rec = args.record.resolve()
    rec.parent.mkdir(parents=True, exist_ok=True)
    cpu = guest_cpu(None)
    others = set(os.sched_getaffinity(0)) - ({cpu} if cpu is not None else set())
    mem = MemoryLog(period_s=1.0, clock=time.time)
    failure: str | None = None
    rc = 1
    code: int | None = None
    stack = contextlib.ExitStack()
    try:
        link = stack.enter_context(host_link())
    except SandboxError as exc:
        if fallback is None:
            raise
        log.warning("%s: the recorder runs in the guest", exc)
        return UpResult(fallback(), None)
    with stack:
        stop = StopFlag().install()
        sup = Supervisor(run_dir, stop=stop, grace=STOP_GRACE_S)
        zcfg = write_relocated_config(
            zenoh_config_path(rig),
            run_dir / "zenoh-link.json5",
            hosts={"record": link.host},
            default_host=link.guest,
        )
        r = Child("recorder", [*recorder_argv, "--zenoh", str(zcfg)], run_dir)
        sampling = threading.Event()

        def sample() -> None:
            while not sampling.wait(1.0):
                if r.proc is not None and r.returncode is None:
                    mem.sample({"recorder": r.proc.pid})

        sampler = threading.Thread(target=sample, name="recorder-memory", daemon=True)
        try:
            proc = sup.spawn(r).proc
            assert proc is not None, "a spawned child has its process"
            if others:  # off the guest's CPU
                os.sched_setaffinity(proc.pid, others)
            sup.wait_ready(r, ready_timeout=READY_TIMEOUT_S)
            mem.sample({"recorder": proc.pid}, force=True)
            sampler.start()
            print(
                f"recorder on the host (CPUs {','.join(map(str, sorted(others))) or 'any'}),"
                f" over the link {link.device} ({link.host} <-> guest {link.guest})",
                file=sys.stderr,
            )
            env = {**os.environ, ZENOH_CONFIG_ENV: str(zcfg)}
            rc = sandbox.run_in_sandbox(
                [*inner, "--run-dir", str(run_dir), "--recorder-outside"],
                cwd=Path.cwd(),
                env=env,
                timeout=None,
                cpu=cpu,
                link=link,
                grace=sandbox.GRACE_S if grace is None else grace,
            )
        except (ChildFailed, SandboxError) as exc:  # the guest's own failure included
            failure = str(exc)
        except KeyboardInterrupt:
            failure = "stopped by signal"
        finally:
            sampling.set()
            if sampler.is_alive():
                sampler.join(5.0)
            if r.proc is not None:
                mem.sample({"recorder": r.proc.pid}, force=True)
                code = sup.stop_one(r, sig=signal.SIGINT)  # flush and close the file
                if code != 0 and failure is None:
                    failure = f"recorder {describe_exit(code)}; its log ({r.log_file}):\n{r.tail()}"
    report = _merge_report(run_dir, mem, warm_s=WARM_S)
    report["recorder_where"] = f"host, over {link.host} <-> {link.guest}"
    if code is not None:  # stopped here, after the guest's children
        report.setdefault("exit_codes", {})["recorder"] = code
    _judge_recorder(report, run_dir, code)
    write_report(run_dir / "report.json", report)
    if rec.exists():
        reviewed = review_into(report, rec, review=not args.no_review)
        failure = failure or reviewed
    return UpResult((rc or stop.exit_code or EXIT_FAILED) if failure else rc, report, failure)


def _judge_recorder(report: dict[str, Any], run_dir: Path, code: int | None) -> None:
    """The host recorder's exit status and tally into the guest's verdict on the run."""
    from hil.runtime.events import read_events

    problems = recorder_problems(code, read_events(run_dir / "recorder.events.jsonl"))
    v = report.get("validity")
    if problems and isinstance(v, dict):
        v["verdict"] = "INVALID"
        v["reasons"] = [*(v.get("reasons") or []), *problems]


def _merge_report(run_dir: Path, mem: MemoryLog, *, warm_s: float) -> dict[str, Any]:
    """The guest's report.json and memory.csv with the recorder's memory added."""
    f = run_dir / "report.json"
    report: dict[str, Any] = json.loads(f.read_text()) if f.exists() else {}
    csv = run_dir / "memory.csv"
    merged = MemoryLog.read_csv(csv) if csv.exists() else MemoryLog()
    wall0 = report.get("memory_t0_wall")
    shift = (
        float(wall0)
        if isinstance(wall0, (int, float))
        else (min((s.samples[0][0] for s in mem.series if s.samples), default=0.0))
    )
    for s in mem.series:  # on the guest's timeline: seconds from its first sample
        s.samples = [(t - shift, k) for t, k in s.samples]
    merged.series[:0] = mem.series
    merged.write_csv(csv)
    report["memory"] = merged.report(warm_s=warm_s)
    return report
