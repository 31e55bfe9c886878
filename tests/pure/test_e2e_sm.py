"""The E2E receive side as specified in ``hil.protocol.e2e_sm``: the Profile 1 check, the
arrival-time check, the state machine, and what they make of a replay of every age."""

from __future__ import annotations

import pytest

from hil.protocol.e2e import Verdict
from hil.protocol.e2e_sm import (
    E2EReceiver,
    P01Check,
    P01Config,
    P01Status,
    ProfileStatus,
    SMConfig,
    SMState,
    StateMachine,
    profile_status,
)

P = 0.01  # the sender's period, s
GAP = 0.1 * P  # the shipped min_gap_cycles


def test_p01_in_sequence_lost_repeated_and_wrap() -> None:
    c = P01Check(P01Config(max_delta_counter_init=2, sync_counter_init=2))
    assert c.check(5) is P01Status.INITIAL
    assert c.check(6) is P01Status.OK
    assert c.check(8) is P01Status.OKSOMELOST and c.lost == 1
    assert [c.check(n) for n in (9, 10, 11, 12, 13, 14, 0)] == [P01Status.OK] * 7  # wraps
    assert c.check(15) is P01Status.BADCOUNTER
    # the invalid counter widened the allowed jump by one: 0 -> 3 is accepted
    assert c.check(3) is P01Status.OKSOMELOST and c.lost == 2


def test_p01_a_repeat_makes_the_next_frames_sync() -> None:
    c = P01Check(P01Config(max_no_new_or_repeated_data=0, sync_counter_init=2))
    c.check(0)
    assert c.check(1) is P01Status.OK
    assert c.check(1) is P01Status.REPEATED and c.nnr == 1
    # beyond MaxNoNewOrRepeatedData (0): SYNC, then SyncCounterInit (2) more SYNC
    assert [c.check(n) for n in (2, 3, 4, 5)] == [P01Status.SYNC] * 3 + [P01Status.OK]
    # one repeat tolerated with MaxNoNewOrRepeatedData 1
    c = P01Check(P01Config(max_no_new_or_repeated_data=1))
    c.check(0)
    c.check(0)
    assert c.check(1) is P01Status.OK


def test_p01_a_jump_resynchronises_then_sync_counter_frames() -> None:
    c = P01Check(P01Config(max_delta_counter_init=2, sync_counter_init=2))
    c.check(0)
    assert c.check(7) is P01Status.WRONGSEQUENCE and c.last == 7
    assert [c.check(n) for n in (8, 9, 10)] == [P01Status.SYNC, P01Status.SYNC, P01Status.OK]
    # no new data and bad CRCs widen the allowed jump, one per call
    assert c.no_new_data() is P01Status.NONEWDATA and c.crc_error() is P01Status.WRONGCRC
    assert c.max_delta == 4 and c.check(14) is P01Status.SYNC  # 10 -> 14: after 2 calls
    assert c.max_delta == 2


def test_arrival_time_early_frames_leave_the_state_alone() -> None:
    c = P01Check(P01Config(), min_gap_s=GAP)
    assert c.check(0, 1.0) is P01Status.INITIAL
    assert c.check(1, 1.0 + P) is P01Status.OK
    assert c.check(2, 1.0 + P + 1e-5) is P01Status.EARLY  # right behind it
    assert (c.last, c.nnr) == (1, 0)
    assert c.check(2, 1.0 + 2 * P) is P01Status.OK
    # a wall-clock step backwards, and frames without a time, are not EARLY
    assert c.check(3, 0.5) is P01Status.OK
    assert c.check(4, 0.0) is P01Status.OK and c.check(5, 0.0) is P01Status.OK


def test_status_mapping_for_the_state_machine() -> None:
    assert profile_status(P01Status.OKSOMELOST) is ProfileStatus.OK
    assert profile_status(P01Status.SYNC) is ProfileStatus.WRONGSEQUENCE
    assert profile_status(P01Status.INITIAL) is ProfileStatus.WRONGSEQUENCE
    assert profile_status(P01Status.EARLY) is ProfileStatus.REPEATED
    assert profile_status(P01Status.BADCOUNTER) is ProfileStatus.ERROR
    assert profile_status(P01Status.WRONGCRC) is ProfileStatus.ERROR
    assert {profile_status(s) for s in P01Status} == set(ProfileStatus)


def test_state_machine_nodata_init_valid_invalid_and_back() -> None:
    cfg = SMConfig(window_size=4, min_ok_state_init=2, max_error_state_init=0,
                   min_ok_state_valid=2, max_error_state_valid=1,
                   min_ok_state_invalid=3, max_error_state_invalid=0)  # fmt: skip
    sm = StateMachine(cfg)
    ok, err, rep = ProfileStatus.OK, ProfileStatus.ERROR, ProfileStatus.REPEATED
    assert sm.check(err) is SMState.NODATA and sm.check(ProfileStatus.NONEWDATA) is SMState.NODATA
    assert sm.check(ProfileStatus.WRONGSEQUENCE) is SMState.INIT and not sm.window
    assert sm.check(ok) is SMState.INIT and sm.check(ok) is SMState.VALID
    assert sm.check(err) is SMState.VALID  # 1 error allowed in VALID
    assert sm.check(err) is SMState.INVALID  # 2 errors in the window
    # back: 3 OK and no error in the window of 4
    assert [sm.check(ok) for _ in range(4)] == [SMState.INVALID] * 3 + [SMState.VALID]
    assert [sm.check(rep) for _ in range(3)] == [SMState.VALID, SMState.VALID, SMState.INVALID]
    sm.reset()
    assert sm.state is SMState.NODATA and sm.ok == sm.error == 0
    # INIT with too many errors goes INVALID
    sm.check(ProfileStatus.WRONGSEQUENCE)
    assert sm.check(err) is SMState.INVALID


