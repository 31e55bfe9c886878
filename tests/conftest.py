"""Shared fixtures.

vcan tests (marker ``vcan``) need a real SocketCAN ``vcan0``.  Where it is
missing they are skipped with the command that runs them for real; with
``KILN_HIL_REQUIRE_VCAN=1`` (set by the test command inside the sandbox and on
native vcan machines) a missing vcan0 is a failure, never a silent skip.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

VCAN = "vcan0"


def vcan_present(channel: str = VCAN) -> bool:
    return Path(f"/sys/class/net/{channel}").exists()


@pytest.fixture
def vcan_channel() -> str:
    if vcan_present():
        return VCAN
    msg = (f"no {VCAN} on this kernel; run `hil sandbox -- python -m pytest -m vcan` "
           "(or scripts/test.sh, which does)")
    if os.environ.get("KILN_HIL_REQUIRE_VCAN") == "1":
        pytest.fail(msg)
    pytest.skip(msg)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    # Every vcan-marked test gets the vcan fixture, so none can forget it.
    for item in items:
        if item.get_closest_marker("vcan") and "vcan_channel" not in item.fixturenames:
            item.fixturenames.insert(0, "vcan_channel")
