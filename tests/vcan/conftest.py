"""Runs of the rig that tests in several vcan files assert on, each made once a session.

A run costs tens of seconds in the sandbox's one emulated CPU; where two files look at
different properties of the same kind of run, the run is made here and both assert on
it (a file run alone makes it itself).
"""

from __future__ import annotations

import pytest

from tests.support import rigproc
from tests.support.closed_loop import DaemonRun, daemon_loop
from tests.support.uprun import need_vcan

#: The paper-set1 closed loop: the sandbox's speed-up, the control the offline twin is
#: compared over (the paper's runs are 200 s).
SET1_SPEED = 2.0
SET1_S = 80.0


@pytest.fixture(scope="session")
def set1_no_peer(tmp_path_factory: pytest.TempPathFactory) -> DaemonRun:
    """Emulator + controller on paper-set1, 80 s of control at 2x, each with its telemetry
    on and alone on Zenoh (no recorder, and not even each other).

    tests/vcan/test_rig.py holds it to the offline model; tests/vcan/
    test_telemetry_isolation.py asserts that the daemons control with no Zenoh peer and
    compares its recorder-killed run with this one's first 60 s.  Made again (at most
    rigproc.RUN_ATTEMPTS times) while the guest was starved."""
    need_vcan()
    base = tmp_path_factory.mktemp("set1-nopeer")
    run, note = rigproc.unstarved(
        lambda n: daemon_loop(
            base / f"attempt{n}", "paper-set1", speed=SET1_SPEED, duration=SET1_S, no_peer=True
        ),
        lambda r: r.starved(),
        "paper-set1 no-peer run",
        lambda r: r.load,
    )
    run.earlier = note
    return run
