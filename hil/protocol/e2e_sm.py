"""The E2E receive side: the Profile 1 check, an arrival-time check and the E2E state machine.

Pure (no I/O, no clock: arrival times are passed in).  This docstring is the whole
specification; a port to another language implements exactly what follows.

1. The Profile 1 receiver check (AUTOSAR ``E2E_P01Check``), once per received frame
-------------------------------------------------------------------------------------

Configuration, per frame ID (:class:`P01Config`):

- ``max_delta_counter_init`` (MaxDeltaCounterInit, 1..14): the largest counter jump
  accepted after an accepted frame (1: only the next counter; 2: one frame may be
  lost).  The DBC's ``E2E_MaxDeltaCounterInit`` of the frame.
- ``max_no_new_or_repeated_data`` (MaxNoNewOrRepeatedData, 0..14): how many calls
  without new data (NONEWDATA, REPEATED) are tolerated before the next good counter;
  beyond it that frame is SYNC, not OK.
- ``sync_counter_init`` (SyncCounterInit, 1..14; AUTOSAR allows 0): after a counter
  jump beyond the allowed delta, or after too many repeats, this many further
  in-sequence frames are SYNC before a frame is OK again.  With 0, AUTOSAR keeps the
  old reference after a jump, and a receiver that never sees NONEWDATA (below) would
  then refuse a stream that lost more than MaxDeltaCounterInit frames for ever.

State: ``last`` (LastValidCounter; None = WaitForFirstData), ``max_delta``
(MaxDeltaCounter), ``nnr`` (NoNewOrRepeatedDataCounter, 0..14), ``sync``
(SyncCounter), ``lost`` (LostData).  Initially ``last = None``, ``max_delta =
max_delta_counter_init``, ``nnr = sync = lost = 0``.

``check(counter)`` with ``counter`` the received 4-bit value, or no new data:

- no new data: ``nnr = min(nnr + 1, 14)``; widen; status NONEWDATA;
- CRC wrong: widen; status WRONGCRC (nothing else changes);
- counter 15 (never sent): widen; status BADCOUNTER (AUTOSAR's input error);
- ``last`` is None: ``last = counter``, ``max_delta = init``; status INITIAL;
- otherwise ``delta = (counter - last) mod 15``:

  - ``delta == 0``: ``nnr = min(nnr + 1, 14)``; widen; status REPEATED;
  - ``delta > max_delta``: ``nnr = 0``, ``sync = sync_counter_init``, ``last =
    counter``, ``max_delta = init``; status WRONGSEQUENCE (resynchronised on it);
  - ``1 <= delta <= max_delta``: ``max_delta = init``, ``last = counter``, ``lost =
    delta - 1``; then if ``nnr > max_no_new_or_repeated_data``: ``sync =
    sync_counter_init``, status SYNC; elif ``sync > 0``: ``sync -= 1``, status SYNC;
    else status OK (``delta == 1``) or OKSOMELOST; in every case ``nnr = 0``.

"Widen" is ``max_delta = min(max_delta + 1, 14)``: every call that accepts nothing
allows one more counter step next time, so a stream that stalls or is disturbed and
resumes is not rejected twice.  (AUTOSAR increments at the start of every call, so
its effective jump after an accepted frame is init + 1; here MaxDeltaCounterInit
means exactly the jump accepted after an accepted frame.)

2. The arrival-time check (not AUTOSAR; it is what a 4-bit counter cannot do)
-----------------------------------------------------------------------------

A cyclic frame is sent once per sender period ``P`` (wall seconds: the period in
simulated seconds divided by the speed-up).  With ``min_gap_s = min_gap_cycles * P``
(``min_gap_cycles`` 0..1; 0 turns the check off): a frame with a correct CRC and
counter 0..14 that arrives ``0 <= t - t_last < min_gap_s`` after ``t_last`` is EARLY
and goes no further: the Profile 1 state is untouched, ``t_last`` too.  ``t_last``
(initially none) is the arrival time of the last frame whose status was INITIAL, OK,
OKSOMELOST or SYNC: in sequence with the reference, so that a frame the counter check
rejects (a replay that came later than the gap) does not make the next genuine frame
EARLY.  A frame without an arrival time
(``t <= 0``) is not checked; one arriving before ``t_last`` (a wall-clock step
backwards) is not checked and sets ``t_last = t`` whatever its status.

3. Profile status for the state machine (AUTOSAR ``E2E_P01MapStatusToSM``, R4.2 rules)
--------------------------------------------------------------------------------------

OK, OKSOMELOST -> OK; WRONGCRC, BADCOUNTER -> ERROR; REPEATED -> REPEATED;
WRONGSEQUENCE, SYNC, INITIAL -> WRONGSEQUENCE; NONEWDATA -> NONEWDATA.  An EARLY
frame is not the sender's next frame at all: it is counted and dropped, and never
enters the state machine (else a replay stream that is dropped frame by frame would
hold half the window, and the state machine could never leave INVALID).
(AUTOSAR's R4.2 mapping has SYNC -> OK; here SYNC is not good data yet: that is
what SyncCounterInit is for.)

4. The E2E state machine (AUTOSAR ``E2E_SMCheck``), once per check
------------------------------------------------------------------

Configuration (:class:`SMConfig`): ``window_size`` (WindowSize, >= 1); per state a
minimum of OK and a maximum of ERROR statuses in the window:
``min_ok_state_init``/``max_error_state_init``,
``min_ok_state_valid``/``max_error_state_valid``,
``min_ok_state_invalid``/``max_error_state_invalid`` (each min OK 1..window_size,
each max ERROR 0..window_size - 1).

State: the window (the last ``window_size`` profile statuses), ``ok`` and
``error`` (how many of them are OK and ERROR), and the state: DEINIT (before
initialisation; a receiver that is not configured says NOT_AVAILABLE to its user),
NODATA (initial: nothing received yet), INIT, VALID, INVALID.

- NODATA: a status other than ERROR and NONEWDATA -> INIT (that status is not put in
  the window, as in AUTOSAR); otherwise stay.
- INIT: add the status; ``error <= max_error_state_init and ok >=
  min_ok_state_init`` -> VALID; else ``error > max_error_state_init`` -> INVALID;
  else stay.
- VALID: add; stay while ``error <= max_error_state_valid and ok >=
  min_ok_state_valid``, else -> INVALID.
- INVALID: add; ``error <= max_error_state_invalid and ok >=
  min_ok_state_invalid`` -> VALID; else stay.

"Add" puts the status in the window, dropping the oldest once it holds
``window_size``.  Reset: window empty, NODATA, the Profile 1 state initial.

5. Whether a frame's data is used
---------------------------------

A frame's data may be used if and only if its profile status is OK and the state,
after this frame's status was added, is VALID.  Anything else is rejected and
counted; the receiver keeps the last used data, whose age its user watches (the
controller's stale timeout, the plant's watchdog).  The frames of the start-up
(INITIAL, and OK while INIT) are "unconfirmed": not used, and not faults.

The rig's receivers check on arrival: they call the check once per received frame and
never with "no new data" (a missing frame is the daemons' age limits' business, which
are stricter), so NONEWDATA does not occur there; a receiver that calls the check once
per cycle passes NONEWDATA as specified above.

What this gives against replays (the old frame of age ``k`` cycles sent right behind
the genuine one): such a replay is EARLY, at every ``k``, and the genuine stream is
used throughout.  A replay that is not EARLY (no arrival times, a replay that keeps
the cycle's timing, a sender paused between the two sends): ``k mod 15`` in 3..12 is
WRONGSEQUENCE and the frames after it are SYNC or WRONGSEQUENCE until the replay
stops (never used: the state goes INVALID); ``k mod 15 == 0`` is REPEATED, ``k mod
15`` in {1, 2} WRONGSEQUENCE, likewise; but ``k mod 15`` in {13, 14} puts the
replayed counter one or two steps ahead of the genuine one: that first replayed frame
is OK and used, after which REPEATED and SYNC reject everything (at most one stale
frame per onset).  That last case is what no check of a 4-bit counter can tell from
a genuine frame; only its arrival time, or an authenticator with a freshness value,
can.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from enum import Enum

from hil.protocol.e2e import COUNTER_MAX, COUNTER_MODULUS, CounterCheck, Verdict

__all__ = [
    "E2EReceiver",
    "P01Check",
    "P01Config",
    "P01Status",
    "ProfileStatus",
    "SMConfig",
    "SMState",
    "StateMachine",
    "profile_status",
]


class P01Status(Enum):
    """What the Profile 1 check (and the arrival-time check) says of one call."""

    OK = "ok"
    OKSOMELOST = "ok_some_lost"
    NONEWDATA = "no_new_data"
    WRONGCRC = "wrong_crc"
    BADCOUNTER = "invalid"  # counter 15 (AUTOSAR: an input error)
    INITIAL = "initial"
    REPEATED = "repeated"
    WRONGSEQUENCE = "wrong_sequence"
    SYNC = "sync"
    EARLY = "early"  # the arrival-time check; not AUTOSAR


class ProfileStatus(Enum):
    """AUTOSAR's E2E_PCheckStatusType: what the state machine counts."""

    OK = "ok"
    REPEATED = "repeated"
    WRONGSEQUENCE = "wrong_sequence"
    NONEWDATA = "no_new_data"
    ERROR = "error"


