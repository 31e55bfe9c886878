#!/usr/bin/env bash
# The test command (README, and what .ci/run calls): set up, lint, then every test.
#
#   1. unit, property and host tests (no CAN needed; includes the sandbox's own tests);
#   2. the vcan tests, on native vcan0 where the kernel has it, otherwise inside the
#      User-Mode Linux sandbox (`hil sandbox`) -- never skipped, never mocked: with
#      KILN_HIL_REQUIRE_VCAN=1 a missing vcan0 fails the run.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
export RERUN_ANALYTICS=0 PYTHONDONTWRITEBYTECODE=1

run_pytest() {  # pytest's exit 5 means no test ran: that is a failure here
    local rc=0
    "$@" || rc=$?
    if [[ $rc -eq 5 ]]; then
        echo "test.sh: no tests were collected by: $*" >&2
        return 1
    fi
    return $rc
}

echo "== ruff"
.venv/bin/ruff check .

echo "== host tests"
# The sandbox's own tests need linux.uml, which bootstrap installs: missing, they fail.
KILN_HIL_REQUIRE_SANDBOX=1 run_pytest .venv/bin/python -m pytest -m "not vcan" -q \
    --durations=5 "$@"

echo "== vcan tests"
if [[ -e /sys/class/net/vcan0 ]]; then
    KILN_HIL_REQUIRE_VCAN=1 run_pytest .venv/bin/python -m pytest -m vcan -q --durations=10 "$@"
else
    echo "(no vcan0 on this kernel: running them inside the UML sandbox)"
    run_pytest .venv/bin/hil sandbox --timeout 1500 -- \
        .venv/bin/python -m pytest -m vcan -q -p no:cacheprovider --durations=10 "$@"
fi
