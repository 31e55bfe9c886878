"""The rig file's ``[security]``: who may send the privileged frames, and how.

Privileged frames (``SetPoints``, ``PlantCommand``) are taken by the daemons only

- with a valid authenticator (``key_file`` set: the AES-128 key shared with the
  operator, :mod:`hil.protocol.secoc`), or
- without one when ``allow_unauthenticated`` is true: a lab bench, where every process
  that can reach the bus is trusted;

and are refused (rejected and counted) otherwise.  Setting both is an error: a rig
either authenticates or it does not.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, model_validator


class SecuritySection(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=False)

    # the AES-128 key (16 raw bytes or 32 hex digits), readable only by its owner
    key_file: str | None = None
    # a lab bench: privileged frames taken without an authenticator
    allow_unauthenticated: bool = False
    # wall s: how far a freshness value may be from the receiver's clock
    freshness_window_s: Annotated[float, Field(gt=0, le=30, allow_inf_nan=False)] = 2.0
    # wall s: how long after its payload frame an authenticator frame may arrive
    authenticator_wait_s: Annotated[float, Field(gt=0, le=10, allow_inf_nan=False)] = 0.25
    # sim s: a set-point override lapses this long after its last SetPoints frame
    setpoint_lifetime_s: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 60.0

    @model_validator(mode="after")
    def _one_mode(self) -> SecuritySection:
        if self.key_file is not None and self.allow_unauthenticated:
            raise ValueError(
                "key_file and allow_unauthenticated exclude each other: with a key every "
                "privileged frame must be authenticated"
            )
        if self.key_file is not None and not self.key_file.strip():
            raise ValueError("key_file is empty: give the key file's path or leave it out")
        return self

    @property
    def mode(self) -> str:
        """``authenticated``, ``unauthenticated`` (a lab bench) or ``off``."""
        if self.key_file is not None:
            return "authenticated"
        return "unauthenticated" if self.allow_unauthenticated else "off"