_TO_PROFILE = {
    P01Status.OK: ProfileStatus.OK,
    P01Status.OKSOMELOST: ProfileStatus.OK,
    P01Status.WRONGCRC: ProfileStatus.ERROR,
    P01Status.BADCOUNTER: ProfileStatus.ERROR,
    P01Status.REPEATED: ProfileStatus.REPEATED,
    P01Status.EARLY: ProfileStatus.REPEATED,  # not used: EARLY never reaches the machine
    P01Status.WRONGSEQUENCE: ProfileStatus.WRONGSEQUENCE,
    P01Status.SYNC: ProfileStatus.WRONGSEQUENCE,
    P01Status.INITIAL: ProfileStatus.WRONGSEQUENCE,
    P01Status.NONEWDATA: ProfileStatus.NONEWDATA,
}


def profile_status(status: P01Status) -> ProfileStatus:
    """The state machine's view of a Profile 1 status (section 3 of the module doc)."""
    return _TO_PROFILE[status]


class SMState(Enum):
    """The E2E state machine's states (AUTOSAR's E2E_SMStateType)."""

    DEINIT = "deinit"
    NODATA = "nodata"
    INIT = "init"
    VALID = "valid"
    INVALID = "invalid"


def _in(name: str, value: int, lo: int, hi: int) -> None:
    if not lo <= value <= hi:
        raise ValueError(f"{name} = {value} outside {lo}..{hi}")


