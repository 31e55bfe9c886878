"""Shared fixtures and collection rules.

The folders say what a test needs: ``pure/`` nothing but the code (no process, bus or
network), ``host/`` this machine (processes, files, Zenoh on loopback, python-can's
virtual bus, the sandbox's own tests), ``vcan/`` a SocketCAN ``vcan0``.  Every test
under ``vcan/`` carries the ``vcan`` marker and gets the ``vcan_channel`` fixture;
none elsewhere may carry it.

vcan tests need a real ``vcan0``.  Where it is missing they are skipped with the
command that runs them for real; with ``KILN_HIL_REQUIRE_VCAN=1`` (set by the test
command inside the sandbox and on native vcan machines) a missing vcan0 is a failure,
never a silent skip.  ``KILN_HIL_SHARD=k/n`` keeps one shard of the collected files
(:mod:`tests.support.shard`).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.support.shard import Shards
from tests.support.vcan import VCAN, vcan_present

VCAN_DIR = Path(__file__).resolve().parent / "vcan"


@pytest.fixture
def vcan_channel() -> str:
    if vcan_present():
        return VCAN
    msg = (
        f"no {VCAN} on this kernel; run `hil sandbox -- python -m pytest -m vcan` "
        "(or scripts/test.sh, which does)"
    )
    if os.environ.get("KILN_HIL_REQUIRE_VCAN") == "1":
        pytest.fail(msg)
    pytest.skip(msg)


def _in_vcan_dir(item: pytest.Item) -> bool:
    return VCAN_DIR in Path(item.path).resolve().parents


@pytest.hookimpl(tryfirst=True)  # before -m deselects: the folder decides the marker
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if _in_vcan_dir(item):
            item.add_marker(pytest.mark.vcan)
            # Every vcan test gets the vcan fixture, so none can forget it.
            if "vcan_channel" not in item.fixturenames:
                item.fixturenames.insert(0, "vcan_channel")
        elif item.get_closest_marker("vcan"):
            raise pytest.UsageError(f"{item.nodeid}: a vcan test outside tests/vcan/")


def pytest_configure(config: pytest.Config) -> None:
    config.pluginmanager.register(Shards(), "kiln-hil-shards")


_exit_status = 0


@pytest.hookimpl(trylast=True)
def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    global _exit_status
    _exit_status = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config: pytest.Config) -> None:
    """After a pythonfmu FMU ran in this process, end it without Python's finalization,
    as ``hil`` itself does (:func:`hil.cli.entry`): pythonfmu 0.7 leaves the heap in a
    state finalization can abort on, which would turn a passing run into SIGABRT."""
    import sys

    fmu = sys.modules.get("plant_emulator.fmu.load")
    if fmu is not None and fmu.python_fmu_loaded():
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_exit_status)
