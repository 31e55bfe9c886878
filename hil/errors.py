"""The project's small error tree, on top of the built-in exceptions, and the exit codes.

Each class says in its docstring when it is raised.  The CLI prints
``error: <message>`` for any :class:`HilError` and exits with its ``exit_code``: one
code per class of error, so that a script can tell a typo in a file from a design
that cannot work and from a run that went wrong (:data:`EXIT_CODES`).
"""

from __future__ import annotations

#: Every exit status of ``hil``, once.
EXIT_OK = 0
#: The environment failed: the bus, Zenoh or the sandbox could not be opened or used.
EXIT_ERROR = 1
#: Bad command line (argparse's own code).
EXIT_USAGE = 2
#: A configuration, scenario, DBC or fault file (or an option's value) is wrong.
EXIT_CONFIG = 3
#: The SMC design is not feasible (eq. 25): refused before anything runs.
EXIT_INFEASIBLE = 4
#: The run ran and failed: diverged, unstable sampled loop, a child died, a safety
#: property violated, samples lost.
EXIT_FAILED = 5
#: The run ran but did not keep real time (skipped cycles, stale-data episodes, watchdog
#: trips beyond the rig file's ``[validity]`` bounds): its figures are INVALID.
EXIT_INVALID = 6
#: Killed by a closed pipe (SIGPIPE), Ctrl-C (SIGINT) or SIGTERM: 128 + the signal.
EXIT_SIGPIPE = 141
EXIT_SIGINT = 130
EXIT_SIGTERM = 143

#: Code -> meaning, for ``hil --help`` and the docs.
EXIT_CODES: dict[int, str] = {
    EXIT_OK: "success",
    EXIT_ERROR: "the bus, Zenoh or the sandbox could not be opened or used",
    EXIT_USAGE: "usage error (bad command line)",
    EXIT_CONFIG: "configuration error (a file or an option's value; the message names it)",
    EXIT_INFEASIBLE: "infeasible SMC design (eq. 25), refused",
    EXIT_FAILED: "run failed: diverged, loop unstable, a process died, unsafe, samples lost",
    EXIT_INVALID: "run INVALID: it did not keep real time, its figures do not count",
    EXIT_SIGINT: "stopped by SIGINT (Ctrl-C)",
    EXIT_SIGPIPE: "stdout closed early (`| head`): the output was cut, nothing else",
    EXIT_SIGTERM: "stopped by SIGTERM",
}


class HilError(Exception):
    """Base of every error this project raises on purpose."""

    exit_code = EXIT_ERROR


class ConfigError(HilError, ValueError):
    """A configuration or scenario file is missing, malformed or out of range.

    Examples: a TOML syntax error, an unknown key (a typo), a negative volume,
    ``cmin >= cmax``, a missing DBC file.  The message names the file and key.
    """

    exit_code = EXIT_CONFIG


class InfeasibleDesign(HilError):
    """The SMC design fails the feasibility conditions (eq. 25) somewhere.

    Examples: ``D11 >= 1``, ``lambda_max(D) >= 1`` (the wide uncertainty range
    of Simulation Set I), ``I - D`` not inverse-positive.
    """

    exit_code = EXIT_INFEASIBLE

    def __init__(
        self, condition: str, value: float, state: tuple[float, ...] | None = None, detail: str = ""
    ) -> None:
        self.condition = condition
        self.value = value
        self.state = state
        where = f" at state dT={tuple(round(s, 3) for s in state)}" if state is not None else ""
        msg = f"SMC design not feasible: {condition} (value {value:.5g}){where}"
        if detail:
            msg += f"; {detail}"
        super().__init__(msg)


class RunFailed(HilError):
    """A run ran to its end and its result is not valid: the closed loop diverged, the
    sampled loop is unstable, a process of the rig died, a safety property was violated.
    The output (metrics, report) was written before it is raised."""

    exit_code = EXIT_FAILED


class FrameError(HilError, ValueError):
    """A CAN frame could not be decoded or failed its end-to-end check.

    Subclasses say which check failed; the message names the frame and signal.
    """


class UnknownFrame(FrameError):
    """The frame's arbitration ID is not in the DBC (or not one we receive)."""


class BadLength(FrameError):
    """The frame's DLC differs from the DBC's length for that ID."""


class BadCrc(FrameError):
    """The E2E CRC over data ID and payload does not match."""


class BadCounter(FrameError):
    """The E2E rolling counter repeated (stale/replayed) or jumped (frames lost)."""


class OutOfRange(FrameError):
    """A decoded or to-be-encoded signal lies outside its DBC min/max, or is not finite."""


class BusError(HilError):
    """The CAN bus could not be opened or used (no such interface, no vcan, ...)."""


class SandboxError(HilError):
    """The User-Mode Linux vcan sandbox could not be started or did not report back."""
