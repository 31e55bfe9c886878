"""The operator node's frames: ``NAME=VALUE`` assignments checked against the DBC.

``hil send`` builds what it puts on the bus here.  A message is named as the DBC
names it (``SetPoints``, ``PlantCommand``) or by a shortcut (:data:`SHORTCUTS`:
``ResetInterlock``, ``ResetWatchdog``, ``FollowScenario``); its signals are given as
``NAME=VALUE``, a value as a number in the signal's physical unit or, for a signal
with a value table, as one of the table's names.  Every check names the message, the
signal and what is allowed, and raises :class:`~hil.errors.ConfigError` (bad input
from the command line, like a bad key in a file):

- a message not in the DBC, or not one the ``OPERATOR`` node sends (unless forced);
- a signal the message does not have, or one of its E2E signals (the CRC and the
  counter are filled in by the encoder);
- a value that is not a number, outside the signal's ``[min, max]``, or not in its
  value table;
- a payload signal left out that has no default.

A signal left out takes the operator's default (:data:`DEFAULTS`: sending
set-points means overriding the scenario, ``Override=override``).  While
``Override`` is ``follow_scenario`` the controller ignores the references, so one
left out is sent as the DBC's start value (``GenSigStartValue``) or, without one,
as the value in its range nearest to 0.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from hil.errors import ConfigError, FrameError
from hil.protocol.codec import Codec, FrameInfo, SignalInfo, counter_name, crc_name
from hil.protocol.secoc import read_secoc

#: The DBC node whose messages ``hil send`` sends without ``--force``.
OPERATOR = "OPERATOR"

#: Shortcut -> (message, its signals).
SHORTCUTS: dict[str, tuple[str, dict[str, str]]] = {
    "ResetInterlock": ("PlantCommand", {"Command": "reset_interlock"}),
    "ResetWatchdog": ("PlantCommand", {"Command": "reset_watchdog"}),
    "FollowScenario": ("SetPoints", {"Override": "follow_scenario"}),
}

#: Message -> signal -> the value sent when the signal is left out.
DEFAULTS: dict[str, dict[str, str]] = {"SetPoints": {"Override": "override"}}

#: Message -> (signal, value, signals the receiver then ignores): those may be left out.
IGNORED_WHEN: dict[str, tuple[str, int, tuple[str, ...]]] = {
    "SetPoints": ("Override", 0, ("dT1_ref", "dT2_ref")),
}

Value = int | float


@dataclass(frozen=True)
class OperatorFrame:
    """What to send: the message, its payload signals (physical values) and its cycle."""

    frame: FrameInfo
    signals: dict[str, Value]

    @property
    def name(self) -> str:
        return self.frame.name

    def describe(self) -> str:
        """``Override=override dT1_ref=600 dT2_ref=700``: the values, table names shown."""
        by_name = {s.name: s for s in self.frame.signals}
        parts = []
        for k, v in self.signals.items():
            label = by_name[k].choices.get(int(v)) if by_name[k].choices else None
            parts.append(f"{k}={label if label is not None else _num(v)}")
        return " ".join(parts)


def _num(v: Value) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def parse_assignments(message: str, items: Iterable[str]) -> dict[str, str]:
    """``["dT1_ref=600", ...]`` -> ``{"dT1_ref": "600"}``; a malformed item or a signal
    given twice is a ConfigError."""
    out: dict[str, str] = {}
    for item in items:
        name, sep, value = item.partition("=")
        name, value = name.strip(), value.strip()
        if not sep or not name or not value:
            raise ConfigError(f"{message}: {item!r}: give a signal as NAME=VALUE")
        if name in out:
            raise ConfigError(f"{message}: signal {name} given twice")
        out[name] = value
    return out


def operator_messages(codec: Codec) -> list[FrameInfo]:
    """The DBC's messages the OPERATOR node sends (not the authenticator frames, which
    ``hil send --key`` fills in)."""
    auth = authenticators(codec)
    return [f for f in codec.frames if OPERATOR in f.senders and f.name not in auth]


def authenticators(codec: Codec) -> dict[str, str]:
    """Authenticator frame -> the privileged frame it authenticates (the DBC's SecOC)."""
    pdus = read_secoc(codec.database, str(codec.dbc_path))
    return {p.auth: p.payload for p in pdus.values()}


def privileged(codec: Codec) -> frozenset[str]:
    """The frames that carry an authenticator frame (SetPoints, PlantCommand)."""
    return frozenset(authenticators(codec).values())


def build(
    codec: Codec, message: str, assignments: Mapping[str, str], *, force: bool = False
) -> OperatorFrame:
    """The checked frame for ``message`` (a DBC name or a shortcut) and ``assignments``."""
    given: dict[str, str] = {}
    if message in SHORTCUTS:
        message, fixed = SHORTCUTS[message]
        given.update(fixed)
    names = {f.name: f for f in codec.frames}
    frame = names.get(message)
    if frame is None:
        ops = ", ".join([f.name for f in operator_messages(codec)] + list(SHORTCUTS))
        raise ConfigError(f"no message {message!r} in {codec.dbc_path}; the operator's: {ops}")
    auth = authenticators(codec)
    if message in auth and not force:
        raise ConfigError(
            f"{message} is the authenticator of {auth[message]}: hil send fills it in "
            f"(--key FILE); --force to send one by hand"
        )
    if OPERATOR not in frame.senders and not force:
        raise ConfigError(
            f"{message} is sent by {', '.join(frame.senders) or 'no node'}, not by "
            f"{OPERATOR} (the DBC's operator node): --force to send it anyway"
        )
    for k in assignments:
        if k in given and assignments[k] != given[k]:
            raise ConfigError(f"{message}.{k}: set to {given[k]} by the shortcut")
    given.update(assignments)
    e2e = (crc_name(message), counter_name(message))
    payload = {s.name: s for s in frame.signals if s.name not in e2e}
    for k in given:
        if k in e2e:
            raise ConfigError(f"{message}.{k}: an E2E signal, filled in by the encoder")
        if k not in payload:
            raise ConfigError(
                f"{message}: no signal {k!r}; its signals: {', '.join(payload) or 'none'}"
            )
    values = {k: parse_value(message, payload[k], v) for k, v in given.items()}
    for k, v in DEFAULTS.get(message, {}).items():
        if k in payload and k not in values:
            values[k] = parse_value(message, payload[k], v)
    missing = [k for k in payload if k not in values]
    rule = IGNORED_WHEN.get(message)
    if missing and rule is not None and values.get(rule[0]) == rule[1]:
        for k in [m for m in missing if m in rule[2]]:
            values[k] = _filler(payload[k], codec, message)
        missing = [k for k in payload if k not in values]
    if missing:
        raise ConfigError(
            f"{message}: missing signal(s) "
            + ", ".join(f"{k} {allowed(payload[k])}" for k in missing)
            + ": give each as NAME=VALUE"
        )
    ordered = {k: values[k] for k in payload}
    try:  # the encoder's own checks, with the DBC's rounding: the same verdict as a receiver
        codec.encoder(message).pack(ordered, counter=0)
    except FrameError as exc:
        raise ConfigError(str(exc)) from None
    return OperatorFrame(frame, ordered)


def parse_value(message: str, sig: SignalInfo, text: str) -> Value:
    """One value: a value-table name, or a number within ``[min, max]`` (and, for a
    signal with a value table, one of its entries)."""
    where = f"{message}.{sig.name}"
    if sig.choices:
        by_label = {label: raw for raw, label in sig.choices.items()}
        if text in by_label:
            return by_label[text]
    try:
        v: Value = int(text)
    except ValueError:
        try:
            v = float(text)
        except ValueError:
            if sig.choices:
                raise ConfigError(
                    f"{where}: {text!r} is not in its value table {_table(sig)}"
                ) from None
            raise ConfigError(f"{where}: {text!r} is not a number: {allowed(sig)}") from None
    if not math.isfinite(v):
        raise ConfigError(f"{where}: {text} is not finite: {allowed(sig)}")
    if sig.choices and (v != int(v) or int(v) not in sig.choices):
        raise ConfigError(f"{where}: {text} is not in its value table {_table(sig)}")
    lo, hi = sig.minimum, sig.maximum
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ConfigError(f"{where}: {text} outside {allowed(sig)}")
    return v


def _range(sig: SignalInfo) -> str:
    unit = f" {sig.unit}" if sig.unit else ""
    lo = "-inf" if sig.minimum is None else _num(sig.minimum)
    hi = "inf" if sig.maximum is None else _num(sig.maximum)
    return f"[{lo}, {hi}]{unit}"


def _table(sig: SignalInfo) -> str:
    return "(" + ", ".join(f"{label}={raw}" for raw, label in sorted(sig.choices.items())) + ")"


def allowed(sig: SignalInfo) -> str:
    return _table(sig) if sig.choices else _range(sig)


def _filler(sig: SignalInfo, codec: Codec, message: str) -> Value:
    """A value for a signal the receiver ignores: the DBC's start value, else the value
    in range nearest to 0."""
    dbc_sig = codec.database.get_message_by_name(message).get_signal_by_name(sig.name)
    start = getattr(dbc_sig, "initial", None)
    lo = -math.inf if sig.minimum is None else sig.minimum
    hi = math.inf if sig.maximum is None else sig.maximum
    if isinstance(start, int | float) and lo <= start <= hi:
        return start
    return min(max(0, lo), hi)