@dataclass(frozen=True, slots=True)
class P01Config:
    """The Profile 1 receiver's parameters (section 1)."""

    max_delta_counter_init: int = 2
    max_no_new_or_repeated_data: int = 0
    sync_counter_init: int = 2

    def __post_init__(self) -> None:
        _in("max_delta_counter_init", self.max_delta_counter_init, 1, COUNTER_MAX)
        _in("max_no_new_or_repeated_data", self.max_no_new_or_repeated_data, 0, COUNTER_MAX)
        _in("sync_counter_init", self.sync_counter_init, 1, COUNTER_MAX)


@dataclass(frozen=True, slots=True)
class SMConfig:
    """The state machine's window and thresholds (section 4)."""

    window_size: int = 6
    min_ok_state_init: int = 2
    max_error_state_init: int = 1
    min_ok_state_valid: int = 2
    max_error_state_valid: int = 2
    min_ok_state_invalid: int = 4
    max_error_state_invalid: int = 1

    def __post_init__(self) -> None:
        w = self.window_size
        _in("window_size", w, 1, 64)
        for state in ("init", "valid", "invalid"):
            _in(f"min_ok_state_{state}", getattr(self, f"min_ok_state_{state}"), 1, w)
            _in(f"max_error_state_{state}", getattr(self, f"max_error_state_{state}"), 0, w - 1)


#: Statuses of a frame in sequence with the reference: their arrival time is the one
#: the next frame is measured from.
_IN_SEQUENCE = frozenset({P01Status.INITIAL, P01Status.OK, P01Status.OKSOMELOST, P01Status.SYNC})


