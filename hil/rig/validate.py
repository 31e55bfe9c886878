"""Before a ``hil up`` run starts anything: every file checked, and where the bus is."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

from hil.rig.channel import REAL_SPEED
from hil.rig.options import UpOptions

if TYPE_CHECKING:
    from hil.config.schema import Rig, Scenario

log = logging.getLogger("hil.up")
#: python-can interfaces on which processes of one host see each other's frames (the
#: kernel's, or a daemon's, or the network's loopback).
SHARED_INTERFACES = frozenset({"socketcan", "socketcand", "udp_multicast"})


def validate(opts: UpOptions) -> tuple[Rig, Scenario]:
    """Load and check everything; raise ConfigError/InfeasibleDesign before any start.
    Sets ``opts.faults`` to the run's faults (the scenario's and ``opts.fault``)."""
    from hil.analysis.feasibility import analyze
    from hil.config.dbc import check_scenario, load_codec
    from hil.config.schema import (
        check_setup,
        load_rig,
        load_scenario,
        resolve_scenario,
        zenoh_config_path,
    )
    from hil.errors import ConfigError
    from hil.faults.spec import parse_faults

    rig = load_rig(opts.config)
    sc = load_scenario(opts.scenario)
    codec = load_codec(rig, opts.config)  # the DBC exists, parses, has every frame/signal used
    if rig.security.key_file is not None:  # the privileged frames' key: there, owner-only
        from hil.runtime.secure import read_key

        read_key(rig.security.key_file)
    sc_where = str(resolve_scenario(opts.scenario))
    rig_where = str(opts.config or "config/rig.toml")
    check_setup(rig, sc, rig_where=rig_where, scenario_where=sc_where)
    check_scenario(sc, codec, sc_where, rig, rig_where)
    cli_faults = parse_faults(opts.fault)
    if sc.plant.fmu is not None:  # the plant FMU: there, valid, co-simulation, mapped
        from plant_emulator.fmu.load import check_fmu

        check_fmu(sc.model_copy(update={"faults": [*sc.faults, *cli_faults]}))
    for f in [*sc.faults, *cli_faults]:
        if f.kind == "babble" and isinstance(f.frame, str):
            try:
                codec.frame_id(f.frame)
            except KeyError:
                raise ConfigError(
                    f"fault {f.label()!r}: key 'frame': no frame {f.frame!r} in the DBC"
                ) from None
    opts.faults = [*sc.faults, *cli_faults]
    for f in opts.faults:
        if f.kind == "kill_recorder" and opts.record is None:
            raise ConfigError(
                f"fault {f.label()!r}: there is no recorder to kill (add --record FILE.rrd)"
            )
        if f.kind == "kill_tap" and not opts.tap:
            raise ConfigError(f"fault {f.label()!r}: there is no tap to kill (add --tap)")
    check_controller(opts)
    zc = zenoh_config_path(rig)
    if rig.telemetry.enabled and not zc.exists():
        raise ConfigError(
            f"{opts.config or 'config/rig.toml'}: key 'telemetry.zenoh_config': {zc} not found"
        )
    if opts.speed is not None and (not opts.speed > 0 or opts.speed > 1000):
        raise ConfigError(f"--speed: {opts.speed} outside (0, 1000]")
    if opts.record is not None and opts.record.suffix != ".rrd":
        raise ConfigError(f"--record: {opts.record} should end in .rrd")
    res = analyze(sc)
    if not res.feasible and not opts.force:
        raise res.refusal(detail="no positive gains satisfy eq. 22 (--force runs it anyway)")
    return rig, sc


def check_controller(opts: UpOptions) -> None:
    """``--controller`` / ``--controller-cmd``: one of them, a program that exists, a
    kill fault only of a controller that is there; a controller that is not the
    built-in one is judged on the wire, so the tap runs (``opts.tap`` set)."""
    from hil.errors import ConfigError
    from hil.rig.commands import controller_cmd_argv
    from hil.rig.options import CONTROLLER_KINDS

    if opts.controller not in CONTROLLER_KINDS:
        raise ConfigError(
            f"--controller {opts.controller!r}: one of {', '.join(CONTROLLER_KINDS)} "
            "(or --controller-cmd CMD)"
        )
    if opts.controller_cmd is not None:
        if opts.controller != "builtin":
            raise ConfigError(
                f"--controller-cmd {opts.controller_cmd!r} with --controller "
                f"{opts.controller}: give one of them"
            )
        controller_cmd_argv(opts.controller_cmd)
    kind = opts.controller_kind
    for f in opts.faults:
        if f.kind == "kill_controller" and kind == "none":
            raise ConfigError(
                f"fault {f.label()!r}: --controller none: hil up starts no controller to kill"
            )
    if kind != "builtin" and not opts.tap:
        log.info("--controller %s: the tap runs too (the controller is judged on the wire)", kind)
        opts.tap = True


@dataclass(frozen=True)
class BusPlan:
    """Where a ``hil up`` run's bus is: ``mode`` ``native`` (here) or ``sandbox``, the
    interface and channel python-can will open, and the run's speed."""

    mode: str
    interface: str
    channel: str
    speed: float


