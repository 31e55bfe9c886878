#!/usr/bin/env bash
# The main job (README): set up, then a recorded HIL run of the paper's Simulation
# Set II on a CAN bus (native vcan0, or the UML sandbox where the kernel has none),
# the metrics printed from the recording, and the recording verified.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
export RERUN_ANALYTICS=0
out=${1:-out/paper-set2.rrd}
mkdir -p "$(dirname "$out")"
.venv/bin/hil up --scenario paper-set2 --record "$out"
.venv/bin/rerun rrd verify "$out"
echo "recording: $out (open it with: .venv/bin/hil review $out --open)"
