"""KILN_HIL_SHARD (tests.support.shard): every test file in exactly one shard, balanced."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from tests.support import rigproc
from tests.support.shard import DEFAULT_WEIGHT_S, FILE_WEIGHT_S, parse_shard, shard_of_files


def test_every_file_in_one_shard_heaviest_first_to_the_lightest() -> None:
    files = [*FILE_WEIGHT_S, "test_new.py"]
    for n in (1, 2, 3):
        where = shard_of_files(files + files[:2], n)  # one entry per test, not per file
        assert set(where) == set(files) and set(where.values()) <= set(range(n))
        loads = [
            sum(FILE_WEIGHT_S.get(f, DEFAULT_WEIGHT_S) for f in files if where[f] == k)
            for k in range(n)
        ]
        # Greedy: no shard is heavier than another by more than its lightest file.
        assert max(loads) - min(loads) <= max(FILE_WEIGHT_S.values()), loads
    where = shard_of_files(files, 2)
    assert where["test_up.py"] != where["test_telemetry_isolation.py"]
    assert shard_of_files(list(reversed(files)), 2) == where  # the same in every process


@pytest.mark.parametrize("text", ["0/2", "3/2", "1", "a/b", "1/0", ""])
def test_bad_shard_is_a_usage_error(text: str) -> None:
    with pytest.raises(pytest.UsageError, match="KILN_HIL_SHARD"):
        parse_shard(text)


def test_the_shards_of_the_vcan_suite_partition_it() -> None:
    """The whole vcan suite, and its shards 1/2 and 2/2, each collected by a pytest of its
    own (at once: a collection is seconds of imports), as scripts/test.sh runs them."""

    def collect(shard: str | None) -> subprocess.Popen[str]:
        env = {k: v for k, v in os.environ.items() if k != "KILN_HIL_SHARD"}
        if shard:
            env["KILN_HIL_SHARD"] = shard
        argv = [sys.executable, "-m", "pytest", "-m", "vcan", "--collect-only", "-q",
                "-p", "no:cacheprovider", "tests/vcan"]  # fmt: skip
        return subprocess.Popen(
            argv, cwd=rigproc.ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip

    def collected(p: subprocess.Popen[str]) -> list[str]:
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, out + err
        return [line for line in out.splitlines() if "::" in line]

    procs = [collect(shard) for shard in (None, "1/2", "2/2")]
    try:
        whole, one, two = (collected(p) for p in procs)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert one and two and not set(one) & set(two)
    assert sorted(one + two) == sorted(whole)
