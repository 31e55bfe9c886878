#!/usr/bin/env bash
# Set up everything kiln-hil needs on a fresh Debian/Ubuntu machine, idempotently:
# the Debian packages for the vcan sandbox and the CAN tools, and a virtual
# environment in .venv with the project and its test extras.
set -euo pipefail
cd "$(dirname "$0")/.."

DEB_PACKAGES=(user-mode-linux kmod can-utils iproute2 python3-venv)
missing=()
for p in "${DEB_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "ok installed" || missing+=("$p")
done
# gcc builds the embedded C controller (hil embedded build): build-essential only if missing
command -v gcc >/dev/null || command -v cc >/dev/null || missing+=(build-essential)
if ((${#missing[@]})); then
    if [[ $(id -u) -eq 0 ]]; then
        echo "bootstrap: installing Debian packages: ${missing[*]}"
        export DEBIAN_FRONTEND=noninteractive
        apt-get update -qq
        apt-get install -y -qq "${missing[@]}" >/dev/null
    elif command -v sudo >/dev/null && sudo -n true 2>/dev/null; then
        echo "bootstrap: installing Debian packages with sudo: ${missing[*]}"
        sudo apt-get update -qq
        sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
    else
        echo "bootstrap: these Debian packages are missing: ${missing[*]}" >&2
        echo "bootstrap: installing them needs root: sudo apt-get install -y ${missing[*]}" >&2
        exit 1
    fi
fi

PY=${PYTHON:-python3}
if ! "$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
    echo "bootstrap: Python >= 3.11 is needed (found $("$PY" --version 2>&1))" >&2
    exit 1
fi
if [[ ! -x .venv/bin/python ]]; then
    echo "bootstrap: creating .venv"
    "$PY" -m venv .venv
fi
stamp=.venv/.kiln-hil-installed
if [[ ! -f $stamp || pyproject.toml -nt $stamp ]]; then
    echo "bootstrap: installing kiln-hil and its test extras into .venv"
    .venv/bin/python -m pip install -q --upgrade pip
    .venv/bin/python -m pip install -q -e ".[test]"
    touch "$stamp"
fi
# The embedded C controller, built into the user cache (a no-op when it is up to date).
.venv/bin/hil embedded build >/dev/null ||
    echo "bootstrap: the embedded controller is not built (run hil embedded build)" >&2
# Rerun's CLI asks about analytics on first use; never let it phone home here.
.venv/bin/rerun analytics disable >/dev/null 2>&1 || true