class P01Check:
    """The Profile 1 receiver check of one frame ID, plus the arrival-time check."""

    __slots__ = ("_t_last", "cfg", "last", "lost", "max_delta", "min_gap_s", "nnr", "sync")

    def __init__(self, cfg: P01Config, *, min_gap_s: float = 0.0) -> None:
        self.cfg = cfg
        self.min_gap_s = min_gap_s
        self.last: int | None = None
        self.max_delta = cfg.max_delta_counter_init
        self.nnr = 0
        self.sync = 0
        self.lost = 0
        self._t_last: float | None = None

    def reset(self) -> None:
        """Back to WaitForFirstData."""
        self.last = None
        self.max_delta = self.cfg.max_delta_counter_init
        self.nnr = self.sync = self.lost = 0
        self._t_last = None

    def _widen(self) -> None:
        self.max_delta = min(self.max_delta + 1, COUNTER_MAX)

    def no_new_data(self) -> P01Status:
        """A call without a new frame."""
        self.nnr = min(self.nnr + 1, COUNTER_MAX)
        self._widen()
        return P01Status.NONEWDATA

    def crc_error(self) -> P01Status:
        """A frame whose CRC is wrong."""
        self._widen()
        return P01Status.WRONGCRC

    def check(self, counter: int, t: float = 0.0) -> P01Status:
        """A frame with a correct CRC, its counter and its arrival time (s; <= 0: unknown)."""
        if not 0 <= counter <= COUNTER_MAX:
            self._widen()
            return P01Status.BADCOUNTER
        stepped_back = False
        if t > 0:
            t_last = self._t_last
            if t_last is not None and 0 <= t - t_last < self.min_gap_s:
                return P01Status.EARLY
            stepped_back = t_last is not None and t < t_last
        status = self._counter(counter)
        if t > 0 and (status in _IN_SEQUENCE or stepped_back):
            self._t_last = t
        return status

    def _counter(self, counter: int) -> P01Status:
        cfg = self.cfg
        last = self.last
        if last is None:
            self.last = counter
            self.max_delta = cfg.max_delta_counter_init
            return P01Status.INITIAL
        delta = (counter - last) % COUNTER_MODULUS
        if delta == 0:
            self.nnr = min(self.nnr + 1, COUNTER_MAX)
            self._widen()
            return P01Status.REPEATED
        if delta > self.max_delta:
            self.nnr = 0
            self.sync = cfg.sync_counter_init
            self.last = counter
            self.max_delta = cfg.max_delta_counter_init
            return P01Status.WRONGSEQUENCE
        self.max_delta = cfg.max_delta_counter_init
        self.last = counter
        self.lost = delta - 1
        if self.nnr > cfg.max_no_new_or_repeated_data:
            self.sync = cfg.sync_counter_init
            status = P01Status.SYNC
        elif self.sync > 0:
            self.sync -= 1
            status = P01Status.SYNC
        else:
            status = P01Status.OK if delta == 1 else P01Status.OKSOMELOST
        self.nnr = 0
        return status


class StateMachine:
    """AUTOSAR's E2E state machine over a window of profile statuses (section 4)."""

    __slots__ = ("cfg", "error", "ok", "state", "window")

    def __init__(self, cfg: SMConfig) -> None:
        self.cfg = cfg
        self.window: deque[ProfileStatus] = deque(maxlen=cfg.window_size)
        self.ok = 0
        self.error = 0
        self.state = SMState.NODATA

    def reset(self) -> None:
        self.window.clear()
        self.ok = self.error = 0
        self.state = SMState.NODATA

    def _add(self, status: ProfileStatus) -> None:
        w = self.window
        if len(w) == w.maxlen:
            old = w[0]
            self.ok -= old is ProfileStatus.OK
            self.error -= old is ProfileStatus.ERROR
        w.append(status)
        self.ok += status is ProfileStatus.OK
        self.error += status is ProfileStatus.ERROR

    def check(self, status: ProfileStatus) -> SMState:
        """One profile status in; the state after it."""
        c, st = self.cfg, self.state
        if st is SMState.NODATA:
            if status not in (ProfileStatus.ERROR, ProfileStatus.NONEWDATA):
                self.state = SMState.INIT
            return self.state
        self._add(status)
        ok, err = self.ok, self.error
        if st is SMState.INIT:
            if err <= c.max_error_state_init and ok >= c.min_ok_state_init:
                self.state = SMState.VALID
            elif err > c.max_error_state_init:
                self.state = SMState.INVALID
        elif st is SMState.VALID:
            if not (err <= c.max_error_state_valid and ok >= c.min_ok_state_valid):
                self.state = SMState.INVALID
        elif err <= c.max_error_state_invalid and ok >= c.min_ok_state_invalid:  # INVALID
            self.state = SMState.VALID
        return self.state


