"""The embedded reference controller in C (``controller/embedded``): build, parameters, argv.

- :func:`build` compiles ``kiln-ctrl`` (and ``libkilnlaw.so``, the law for the
  equivalence tests) into a user cache folder named by a hash of the C sources, the
  DBC, the compiler and its flags, so a stale build is never used and an installed
  package builds on first use.  The frame packing is generated from the DBC by
  ``cantools generate_c_source`` into that folder, beside ``kiln_dbc.h`` (the E2E data
  IDs, counter deltas, scales and ranges): build outputs, never committed.
- :func:`params_text` writes the design, references and timing of a validated
  scenario and rig as the program's parameter file; nothing is typed in twice.
- :func:`embedded_argv`: what ``hil up --controller embedded`` starts.

A missing compiler raises :class:`~hil.errors.HilError` with what to install.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path

from hil.analysis import build as design_build
from hil.analysis.feasibility import envelope_grid, operating_points
from hil.config.schema import Rig, Scenario, dbc_path, load_rig, load_scenario_file
from hil.errors import ConfigError, HilError
from hil.protocol.codec import Codec
from hil.runtime.node import sender_period

#: The C sources' package (shipped as package data).
SOURCE_PACKAGE = "controller.embedded"
#: The compiler flags (part of the cache key).
CFLAGS = ("-std=c11", "-O2", "-Wall", "-Wextra", "-Werror", "-D_GNU_SOURCE")
#: The program's translation units, besides the generated ``kiln_hil.c``.
PROGRAM_SOURCES = (
    "main.c",
    "bus.c",
    "ctrl.c",
    "frames.c",
    "modes.c",
    "params.c",
    "law.c",
    "e2e.c",
    "e2e_sm.c",
)
#: The shared library for the tests: the law, E2E and the modes, with the harness.
LIBRARY_SOURCES = ("law.c", "e2e.c", "e2e_sm.c", "modes.c", "harness.c")
#: The plant's cyclic frames, which the controller checks with the E2E state machine.
CHECKED = ("PlantTemps", "PlantStatus", "PlantClock", "PlantSession")
#: SetPoints as the rig's [security] takes them (its mode).
SECURITY_MODES = {"off": 0, "unauthenticated": 1, "authenticated": 2}
PROGRAM = "kiln-ctrl"
LIBRARY = "libkilnlaw.so"
#: The frames whose E2E parameters and signal ranges the C code reads from kiln_dbc.h.
DBC_FRAMES = (
    "PlantTemps",
    "PlantStatus",
    "PlantClock",
    "PlantSession",
    "SetPoints",
    "HeatCmd",
    "CtrlStatus",
    "CtrlGains",
    "CtrlSliding",
)


@dataclass(frozen=True)
class Built:
    """A build in the cache: the program and the test library."""

    folder: Path
    program: Path
    library: Path


def source_dir() -> Path:
    root = files(SOURCE_PACKAGE)
    if not isinstance(root, Path):
        raise HilError(f"the embedded controller's sources ({SOURCE_PACKAGE}) are not on disk")
    return root


def cache_root() -> Path:
    """$XDG_CACHE_HOME/kiln-hil/embedded (~/.cache when unset)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "kiln-hil" / "embedded"


def compiler() -> str:
    """The C compiler ($CC, else gcc, else cc); HilError naming what to install."""
    for name in (os.environ.get("CC"), "gcc", "cc"):
        if name and shutil.which(name):
            return name
    raise HilError(
        "no C compiler found (gcc or cc, or $CC) to build the embedded controller: "
        "install one, e.g. `sudo apt-get install build-essential` (scripts/bootstrap.sh does)"
    )


