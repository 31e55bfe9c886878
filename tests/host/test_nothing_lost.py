"""Nothing lost at the end: a full disk keeps the emulator's trace spool, a killed recorder
leaves a file named partial, reports are synced.

The disk-full tests mount a real tmpfs of a few dozen kB (root; the test machines and the
guest are), so the error is the kernel's ENOSPC, not a mock.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest

from hil.config.schema import load_rig, load_scenario
from hil.errors import EXIT_FAILED, EXIT_INVALID, EXIT_OK
from hil.protocol.codec import Codec
from hil.recording.rrd import commit_recording, partial_path, rrd_verify
from hil.recording.run import DRAIN_S
from hil.rig.report import exit_status, judge_run, recorder_problems, render_report, write_report
from hil.rig.up import GUEST_STOP_S, STOP_GRACE_S, STOP_ORDER
from plant_emulator.trace import CHUNK_ROWS, KEYS, Trace, read_spool

ROOT = Path(__file__).resolve().parents[2]
ROW_BYTES = 8 * len(KEYS)


@contextlib.contextmanager
def small_fs(where: Path, size_kib: int) -> Iterator[Path]:
    """A tmpfs of ``size_kib`` KiB mounted at ``where`` for the test."""
    where.mkdir()
    res = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_kib}k", "tmpfs", str(where)],
        capture_output=True,
        text=True,
        check=False,
    )
    if res.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here (needs root): {res.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def test_a_full_disk_keeps_the_spooled_rows(tmp_path: Path) -> None:
    with small_fs(tmp_path / "fs", 64) as fs:
        tr = Trace(fs / "trace.npz")
        n = 0
        with pytest.raises(OSError) as err:
            for n in range(100 * CHUNK_ROWS):
                tr.append(tuple(float(n * len(KEYS) + j) for j in range(len(KEYS))))
        assert err.value.errno == errno.ENOSPC
        tr.close()  # what the emulator's ``finally`` does
        part = fs / "trace.npz.part"
        assert part.exists(), "the spool was deleted on the disk-full error"
        kept = read_spool(part)
        rows = kept["t"].size
        assert rows >= CHUNK_ROWS, f"only {rows} rows kept of {n} appended"
        for j, k in enumerate(KEYS):
            assert np.array_equal(kept[k], np.arange(rows) * len(KEYS) + j)


def test_the_emulator_keeps_its_trace_spool_when_the_disk_fills(tmp_path: Path) -> None:
    """The daemon's own path: main_emulator raises on ENOSPC, its spool stays."""
    from plant_emulator.daemon import main_emulator

    rig = load_rig()
    sc = load_scenario("paper-set2")
    channel = f"h5-{uuid.uuid4().hex}"
    # one chunk fits, the second does not
    size_kib = (CHUNK_ROWS * ROW_BYTES) // 1024 + 8
    with (
        small_fs(tmp_path / "fs", size_kib) as fs,
        can.Bus(interface="virtual", channel=channel) as bus,
    ):
        trace = fs / "emulator-trace.npz"
        with pytest.raises(OSError) as err:
            main_emulator(
                scenario=sc,
                rig=rig,
                bus=bus,
                codec=Codec(),
                telemetry=None,
                speed=200.0,
                duration=None,
                ready_file=None,
                summary_file=None,
                trace_file=trace,
            )
        assert err.value.errno == errno.ENOSPC
        part = trace.with_name(trace.name + ".part")
        assert part.exists(), "the emulator's finally deleted the trace spool"
        kept = read_spool(part)
        assert kept["t"].size >= CHUNK_ROWS
        assert np.all(np.diff(kept["t"]) > 0), "the kept rows are the run's, in order"
        assert not list(fs.glob("*.tmp"))


