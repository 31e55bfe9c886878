"""What a ``hil up`` run is asked to do: the options, typed, independent of argparse."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

#: The controllers ``hil up`` can start (``--controller``; ``--controller-cmd``: any).
CONTROLLER_KINDS = ("builtin", "embedded", "none")
#: Default speed-ups: the sandbox's guest has a single emulated CPU.
SANDBOX_SPEED = 2.0
NATIVE_SPEED = 10.0


@dataclass
class UpOptions:
    """``hil up``'s options (the same names as its command-line options)."""

    scenario: str = "paper-set2"
    config: Path | None = None
    speed: float | None = None
    duration: float | None = None
    record: Path | None = None
    live: bool = False
    footer: bool | None = None
    tap: bool = False
    bus: str = "auto"
    recorder: str = "auto"
    recorder_outside: bool = False
    channel: str | None = None
    force: bool = False
    run_dir: Path | None = None
    json: bool = False
    no_review: bool = False
    fault: list[str] = field(default_factory=list)
    #: Who controls the plant: ``builtin`` (``hil controller``), ``embedded`` (the C
    #: reference controller), ``none`` (a node started by hand, an ECU), or with
    #: ``controller_cmd`` the user's own program.
    controller: str = "builtin"
    controller_cmd: str | None = None
    #: The command line that started this run (to start the same run in the sandbox).
    argv: list[str] = field(default_factory=list)
    #: Every fault of the run (the scenario's and ``fault``), parsed: set on validation.
    faults: list[Any] = field(default_factory=list)

    @property
    def controller_kind(self) -> str:
        """``builtin``, ``embedded``, ``none`` or ``cmd`` (``controller_cmd`` given)."""
        return "cmd" if self.controller_cmd is not None else self.controller

    @classmethod
    def from_namespace(cls, args: argparse.Namespace, argv: list[str]) -> UpOptions:
        names = {f.name for f in fields(cls)} - {"argv", "faults"}
        return cls(**{n: getattr(args, n) for n in names if hasattr(args, n)}, argv=argv)