def bus_mode(opts: UpOptions, rig: Rig) -> BusPlan:
    """Where the rig runs and at what speed, checked before anything starts.

    The interface and channel are python-can's (``--channel``, the rig file's
    ``[bus]``, then can.conf and the environment).  A vcan channel runs natively where
    it is or can be made, else in the sandbox, at 10x by default.  A real bus (a
    SocketCAN device such as ``can0``, or another python-can backend) is used as it
    is: nothing is created, the default speed is 1x, and its bitrate must carry the
    DBC's frames at that speed (:func:`hil.rig.channel.check_load`).
    """
    from hil.config.dbc import load_codec
    from hil.errors import BusError, ConfigError, SandboxError
    from hil.rig import channel as ch
    from hil.rig import uml, vcan
    from hil.rig.options import NATIVE_SPEED, SANDBOX_SPEED
    from hil.runtime.canconfig import resolve_config
    from hil.runtime.host import in_guest

    cfg = resolve_config(channel=opts.channel, options=rig.bus.options())
    channel = str(cfg.channel)
    interface = cfg.interface

    def plan(mode: str, *, real: bool, bitrate: int | None = None) -> BusPlan:
        sandboxed = mode == "sandbox" or in_guest()
        speed = opts.speed or (SANDBOX_SPEED if sandboxed else REAL_SPEED if real else NATIVE_SPEED)
        if real:
            rate = bitrate or cfg.kwargs.get("bitrate")
            if rate is None:
                log.warning(
                    "%s: no bitrate known (set bus.bitrate): the bus load is not checked",
                    channel,
                )
            else:
                warning = ch.check_load(
                    load_codec(rig, opts.config), int(rate), speed, where=channel
                )
                if warning:
                    log.warning("%s", warning)
        return BusPlan(mode, interface, channel, speed)

    if interface != "socketcan":
        if interface == "virtual":
            raise ConfigError(
                "bus interface 'virtual' is python-can's in-process bus: the rig's "
                "processes cannot meet on it (use socketcan, or udp_multicast)"
            )
        if opts.bus == "sandbox":
            raise ConfigError(f"--bus sandbox: the sandbox has vcan, not interface {interface!r}")
        if interface not in SHARED_INTERFACES:
            log.warning(
                "the emulator and the controller each open %s %s: they see each other's "
                "frames only where its driver gives one process's frames to the others",
                interface,
                channel,
            )
        return plan("native", real=True)
    link = ch.read_link(channel)
    if link.exists and not link.can:
        raise BusError(f"{channel} is not a CAN interface (its type is not ARPHRD_CAN)")
    if link.exists and not link.virtual:
        if opts.bus == "sandbox":
            raise ConfigError(f"--bus sandbox: the sandbox has vcan, not the real {channel}")
        if not link.up:
            raise BusError(
                f"{channel} is down: bring it up with its bitrate, e.g. `ip link set "
                f"{channel} up type can bitrate 500000` (root)"
            )
        if cfg.kwargs.get("fd") and not link.fd:
            log.warning("fd = true but %s is not in CAN FD mode: its frames stay classic", channel)
        given = cfg.kwargs.get("bitrate")
        if given and link.bitrate and int(given) != link.bitrate:
            log.warning(
                "%s runs at %d bit/s, not the configured %s (python-can does not set a "
                "SocketCAN bitrate: `ip link` does): %d is checked",
                channel,
                link.bitrate,
                given,
                link.bitrate,
            )
        return plan("native", real=True, bitrate=link.bitrate)
    if not link.exists and not ch.looks_virtual(channel):
        raise BusError(
            f"no CAN interface {channel} on this host: hil up creates vcan channels only; "
            f"connect the adapter and bring it up (`ip link set {channel} up type can "
            "bitrate 500000`), or use a vcan channel"
        )
    if opts.bus != "auto":
        return plan(opts.bus, real=False)
    if link.exists:
        return plan("native", real=False)
    if vcan.kernel_has_vcan():
        try:
            vcan.ensure_vcan(channel)
            return plan("native", real=False)
        except BusError as exc:
            log.info("cannot create %s natively (%s): using the sandbox", channel, exc)
    try:
        uml.find_uml()
    except SandboxError as exc:
        raise SandboxError(
            f"no {channel} on this kernel and no way to make one, and the vcan "
            f"sandbox is not available: {exc}"
        ) from None
    return plan("sandbox", real=False)