def test_saving_on_a_full_disk_leaves_no_partial_npz_and_keeps_the_spool(tmp_path: Path) -> None:
    with small_fs(tmp_path / "fs", 48) as fs:
        tr = Trace(fs / "t.npz")
        for i in range(CHUNK_ROWS + 10):
            tr.append(tuple(float(i) for _ in KEYS))
        filler = fs / "filler"
        with contextlib.suppress(OSError), filler.open("wb") as fh:
            fh.write(b"x" * (64 * 1024))  # the rest of the disk
        with pytest.raises(OSError):
            tr.save(control_start=1.0)
        tr.close()
        assert not (fs / "t.npz").exists()
        assert not list(fs.glob("*.tmp"))
        assert (fs / "t.npz.part").exists()


def test_a_saved_trace_is_complete_and_its_spool_gone(tmp_path: Path) -> None:
    tr = Trace(tmp_path / "t.npz")
    for i in range(CHUNK_ROWS * 2 + 3):
        tr.append(tuple(float(i) for _ in KEYS))
    tr.save(control_start=2.0)
    assert not (tmp_path / "t.npz.part").exists()
    assert not list(tmp_path.glob("*.tmp"))
    assert np.load(tmp_path / "t.npz")["t"].size == CHUNK_ROWS * 2 + 3
    assert os.path.getsize(tmp_path / "t.npz") > 0


# ------------------------------------------------------------------ the recording


def _record(tmp: Path, out: Path) -> subprocess.Popen:
    ready = tmp / "rec.ready"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "record",
            "--out",
            str(out),
            "--ready-file",
            str(ready),
            "--events",
            str(tmp / "recorder.events.jsonl"),
            "--zenoh",
            str(_zenoh_config(tmp)),
        ],
        cwd=ROOT,
        env={**os.environ, "CI": "1"},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 60
    while not ready.exists():
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        assert time.monotonic() < deadline, "the recorder was not ready in 60 s"
        time.sleep(0.05)
    return proc


