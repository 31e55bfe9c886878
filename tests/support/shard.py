"""``KILN_HIL_SHARD=k/n``: the k-th of n shards of the collected tests, whole files each.

So that scripts/test.sh can run the vcan suite in two sandboxes side by side (their
module-scoped runs are not made twice).  Every file lands in exactly one shard: the
files, heaviest first by :data:`FILE_WEIGHT_S`, each go to the shard with the least
weight so far.
"""

from __future__ import annotations

import os

import pytest

#: Wall s of each vcan test file in the sandbox on a quiet host (scripts/test.sh's
#: --durations); a file not listed counts DEFAULT_WEIGHT_S.
FILE_WEIGHT_S = {
    "test_up.py": 165.0,
    "test_campaign.py": 150.0,
    "test_any_controller.py": 130.0,
    "test_honest_runs.py": 85.0,
    "test_rig.py": 85.0,
    "test_telemetry_isolation.py": 80.0,
    "test_fmu.py": 50.0,
    "test_multihost.py": 35.0,
    "test_emulator.py": 30.0,
}
DEFAULT_WEIGHT_S = 60.0


def shard_of_files(files: list[str], n: int) -> dict[str, int]:
    """Each file's shard (0 .. n-1): heaviest first, each to the lightest shard so far
    (ties: the lower shard, then the name, so every process computes the same split)."""
    load = [0.0] * n
    out: dict[str, int] = {}
    for f in sorted(set(files), key=lambda f: (-FILE_WEIGHT_S.get(f, DEFAULT_WEIGHT_S), f)):
        k = min(range(n), key=lambda i: (load[i], i))
        out[f] = k
        load[k] += FILE_WEIGHT_S.get(f, DEFAULT_WEIGHT_S)
    return out


def parse_shard(text: str) -> tuple[int, int]:
    """``"k/n"`` (1 <= k <= n) -> (k - 1, n); a clear error otherwise."""
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        k = n = 0
    if not 1 <= k <= n:
        raise pytest.UsageError(f"KILN_HIL_SHARD={text!r}: expected k/n with 1 <= k <= n")
    return k - 1, n


class Shards:
    """The pytest plugin that keeps this process's shard (``KILN_HIL_SHARD``)."""

    @pytest.hookimpl(trylast=True)  # after -m/-k deselection: the shards split what runs
    def pytest_collection_modifyitems(
        self, config: pytest.Config, items: list[pytest.Item]
    ) -> None:
        shard = os.environ.get("KILN_HIL_SHARD")
        if not shard:
            return
        k, n = parse_shard(shard)
        where = shard_of_files([item.path.name for item in items], n)
        keep = [item for item in items if where[item.path.name] == k]
        if len(keep) < len(items):
            config.hook.pytest_deselected(items=[i for i in items if where[i.path.name] != k])
            items[:] = keep