def dbc_header(codec: Codec) -> str:
    """``kiln_dbc.h``: what the C code needs from the DBC besides the generated packing."""
    lines = [
        "/* Generated from the DBC by hil.rig.embedded: E2E parameters, scales and ranges. */",
        "#ifndef KILN_DBC_H",
        "#define KILN_DBC_H",
    ]
    for name in DBC_FRAMES:
        e2e = codec.e2e(name)
        lines.append(f"#define KH_DBC_{name}_DATA_ID {e2e.data_id}u")
        lines.append(f"#define KH_DBC_{name}_MAX_DELTA {e2e.max_delta_counter_init}")
        for s in codec.frame(name).signals:
            pre = f"KH_DBC_{name}_{s.name}"
            lo = "(-INFINITY)" if s.minimum is None else repr(float(s.minimum))
            hi = "INFINITY" if s.maximum is None else repr(float(s.maximum))
            lines += [
                f"#define {pre}_MIN ({lo})",
                f"#define {pre}_MAX ({hi})",
                f"#define {pre}_SCALE ({float(s.factor)!r})",
                f"#define {pre}_OFFSET ({float(s.offset)!r})",
            ]
    lines.append("#endif")
    return "\n".join(lines) + "\n"


def _key(cc: str, dbc: Path) -> str:
    h = hashlib.sha256()
    src = source_dir()
    for p in sorted([*src.glob("*.c"), *src.glob("*.h")]):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    h.update(dbc.read_bytes())
    h.update(" ".join((cc, *CFLAGS)).encode())
    try:
        h.update(subprocess.run([cc, "--version"], capture_output=True, check=False).stdout)
    except OSError as exc:
        raise HilError(f"C compiler {cc!r} cannot be run: {exc}") from None
    return h.hexdigest()[:16]


def _run(cmd: list[str], what: str) -> None:
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise HilError(f"building the embedded controller failed ({what}):\n{res.stderr.strip()}")


def build(dbc: Path | None = None, *, cache: Path | None = None) -> Built:
    """Build (or find in the cache) ``kiln-ctrl`` and ``libkilnlaw.so`` for ``dbc``."""
    cc = compiler()
    dbc = Path(dbc) if dbc is not None else dbc_path(load_rig())
    if not dbc.is_file():
        raise ConfigError(f"{dbc}: DBC file not found")
    folder = (cache or cache_root()) / _key(cc, dbc)
    out = Built(folder, folder / PROGRAM, folder / LIBRARY)
    if out.program.is_file() and out.library.is_file():
        return out
    tmp = folder.with_name(f"{folder.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    _run(
        [sys.executable, "-m", "cantools", "generate_c_source", str(dbc), "-o", str(tmp)],
        "cantools generate_c_source",
    )
    generated = tmp / f"{dbc.stem}.c"
    if dbc.stem != "kiln_hil":  # the C code includes kiln_hil.h
        raise ConfigError(f"{dbc}: the embedded controller is generated from a DBC named kiln_hil")
    (tmp / "kiln_dbc.h").write_text(dbc_header(Codec(dbc)))
    src = source_dir()
    inc = ["-I", str(tmp), "-I", str(src)]
    _run(
        [
            cc,
            *CFLAGS,
            *inc,
            "-o",
            str(tmp / PROGRAM),
            *(str(src / s) for s in PROGRAM_SOURCES),
            str(generated),
            "-lm",
        ],
        PROGRAM,
    )
    _run(
        [
            cc,
            *CFLAGS,
            "-fPIC",
            "-shared",
            *inc,
            "-o",
            str(tmp / LIBRARY),
            *(str(src / s) for s in LIBRARY_SOURCES),
            "-lm",
        ],
        LIBRARY,
    )
    try:
        tmp.rename(folder)
    except OSError:  # built meanwhile by another process: use that one
        shutil.rmtree(tmp, ignore_errors=True)
    return out


# ----------------------------------------------------------------------------- parameters


def _f(*values: float) -> str:
    return " ".join(repr(float(v)) for v in values)