def test_configs_refuse_impossible_values() -> None:
    with pytest.raises(ValueError, match="min_ok_state_valid"):
        SMConfig(window_size=3, min_ok_state_valid=4)
    with pytest.raises(ValueError, match="max_error_state_init"):
        SMConfig(window_size=3, max_error_state_init=3)
    with pytest.raises(ValueError, match="sync_counter_init"):
        P01Config(sync_counter_init=0)


def test_receiver_uses_a_frame_only_when_ok_and_valid() -> None:
    rx = E2EReceiver(P01Config(), SMConfig())
    checks = [rx.check(n) for n in range(6)]
    assert [c.verdict for c in checks[:3]] == [Verdict.INITIAL, Verdict.UNCONFIRMED, Verdict.OK]
    assert [c.accepted for c in checks] == [False, False, True, True, True, True]
    for _ in range(3):  # corrupted frames: errors in the window
        rx.crc_error()
    assert rx.state is SMState.INVALID and rx.invalid_episodes == 1
    c = rx.check(6)
    assert c.verdict is Verdict.NOT_VALID and not c.accepted
    s = rx.summary()
    assert s["state"] == "INVALID" and s["n_wrong_crc"] == 3 and s["n_ok"] == 6


def replay_run(
    age: int, *, timed: bool, onset: int = 50, end: int = 150, n: int = 220
) -> tuple[list[int], E2EReceiver]:
    """Frames 0..n-1 every P; from ``onset`` to ``end`` each is followed at once by the
    frame sent ``age`` cycles before it (what the ``replay`` fault does).  Returns the
    frame numbers whose data were used, in order, and the receiver."""
    rx = E2EReceiver(P01Config(), SMConfig(), min_gap_s=GAP)
    used = []
    for i in range(n):
        t = 1.0 + i * P
        if rx.check(i % 15, t if timed else 0.0).accepted:
            used.append(i)
        replayed = onset <= i < end and i >= age
        if replayed and rx.check((i - age) % 15, t + 1e-5 if timed else 0.0).accepted:
            used.append(i - age)
    return used, rx


@pytest.mark.parametrize("age", range(1, 33))
def test_a_replay_of_any_age_is_never_used_and_the_genuine_frames_are(age: int) -> None:
    """With arrival times: every replay is EARLY; the genuine stream is used throughout."""
    used, rx = replay_run(age, timed=True)
    assert used == list(range(2, 220))  # all but the two start-up frames, in order
    assert rx.counts["early"] == 100 and rx.state is SMState.VALID


@pytest.mark.parametrize("age", range(1, 33))
def test_without_arrival_times_at_most_the_aliased_first_replay_is_used(age: int) -> None:
    """The honest limit of a 4-bit counter: only ages 13 and 14 (mod 15) alias the next
    counters; there the first replayed frame is used, then nothing until the replay
    stops (SYNC, REPEATED: the state machine goes INVALID); every other age, nothing
    stale at all.  Either way the genuine stream is back within 8 frames of its end."""
    used, rx = replay_run(age, timed=False)
    stale = [u for k, u in enumerate(used) if k and u < max(used[:k])]
    assert len(stale) == (1 if age % 15 in (13, 14) else 0), used
    assert stale == [50 - age] * len(stale)  # the first replayed frame, at the onset
    during = [u for u in used if 50 < u < 150 and u not in stale]
    assert during == []  # nothing used while the replay goes on
    assert rx.invalid_episodes == 1
    back = min(u for u in used if u >= 150)
    assert back - 150 <= 8 and used[-1] == 219


@pytest.mark.parametrize("age", range(1, 33))
def test_replays_escaping_the_arrival_check_alias_only_at_13_and_14(age: int) -> None:
    """A fifth of the replays leave 1.1..6 ms behind their frame (a sender paused between
    the two sends): stale data is used only at ages 13 and 14 (mod 15), once."""
    import random

    rng = random.Random(age)
    rx = E2EReceiver(P01Config(), SMConfig(), min_gap_s=GAP)
    used = []
    for i in range(300):
        t = 1.0 + i * P
        if rx.check(i % 15, t).accepted:
            used.append(i)
        if 50 <= i < 250 and i >= age:
            late = rng.uniform(0.0011, 0.006) if rng.random() < 0.2 else 1e-5
            if rx.check((i - age) % 15, t + late).accepted:
                used.append(i - age)
    stale = [u for k, u in enumerate(used) if k and u < max(used[:k])]
    assert len(stale) == (1 if age % 15 in (13, 14) else 0), stale
    assert used[-1] == 299  # the genuine stream is back after the replays