def _zenoh_config(tmp: Path) -> Path:
    """The shipped peer config with the recorder on a free port of its own (no clash with
    a recorder another test or a rig runs)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    text = (ROOT / "config" / "zenoh-peer.json5").read_text()
    assert "127.0.0.1:17447" in text
    out = tmp / "zenoh.json5"
    out.write_text(text.replace("127.0.0.1:17447", f"127.0.0.1:{port}"))
    return out


def test_a_killed_recorder_leaves_a_file_that_says_it_is_partial(tmp_path: Path) -> None:
    out = tmp_path / "run.rrd"
    out.write_text("an earlier run's recording")
    proc = _record(tmp_path, out)
    assert not out.exists(), "an earlier run's file is left under this run's name"
    assert partial_path(out).exists()
    proc.kill()
    proc.wait()
    assert not out.exists()
    assert partial_path(out).exists() and partial_path(out).name == "run.rrd.partial"


def test_a_recorder_that_ends_renames_its_verified_file(tmp_path: Path) -> None:
    out = tmp_path / "run.rrd"
    proc = _record(tmp_path, out)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(60) == 0, proc.stderr.read() if proc.stderr else ""
    assert out.exists() and not partial_path(out).exists()
    assert rrd_verify(out)[0]


def test_a_recording_that_fails_verification_keeps_its_partial_name(tmp_path: Path) -> None:
    out = tmp_path / "bad.rrd"
    partial_path(out).write_bytes(b"RRF2" + b"\0" * 64)  # a header and nothing sound
    ok, why = commit_recording(out)
    assert not ok and "left under its partial name" in why
    assert partial_path(out).exists() and not out.exists()


# ---------------------------------------------------------------- the run's verdict


def test_reports_are_synced_before_they_are_renamed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    synced: list[str] = []
    real = os.fsync

    def fsync(fd: int) -> None:
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    f = tmp_path / "report.json"
    write_report(f, {"scenario": "x"})
    assert json.loads(f.read_text()) == {"scenario": "x"}
    assert any(s.startswith(str(f) + ".") and s.endswith(".tmp") for s in synced), synced
    assert str(tmp_path) in synced, "the directory (the rename) was not synced"
    assert not list(tmp_path.glob("*.tmp"))


def _run_dir(tmp: Path, *, recorder_code: int | None, lost: int = 0) -> dict:
    (tmp / "controller.events.jsonl").write_text(
        json.dumps(
            {"event": "state", "t": 30.0, "from": "RUNNING", "to": "SAFE", "fault": "SENSOR_STALE"}
        )
        + "\n"
    )
    (tmp / "emulator.events.jsonl").write_text(
        json.dumps({"event": "watchdog_trip", "t": 131.0}) + "\n"
    )
    report: dict = {
        "emulator": {"cycles": 19000, "overruns": 900, "watchdog_trips": 1},
        "controller": {"cycles": 18000, "overruns": 800, "t0": 1.0},
        "exit_codes": {"controller": 0, "emulator": 0},
    }
    if recorder_code is not None:
        report["exit_codes"]["recorder"] = recorder_code
        (tmp / "recorder.events.jsonl").write_text(
            json.dumps({"event": "recorder", "lost": lost, "sink_errors": 0}) + "\n"
        )
    return report


def test_the_verdict_discounts_the_faults_and_the_end_and_counts_the_recorder(
    tmp_path: Path,
) -> None:
    from hil.faults.spec import parse_faults

    rig = load_rig()
    faults = parse_faults(["sensor_stuck:28:2"])  # 29-31 s on the plant's clock
    report = _run_dir(tmp_path, recorder_code=0)
    v = judge_run(report, tmp_path, bounds=rig.validity, faults=faults, duration=130.0)
    assert v["verdict"] == "VALID", v
    assert exit_status(None, report) == EXIT_OK
    # the same run without the fault: the SAFE episode at 30 s is the machine's
    report = _run_dir(tmp_path, recorder_code=0)
    v = judge_run(report, tmp_path, bounds=rig.validity, duration=130.0)
    assert v["verdict"] == "INVALID" and "stale-data" in v["reasons"][0]
    assert exit_status(None, report) == EXIT_INVALID
    assert "run INVALID: 1 stale-data" in render_report(report, as_json=False)
    # the recorder's exit status and tally are part of the verdict
    report = _run_dir(tmp_path, recorder_code=5, lost=12)
    v = judge_run(report, tmp_path, bounds=rig.validity, faults=faults, duration=130.0)
    assert v["verdict"] == "INVALID"
    assert v["recorder"] == [
        "the recorder counted 12 samples lost",
        "the recorder exited with status 5",
    ]
    assert exit_status("x", report) == EXIT_FAILED


def test_a_recorder_killed_before_its_tally_is_named() -> None:
    assert recorder_problems(-9) == ["the recorder killed by SIGKILL, without its closing tally"]
    assert recorder_problems(0, [{"event": "recorder", "lost": 0}]) == []


# ------------------------------------------------------------------ the sandbox


SANDBOXED = """
import sys
from pathlib import Path
from hil.rig.sandbox import run_in_sandbox
payload = (
    f"trap 'sleep 11; echo done > {sys.argv[1]}; exit 7' TERM; "
    f"echo up > {sys.argv[2]}; while true; do sleep 0.2; done"
)
sys.exit(run_in_sandbox(["/bin/bash", "-c", payload], cwd=Path.cwd(), timeout=300,
                        grace=float(sys.argv[3])))
"""


@pytest.mark.timeout(180)
def test_the_sandbox_waits_for_a_payload_whose_shutdown_takes_longer_than_10_s(
    tmp_path: Path,
) -> None:
    """A payload that needs 11 s after SIGTERM (the guest's `hil up` stopping its
    children in turn) is not cut off: its last writes land and its status comes back."""
    done, up = tmp_path / "done", tmp_path / "up"
    proc = subprocess.Popen(
        [sys.executable, "-c", SANDBOXED, str(done), str(up), str(GUEST_STOP_S)], cwd=ROOT
    )
    try:
        deadline = time.monotonic() + 120
        while not up.exists():
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(120) == 7
        assert done.read_text() == "done\n"
    finally:
        proc.kill()
    assert len(STOP_ORDER) * STOP_GRACE_S + DRAIN_S <= GUEST_STOP_S