def params_text(sc: Scenario, rig: Rig) -> str:
    """The parameter file of ``sc`` on ``rig``: one ``key value...`` line each."""
    codec = Codec(dbc_path(rig))
    e = rig.e2e
    d = sc.design
    k = design_build.design(sc).coeffs
    tuning = design_build.tuning(sc)
    g1, g2 = envelope_grid(sc)
    refs = design_build.References.of(sc)
    c, rt = rig.controller, rig.realtime
    lines = [
        "# kiln-hil embedded controller parameters, written by `hil embedded params`",
        f"scenario {sc.name}",
        f"coeffs {_f(k.Tamb, k.a1, k.a2, k.A, k.B, k.C)}",
        f"c_range {_f(d.cmin, d.cmax)}",
        f"eta {_f(*d.eta)}",
        f"phi {_f(*d.phi)}",
        f"sigma {_f(tuning.sigma.lo, tuning.sigma.hi, tuning.sigma.e_lo, tuning.sigma.e_hi)}"
        f" {tuning.sigma_on}",
        f"eps {_f(tuning.eps.lo, tuning.eps.hi, tuning.eps.e_lo, tuning.eps.e_hi)} {tuning.eps_on}",
        f"bound {1 if d.bound == 'structured' else 0}",
        f"command_limit_W {_f(d.command_limit_W)}",
        f"rate_hz {_f(d.rate_hz)}",
        f"initial {_f(*refs.initial)}",
    ]
    for ch, segs in enumerate(refs.segments, start=1):
        lines += [f"segment {ch} {_f(*seg)}" for seg in segs]
    lines.append(f"envelope {_f(g1[0], g1[-1], g2[0], g2[-1])} {len(g1)}")
    lines += [f"point {_f(*p)}" for p in operating_points(sc)]
    lines += [
        f"stale_timeout_s {_f(c.stale_timeout_s)}",
        f"status_period_s {_f(c.status_period_s)}",
        f"phase_margin_s {_f(c.phase_margin_s)}",
        f"takeover_slew_W_per_s {_f(c.takeover_slew_W_per_s)}",
        f"watchdog_timeout_s {_f(rig.emulator.watchdog_timeout_s)}",
        f"sched_fifo_priority {rt.sched_fifo_priority}",
        f"mlockall {int(rt.mlockall)}",
        f"timer_slack_ns {-1 if rt.timer_slack_ns is None else rt.timer_slack_ns}",
        "e2e "
        + " ".join(
            str(getattr(e, f))
            for f in (
                "max_no_new_or_repeated_data",
                "sync_counter_init",
                "window_size",
                "min_ok_state_init",
                "max_error_state_init",
                "min_ok_state_valid",
                "max_error_state_valid",
                "min_ok_state_invalid",
                "max_error_state_invalid",
            )
        ),
        f"min_gap_cycles {_f(e.min_gap_cycles)}",
        "sender_period_s " + _f(*(sender_period(codec, n, rig.emulator.step_s) for n in CHECKED)),
        f"security_mode {SECURITY_MODES[rig.security.mode]}",
        f"setpoint_lifetime_s {_f(rig.security.setpoint_lifetime_s)}",
    ]
    if len(g1) != len(g2):
        raise ConfigError(f"{sc.name}: the envelope grid must be square for the C controller")
    return "\n".join(lines) + "\n"


def write_params(sc: Scenario, rig: Rig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(params_text(sc, rig))
    return path


def embedded_argv(scenario: Path, workdir: Path, *, rig: Path | None = None) -> list[str]:
    """Build if needed, write ``workdir/embedded.params`` for ``scenario``, and return the
    argv that starts the C controller (the rest comes from the KILN_HIL_* environment)."""
    rig_cfg = load_rig(rig)
    sc = load_scenario_file(Path(scenario))
    built = build(dbc_path(rig_cfg))
    params = write_params(sc, rig_cfg, Path(workdir) / "embedded.params")
    return [str(built.program), "--params", str(params)]
