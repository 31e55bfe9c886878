"""A closed loop of the two daemons on vcan0, and what the vcan tests hold one to (not a test).

:func:`daemon_loop` runs ``hil emulator`` (with its trace) and ``hil controller
--duration`` as real processes, optionally with each one's telemetry on and no Zenoh
peer at all (:func:`isolated_rig`); :func:`held_to_offline` and :func:`closed_loop_check`
are the HIL-vs-offline assertions that tests/vcan/test_rig.py, test_up.py,
test_embedded.py and test_any_controller.py share, so that one run can carry them
wherever it is made.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.protocol.enums import PlantMode
from tests.support import rigproc
from tests.support.uprun import daemons_load

# HIL vs offline (simulate(), delay_samples=1), and why these bounds: the bus quantises
# dT to 1 mK; the controller's phase against the plant's tick is random (a command lands
# at the next tick, 0..1 sample late on top of the one-sample delay the offline model
# has; the metrics are taken on the controller's own scenario origin, not the emulator's
# control_start, which lags it); on the shared single-CPU machine the odd overrun holds a
# command one tick longer.  Each of these moves the 150 K step by milliseconds, so: rise
# time within 0.5 s (offline 18.6 s), ΔT2 deviation within 50 mK of the offline one
# (offline 3-4 mK; 1 mK quantisation feeds straight into the ΔT2 loop), final heat flows
# within 2 % at 80 s (offline 104 / 36 kW: the delivered heat still settles by ~0.3 kW/s
# behind its 5 s lag, so the phase moves it by tenths of a percent, and the last tick may
# already carry the controller's final zero command).
RISE_TOL_S = 0.5
DT2_DEV_TOL_K = 0.05
HEAT_TOL = 0.02
#: The metrics compared with the offline twin.
KEYS = (
    "dT1_rise_time_s",
    "dT2_max_dev_K",
    "Tf1_final_W",
    "Tf2_final_W",
    "dT1_final_error_K",
    "dT1_overshoot_K",
)


@dataclass
class DaemonRun:
    """One closed loop's files: the emulator's trace and both summaries, logs, events."""

    trace: dict[str, Any]
    emu: dict[str, Any]
    ctl: dict[str, Any]
    ctl_log: str
    emu_log: str
    speed: float = field(default=1.0, kw_only=True)
    duration: float = field(default=math.nan, kw_only=True)  # the controller's --duration
    earlier: str = field(default="", kw_only=True)  # starved attempts made before this one
    ctl_events: list[dict[str, Any]] = field(default_factory=list, kw_only=True)
    #: the daemons' ``telemetry`` events (each publisher's count at its close)
    telemetry: list[dict[str, Any]] = field(default_factory=list, kw_only=True)

    @property
    def load(self) -> str:
        return daemons_load(self.emu, self.ctl, self.ctl_events) + self.earlier

    def starved(self) -> str | None:
        """Why this run says nothing about what a test looks at (the guest CPU was taken
        from under the real-time daemons), or None."""
        return rigproc.starved(self.emu, self.ctl, self.ctl_events)


def isolated_rig(tmp: Path, role: str) -> Path:
    """A copy of the rig file whose Zenoh config listens on ``role``'s port and connects
    only to ports nobody listens on: that daemon has no Zenoh peer at all (its session
    opens and retries the endpoints in the background forever)."""
    zsrc = (rigproc.ROOT / "config" / "zenoh-peer.json5").read_text()
    z = zsrc
    for other, port in (
        ("record", 17447),
        ("plant", 17448),
        ("controller", 17449),
        ("tap", 17450),
        ("campaign", 17451),
    ):
        if other != role:
            z = z.replace(
                f'{other}: "tcp/127.0.0.1:{port}"', f'{other}: "tcp/127.0.0.1:{port + 10000}"'
            )
    assert z.count(":274") == 4, "config/zenoh-peer.json5 changed: update isolated_rig"
    zf = tmp / f"zenoh-{role}.json5"
    zf.write_text(z)
    rig = (rigproc.ROOT / "config" / "rig.toml").read_text()
    rig2 = re.sub(r"(?m)^zenoh_config = .*$", f'zenoh_config = "{zf}"', rig)
    assert rig2 != rig
    assert re.search(r"(?m)^enabled = true", rig2), "telemetry off in config/rig.toml"
    rf = tmp / f"rig-{role}.toml"
    rf.write_text(rig2)
    return rf


def daemon_loop(
    tmp: Path,
    scenario: str,
    *ctrl_args: str,
    speed: float,
    duration: float,
    no_peer: bool = False,
    channel: str = "vcan0",
) -> DaemonRun:
    """Emulator (traced), then controller ``--duration``, until the controller stops;
    ``no_peer``: both with their telemetry on, each alone on Zenoh (not even each other)."""
    tmp.mkdir(parents=True, exist_ok=True)
    common = ("--scenario", scenario, "--speed", str(speed))

    def cfg(role: str) -> tuple[str, ...]:
        return ("--config", str(isolated_rig(tmp, role))) if no_peer else ()

    with (
        rigproc.running(
            "emulator", tmp, *common, *cfg("plant"), trace=True, telemetry=no_peer, channel=channel
        ) as emu,
        rigproc.running(
            "controller",
            tmp,
            *common,
            "--duration",
            str(duration),
            *cfg("controller"),
            *ctrl_args,
            telemetry=no_peer,
            channel=channel,
        ) as ctl,
    ):
        rc = ctl.wait(duration / speed + 120)
        assert rc == 0, f"controller exit {rc}:\n{ctl.log_tail()}"
        cs = ctl.summary()
        es = emu.stop()
        return DaemonRun(
            trace=emu.trace(),
            emu=es,
            ctl=cs,
            ctl_log=ctl.log_text(),
            emu_log=emu.log_text(),
            ctl_events=ctl.events("state"),
            telemetry=emu.events("telemetry") + ctl.events("telemetry"),
            speed=speed,
            duration=duration,
        )


def held_to_offline(
    tr: dict[str, Any],
    cs: dict[str, Any],
    scenario: str,
    span: float,
    why: str,
    *,
    heat_tol: float = HEAT_TOL,
) -> tuple[dict[str, Any], dict[str, Any], str]:
    """The loop's metrics over ``span`` s from the controller's scenario origin against
    the offline twin's: not diverged, rise time, ΔT2 deviation and final heat flows
    within the bounds above.  Returns (HIL, offline, the message with the differences)."""
    hil = rigproc.trace_metrics(tr, scenario, span, origin=rigproc.control_origin(cs))
    off = rigproc.offline_metrics(scenario, span)
    diff = {k: math.nan if hil[k] is None else hil[k] - off[k] for k in KEYS}
    msg = f"{scenario}: HIL - offline {diff}; {why}"
    assert not hil["diverged"], msg
    assert abs(diff["dT1_rise_time_s"]) <= RISE_TOL_S, msg
    assert abs(diff["dT2_max_dev_K"]) <= DT2_DEV_TOL_K, msg
    for ch in ("Tf1_final_W", "Tf2_final_W"):
        assert abs(diff[ch]) <= heat_tol * abs(off[ch]), f"{ch}: {msg}"
    return hil, off, msg


def closed_loop_check(
    tr: dict[str, Any],
    es: dict[str, Any],
    cs: dict[str, Any],
    scenario: str,
    duration: float,
    why: str,
) -> str:
    """What a clean closed loop of ``duration`` s must show, from the emulator's trace
    and the two summaries: the controller said SAFE at its stop, the emulator ran to
    there, the plant was RUNNING throughout the controlled window with no interlock, the
    references were reached, and the loop did what the offline twin does
    (:func:`held_to_offline`).  Returns the figures, for printing."""
    assert cs["state"] == "SAFE", why  # said so on the bus at its clean stop
    end = rigproc.control_end(cs, duration)
    assert tr["t"][-1] >= end - rigproc.TRACE_END_SLACK_S, (
        f"emulator stopped too early: trace ends at {tr['t'][-1]:.2f} s, the controller "
        f"stopped at {end:.2f} s (control_start {tr['control_start']:.2f} s); {why}"
    )
    # Running throughout the controlled window (after the controller's clean stop the
    # plant's watchdog may trip before the emulator is stopped: that is outside it).
    window = (tr["t"] >= tr["control_start"]) & (tr["t"] <= end)
    assert np.all(tr["mode"][window] == PlantMode.RUNNING) and es["interlocks"] == 0, why
    hil, off, msg = held_to_offline(tr, cs, scenario, duration, why)
    # They reach their references (and, above, the way the offline model does).
    assert hil["dT1_final_error_K"] < 1.0 and hil["dT2_final_error_K"] < 0.1, msg
    return f"HIL {hil}\n  offline {off}\n  {msg}"
