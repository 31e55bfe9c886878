"""The shipped systemd units: a dedicated user, only the capabilities each needs, the
usual hardening, and ``systemd-analyze verify`` finds nothing to say about them
(skipped, with the reason, where systemd-analyze is not installed)."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from hil.resources import CONFIG_DIR

UNITS = CONFIG_DIR / "systemd"
#: unit file -> (the user it runs as, the capabilities it may have)
EXPECTED = {
    "kiln-hil-controller@.service": ("kiln-hil", {"CAP_SYS_NICE", "CAP_IPC_LOCK"}),
    "kiln-hil-emulator@.service": ("kiln-hil", {"CAP_SYS_NICE", "CAP_IPC_LOCK"}),
    "kiln-hil-recorder.service": ("kiln-hil", set()),
    "kiln-hil-vcan.service": (None, {"CAP_NET_ADMIN", "CAP_SYS_MODULE"}),
}
HARDENING = {
    "NoNewPrivileges": "yes",
    "ProtectSystem": "strict",
    "ProtectHome": "yes",
    "PrivateTmp": "yes",
    "ProtectKernelTunables": "yes",
    "ProtectControlGroups": "yes",
    "RestrictNamespaces": "yes",
}


def service(path: Path) -> dict[str, str]:
    """The [Service] section's keys (the last value of each)."""
    out: dict[str, str] = {}
    section = ""
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if m := re.fullmatch(r"\[(\w+)\]", line):
            section = m.group(1)
        elif section == "Service":
            k, _, v = line.partition("=")
            out[k] = v
    return out


def test_every_unit_is_listed() -> None:
    assert {p.name for p in UNITS.glob("*.service")} == set(EXPECTED)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_a_dedicated_user_only_the_capabilities_needed_and_hardening(name: str) -> None:
    user, caps = EXPECTED[name]
    s = service(UNITS / name)
    assert s.get("User") == user, name  # vcan: root, for ip link and modprobe
    assert set(s["CapabilityBoundingSet"].split()) == caps, name
    assert set(s.get("AmbientCapabilities", "").split()) <= caps, name
    for key, value in HARDENING.items():
        assert s.get(key) == value, f"{name}: {key}"


def test_the_sysusers_file_creates_the_services_user() -> None:
    lines = (UNITS / "kiln-hil.sysusers.conf").read_text().splitlines()
    assert any(re.match(r"^u\s+kiln-hil\s", line) for line in lines)


def test_systemd_analyze_verify_finds_nothing(tmp_path: Path) -> None:
    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.skip("systemd-analyze is not installed here (Debian: apt-get install systemd)")
    units = []
    for name in EXPECTED:
        dest = tmp_path / name.replace("@.", "@paper-set2.")  # a template needs an instance
        shutil.copy(UNITS / name, dest)
        units.append(dest)
    r = subprocess.run(
        [exe, "verify", *map(str, units)], capture_output=True, text=True, timeout=120
    )
    out = (r.stdout + r.stderr).strip()
    assert r.returncode == 0 and out == "", out
