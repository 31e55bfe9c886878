"""Zenoh sessions for the rig's roles: the config file, its role table, and moving it.

A config file (JSON5, default ``config/zenoh-peer.json5``) may carry a role table,
``metadata.kiln_hil.roles``: one endpoint per role.  Each role listens on its own and
connects to all the others, so the processes of a rig find each other without
scouting; a ``tool`` (any other process) listens on an ephemeral loopback port.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import zenoh

from hil.config.schema import ZENOH_CONFIG_ENV
from hil.errors import ConfigError, HilError
from hil.resources import CONFIG_DIR

DEFAULT_ZENOH_CONFIG = CONFIG_DIR / "zenoh-peer.json5"

#: Role names of ``open_session`` (values of the config's role table) and aliases.
ROLES = ("record", "plant", "controller", "tap", "campaign")
ROLE_ALIASES = {"recorder": "record", "emulator": "plant", "bus": "tap", "up": "campaign"}
#: A role without a fixed port: listens on an ephemeral loopback port.
TOOL_ROLE = "tool"
_ROLE_TABLE_KEY = "metadata"
_ROLE_TABLE_PATH = ("kiln_hil", "roles")
_EPHEMERAL_LISTEN = "tcp/127.0.0.1:0"


def _canonical_role(role: str) -> str:
    role = ROLE_ALIASES.get(role, role)
    if role not in (*ROLES, TOOL_ROLE):
        known = ", ".join((*ROLES, TOOL_ROLE, *ROLE_ALIASES))
        raise ConfigError(f"unknown telemetry role {role!r} (known: {known})")
    return role


def default_config_path() -> Path:
    """The config file of a process given none: ``$KILN_HIL_ZENOH_CONFIG``, else
    :data:`DEFAULT_ZENOH_CONFIG`."""
    override = os.environ.get(ZENOH_CONFIG_ENV)
    return Path(override) if override else DEFAULT_ZENOH_CONFIG


def _read_config(config_path: Path | None) -> tuple[Path, zenoh.Config]:
    path = Path(config_path) if config_path is not None else default_config_path()
    if not path.is_file():
        raise ConfigError(f"{path}: Zenoh config file not found")
    try:
        return path, zenoh.Config.from_file(str(path))
    except (zenoh.ZError, ValueError) as exc:
        raise ConfigError(f"{path}: invalid Zenoh config: {exc}") from exc


def _role_table(path: Path, cfg: zenoh.Config) -> dict[str, str]:
    """The file's ``metadata.kiln_hil.roles`` ({} when it has none), checked."""
    table: Any = json.loads(cfg.get_json(_ROLE_TABLE_KEY)) or {}
    for part in _ROLE_TABLE_PATH:
        table = table.get(part, {}) if isinstance(table, dict) else {}
    if not isinstance(table, dict) or not all(isinstance(v, str) for v in table.values()):
        raise ConfigError(f"{path}: metadata.kiln_hil.roles must map role names to endpoints")
    return table


def load_config(config_path: Path | None, *, role: str) -> zenoh.Config:
    """The Zenoh config of ``config_path`` (default :func:`default_config_path`) for ``role``.

    Applies the file's role table (``metadata.kiln_hil.roles``): the role listens on
    its endpoint and connects to all the others.  Multicast scouting left unset in
    the file is switched off; peers never keep Zenoh's ``tcp/[::]:0`` default.
    """
    role = _canonical_role(role)
    path, cfg = _read_config(config_path)

    def get(key: str) -> Any:
        return json.loads(cfg.get_json(key))

    if get("scouting/multicast/enabled") is None:
        cfg.insert_json5("scouting/multicast/enabled", "false")
    table = _role_table(path, cfg)
    mode = get("mode") or "peer"
    if table:
        own = table.get(role)
        if role != TOOL_ROLE and own is None:
            raise ConfigError(f"{path}: metadata.kiln_hil.roles has no endpoint for role {role!r}")
        extra = get("connect/endpoints")
        extra = extra if isinstance(extra, list) else []
        others = [ep for name, ep in table.items() if name != role]
        cfg.insert_json5("listen/endpoints", json.dumps([own or _EPHEMERAL_LISTEN]))
        cfg.insert_json5("connect/endpoints", json.dumps(sorted(set(others + extra))))
    elif mode == "peer" and isinstance(get("listen/endpoints"), dict):
        cfg.insert_json5("listen/endpoints", json.dumps([_EPHEMERAL_LISTEN]))
    return cfg


def relocated_config(
    config_path: Path | None, *, hosts: dict[str, str], default_host: str
) -> zenoh.Config:
    """The Zenoh config of ``config_path`` with its roles moved: each role's endpoint on
    ``hosts[role]`` (``default_host`` for the others), same port.  ConfigError when the
    file has no role table to move (a router's) or an endpoint is not PROTO/HOST:PORT.

    For a rig split over two kernels (``hil up``'s recorder on the host, the daemons in
    the sandbox, joined by :mod:`hil.rig.hostlink`): the same file serves both sides, since
    a role listens on its own endpoint and connects to the others'.
    """
    path, cfg = _read_config(config_path)
    table = _role_table(path, cfg)
    if not table:
        raise ConfigError(f"{path}: no metadata.kiln_hil.roles to move to the host link")
    moved = {}
    for name, endpoint in table.items():
        proto, sep, addr = endpoint.partition("/")
        host, colon, port = addr.rpartition(":")
        if not (sep and colon and host and port.isdigit()):
            raise ConfigError(
                f"{path}: metadata.kiln_hil.roles.{name}: {endpoint!r} is not PROTO/HOST:PORT"
            )
        moved[name] = f"{proto}/{hosts.get(name, default_host)}:{port}"
    meta = json.loads(cfg.get_json(_ROLE_TABLE_KEY))  # a dict: it holds the table
    meta[_ROLE_TABLE_PATH[0]][_ROLE_TABLE_PATH[1]] = moved
    cfg.insert_json5(_ROLE_TABLE_KEY, json.dumps(meta))
    return cfg


def write_relocated_config(
    config_path: Path | None, out: Path, *, hosts: dict[str, str], default_host: str
) -> Path:
    """:func:`relocated_config` written to ``out`` (JSON, which Zenoh reads as JSON5)."""
    out.write_text(str(relocated_config(config_path, hosts=hosts, default_host=default_host)))
    return out


def open_session(config_path: Path | None, *, role: str) -> zenoh.Session:
    """Open a Zenoh session for ``role`` from a JSON5 file (see :func:`load_config`)."""
    cfg = load_config(config_path, role=role)
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        where = config_path or default_config_path()
        from hil.runtime.ports import explain_in_use

        held = explain_in_use(str(exc))
        if held is not None:
            raise HilError(
                f"cannot open Zenoh session (role {role}, config {where}): {held}"
            ) from exc
        raise HilError(
            f"cannot open Zenoh session (role {role}, config {where}): {exc}; "
            "is another process of this role running, or the router down?"
        ) from exc