#: The decoder's verdict for each Profile 1 status (the counts and messages it keeps).
_VERDICT = {
    P01Status.OK: Verdict.OK,
    P01Status.OKSOMELOST: Verdict.OK_SOME_LOST,
    P01Status.INITIAL: Verdict.INITIAL,
    P01Status.REPEATED: Verdict.REPEATED,
    P01Status.WRONGSEQUENCE: Verdict.WRONG_SEQUENCE,
    P01Status.BADCOUNTER: Verdict.INVALID,
    P01Status.SYNC: Verdict.SYNC,
    P01Status.EARLY: Verdict.EARLY,
    P01Status.WRONGCRC: Verdict.INVALID,
    P01Status.NONEWDATA: Verdict.REPEATED,
}


class E2EReceiver:
    """One frame ID's receive side: Profile 1 check, arrival time, state machine (section 5).

    A drop-in for :class:`hil.protocol.e2e.CounterMonitor` in a
    :class:`~hil.protocol.frames.FrameDecoder`: :meth:`check` returns a
    :class:`~hil.protocol.e2e.CounterCheck` whose ``accepted`` says whether the data may
    be used.  ``counts`` tallies every status; ``invalid_episodes`` counts entries into
    INVALID.
    """

    __slots__ = ("counts", "invalid_episodes", "p01", "sm")

    def __init__(self, p01: P01Config, sm: SMConfig, *, min_gap_s: float = 0.0) -> None:
        self.p01 = P01Check(p01, min_gap_s=min_gap_s)
        self.sm = StateMachine(sm)
        self.counts: dict[str, int] = {}
        self.invalid_episodes = 0

    @property
    def state(self) -> SMState:
        return self.sm.state

    @property
    def last(self) -> int | None:
        """The last counter the Profile 1 check took as its reference."""
        return self.p01.last

    def reset(self) -> None:
        self.p01.reset()
        self.sm.reset()

    def _judge(self, status: P01Status) -> SMState:
        self.counts[status.value] = self.counts.get(status.value, 0) + 1
        before = self.sm.state
        after = self.sm.check(profile_status(status))
        if after is SMState.INVALID and before is not SMState.INVALID:
            self.invalid_episodes += 1
        return after

    def no_new_data(self) -> SMState:
        """A receive cycle without a new frame (NONEWDATA)."""
        return self._judge(self.p01.no_new_data())

    def crc_error(self) -> None:
        """A frame with a wrong CRC (counted as an ERROR in the window)."""
        self._judge(self.p01.crc_error())

    def check(self, counter: int, t: float = 0.0) -> CounterCheck:
        """A frame with a correct CRC: may its data be used?"""
        status = self.p01.check(counter, t)
        if status is P01Status.EARLY:  # not the sender's next frame: counted, not judged
            self.counts[status.value] = self.counts.get(status.value, 0) + 1
            return CounterCheck(Verdict.EARLY, 0, False)
        state = self._judge(status)
        lost = self.p01.lost if status in (P01Status.OK, P01Status.OKSOMELOST) else 0
        if profile_status(status) is ProfileStatus.OK:
            if state is SMState.VALID:
                return CounterCheck(_VERDICT[status], lost, True)
            if state is SMState.INIT:
                return CounterCheck(Verdict.UNCONFIRMED, lost, False)
            return CounterCheck(Verdict.NOT_VALID, lost, False)
        if status is P01Status.INITIAL:
            return CounterCheck(Verdict.INITIAL, 0, False)
        return CounterCheck(_VERDICT[status], 0, False)

    def summary(self) -> dict[str, object]:
        """State, invalid episodes and the status counts (for a daemon's summary)."""
        return {
            "state": self.sm.state.name,
            "invalid_episodes": self.invalid_episodes,
            **{f"n_{k}": v for k, v in sorted(self.counts.items())},
        }
