"""The plant emulator in-process, on python-can's virtual bus (no vcan, runs on the host).

The :class:`~plant_emulator.daemon.Emulator` runs in a thread at speed 5 (2 ms wall per
10 ms tick) with telemetry off; the test plays the controller: it sends HeatCmd frames
built with the codec (CtrlState running, correct CRC and counter) and, in the second
test, every kind of invalid frame.  Assertions are on behaviour read from the
emulator's trace and summary, never on timing figures.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from hil.analysis import build
from hil.config.schema import load_rig, load_scenario
from hil.protocol.codec import Codec
from hil.protocol.e2e import Verdict
from hil.protocol.e2e_sm import E2EReceiver
from hil.protocol.enums import CtrlState, PlantMode
from hil.runtime.process import StopFlag
from plant_emulator.daemon import Emulator
from plant_emulator.model.kiln import Plant

CODEC = Codec()
RIG = load_rig()
SC = load_scenario("paper-set2")
SPEED = 5.0
STEP = RIG.emulator.step_s
WATCHDOG = RIG.emulator.watchdog_timeout_s
RUNNING = CtrlState.RUNNING
#: Replaying the trace's commands through the model with a 5x finer RK4 step gives the
#: same trajectory to << 1 µK; 1 mK (the DBC's resolution of dT) is the tolerance.
MODEL_TOL_K = 1e-3
MODEL_TOL_W = 0.5  # W, the DBC's resolution of the heat flows
#: A trip is due one timeout after the last command's arrival (which lies within one
#: tick before the tick that first applied it).  Overruns on a shared machine can skip
#: ticks and delay the trip a little: 0.25 s of simulated time (50 ms wall) of margin.
TRIP_MARGIN_S = 0.25


@dataclass
class Run:
    emu: Emulator
    bus: can.BusABC  # the test's side of the virtual bus
    ready_at: float  # time.monotonic() at tick 0 (sim time 0)
    result: dict[str, Any]

    def sim_now(self) -> float:
        """Approximate simulated time (for scheduling the test's frames only)."""
        return (time.monotonic() - self.ready_at) * SPEED

    def wait_sim(self, t: float) -> None:
        while self.sim_now() < t:
            time.sleep(0.002)

    @property
    def summary(self) -> dict[str, Any]:
        return self.result["summary"]

    def trace(self) -> dict[str, np.ndarray]:
        assert self.emu.trace is not None
        return {k: np.asarray(v, dtype=float) for k, v in self.emu.trace.items()}


@contextmanager
def emulator(tmp_path: Path, duration: float) -> Iterator[Run]:
    """Run the emulator for ``duration`` s of simulated time; the body sends frames.

    On leaving the block the emulator is waited for (it stops by itself at the end of
    ``duration``) and its summary put in ``run.result``.
    """
    channel = f"kiln-{uuid.uuid4().hex[:8]}"
    emu_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    # The test sends frames without a timestamp (0): the E2E arrival-time check does not
    # apply (hil.protocol.e2e_sm), as for a bus without receive timestamps; its bursts of
    # bad frames would be EARLY otherwise.
    test_bus = can.Bus(
        interface="virtual", channel=channel, receive_own_messages=False, preserve_timestamps=True
    )
    ready = tmp_path / "ready"
    stop = StopFlag()
    emu = Emulator(
        scenario=SC,
        rig=RIG,
        plant=build.true_plant(SC),
        bus=emu_bus,
        codec=CODEC,
        telemetry=None,
        speed=SPEED,
        duration=duration,
        stop=stop,
        ready_file=ready,
        trace=True,
    )
    result: dict[str, Any] = {}

    def target() -> None:
        try:
            result["summary"] = emu.run()
        except BaseException as exc:  # surfaced in the test thread
            result["error"] = exc

    th = threading.Thread(target=target, name="emulator", daemon=True)
    th.start()
    try:
        deadline = time.monotonic() + 20.0
        while not ready.exists():
            assert th.is_alive(), f"emulator thread died: {result.get('error')!r}"
            assert time.monotonic() < deadline, "emulator not ready after 20 s"
            time.sleep(0.001)
        run = Run(emu=emu, bus=test_bus, ready_at=time.monotonic(), result=result)
        yield run
        th.join(duration / SPEED + 30.0)
        assert not th.is_alive(), "emulator did not stop at the end of its duration"
        if "error" in result:
            raise result["error"]
    finally:
        stop.set()
        th.join(10.0)
        test_bus.shutdown()
        emu_bus.shutdown()


class Commander:
    """The test's controller: valid HeatCmd frames, counters handled by the codec."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.enc = CODEC.encoder("HeatCmd")
        self.sent = 0

    def send(self, u1: float, u2: float, state: int = RUNNING) -> int:
        """Send one valid command; returns the counter it carried."""
        counter = self.enc.counter
        self.bus.send(self.enc.encode(CtrlState=state, Tf1_cmd=u1, Tf2_cmd=u2))
        self.sent += 1
        return counter


def hold() -> tuple[float, float]:
    from plant_emulator.model.kiln import steady_state_input

    p = build.true_plant(SC)
    return steady_state_input(p.coeffs, SC.initial.dT1, SC.initial.dT2)


# ----------------------------------------------------------------------------- model


def test_emulator_follows_the_model_and_its_watchdog_cuts_the_heat(tmp_path: Path) -> None:
    # A profile of three steps (multiples of 0.5 W, so the DBC carries them exactly),
    # then a last, distinct command, then silence.
    profile = [(0.5, (150000.0, 30000.0)), (2.5, (40000.0, 90000.0)), (4.5, (110000.0, 20000.0))]
    last = (110000.5, 20000.5)
    end_of_commands = 6.0
    with emulator(tmp_path, duration=9.0) as run:
        cmd = Commander(run.bus)
        run.wait_sim(profile[0][0])
        while (t := run.sim_now()) < end_of_commands:
            u = next(u for t0, u in reversed(profile) if t >= t0)
            cmd.send(*u)
            time.sleep(0.01)  # 50 ms of simulated time between commands
        cmd.send(*last)
    tr = run.trace()
    s = run.summary
    t, u1, u2, mode = tr["t"], tr["u1"], tr["u2"], tr["mode"]

    # Before the first command the plant holds its initial operating point.
    cs = s["control_start"]
    assert cs is not None and profile[0][0] <= cs < profile[0][0] + 1.0
    pre = t < cs
    assert np.all(mode[pre] == PlantMode.HOLDING)
    assert np.allclose(u1[pre], hold()[0]) and np.allclose(u2[pre], hold()[1])

    # While running, exactly the commanded values are applied, in the commanded order.
    run_sel = mode == PlantMode.RUNNING
    applied = list(dict.fromkeys(zip(u1[run_sel], u2[run_sel], strict=True)))
    assert applied == [u for _, u in profile] + [last]

    # The offline model, integrated with the same piecewise-constant commands at the
    # ticks the emulator applied them (a finer step than the emulator's), agrees.
    ref = Plant.at_steady_state(
        build.kiln_params(SC),
        SC.plant.c_real,
        build.actuator_params(SC),
        SC.initial.dT1,
        SC.initial.dT2,
        max_step=STEP / 5,
    )
    err_x = err_w = 0.0
    for i in range(t.size - 1):
        st = ref.step(t[i + 1] - t[i], u1[i], u2[i], t=t[i])
        err_x = max(err_x, abs(st.x1 - tr["x1"][i + 1]), abs(st.x2 - tr["x2"][i + 1]))
        err_w = max(err_w, abs(st.w1 - tr["w1"][i + 1]), abs(st.w2 - tr["w2"][i + 1]))
    assert err_x < MODEL_TOL_K, f"emulator vs model: max |dx| = {err_x:.3g} K"
    assert err_w < MODEL_TOL_W, f"emulator vs model: max |dw| = {err_w:.3g} W"
    moved = max(np.ptp(tr["x1"]), np.ptp(tr["x2"]))
    assert moved > 1.0, f"the commands should move the kilns (moved {moved:.3f} K)"
    # The measured temperatures are the true ones quantised to the DBC's 1 mK.
    assert np.max(np.abs(tr["m1"] - tr["x1"])) <= 0.0005 + 1e-9

    # Commands stopped: the watchdog trips one timeout after the last command.
    t_last = t[np.flatnonzero((u1 == last[0]) & (u2 == last[1]))[0]]
    tripped = np.flatnonzero(mode == PlantMode.WATCHDOG_TRIPPED)
    assert tripped.size, "the watchdog never tripped"
    t_trip = t[tripped[0]]
    assert WATCHDOG - STEP <= t_trip - t_last <= WATCHDOG + TRIP_MARGIN_S, (
        f"tripped {t_trip - t_last:.3f} s after the last command (timeout {WATCHDOG} s)"
    )
    after = t >= t_trip
    assert np.all(mode[after] == PlantMode.WATCHDOG_TRIPPED)
    assert np.all(u1[after] == 0.0) and np.all(u2[after] == 0.0)
    w1 = tr["w1"][after]
    assert w1[-1] < w1[0] and np.all(np.diff(w1) <= 0), "delivered heat decays toward 0"
    assert s["watchdog_trips"] == 1 and s["mode"] == "WATCHDOG_TRIPPED"
    assert s["rx_ok"] == cmd.sent - 2  # the first two confirm the sequence (E2E start-up)


# ----------------------------------------------------------------------------- bad frames


def _with_counter(data: bytes, frame_id: int, counter: int) -> bytes:
    """``data`` with another 4-bit counter and a CRC that matches again."""
    b = bytearray(data)
    b[1] = (b[1] & 0xF0) | counter
    b[0] = CODEC.e2e_crc(frame_id, bytes(b))
    return bytes(b)


def test_invalid_frames_are_counted_by_kind_and_never_applied(tmp_path: Path) -> None:
    fid = CODEC.frame_id("HeatCmd")
    enc = CODEC.encoder("HeatCmd")  # for payloads only (pack: no counter state)
    good = [(120000.0, 40000.0), (121000.0, 41000.0)]
    # A distinct heat value per bad frame: none of them may ever show in the trace.
    bad_values = {
        "crc": (11111.5, 22222.5),
        "replay": (33333.5, 44444.5),
        "dlc": (55555.5, 66666.5),
        "range": (4194303.5, 77777.5),
        "state": (88888.5, 99999.5),
        "counter15": (12121.5, 23232.5),
        "extended": (34343.5, 45454.5),
        "remote": (0.0, 0.0),
    }
    expected = dict.fromkeys(
        (
            "rx_ok",
            "rx_ignored",
            "rx_bad_crc",
            "rx_bad_counter",
            "rx_bad_length",
            "rx_out_of_range",
            "rx_unknown",
            "rx_other",
        ),
        0,
    )
    counter = 0
    # What the emulator's E2E receive side makes of each HeatCmd that reaches its counter
    # check (hil.protocol.e2e_sm): a repeat makes the next frames SYNC, a window with
    # too few good frames makes the state machine INVALID for a while, the first two
    # frames only confirm the sequence; the same specification, run beside the emulator.
    shadow = E2EReceiver(RIG.e2e.p01(CODEC.e2e("HeatCmd").max_delta_counter_init), RIG.e2e.sm())

    def payload(u: tuple[float, float], state: int = RUNNING) -> bytes:
        return enc.pack({"CtrlState": state, "Tf1_cmd": u[0], "Tf2_cmd": u[1]}, counter=counter)

    def send(
        bus: can.BusABC, data: bytes, kind: str, *, dlc: int = 8, arb: int = fid, **kw: Any
    ) -> None:
        plain = not kw  # a standard data frame (not extended, not remote)
        bus.send(
            can.Message(
                arbitration_id=arb, is_extended_id=kw.pop("ext", False), dlc=dlc, data=data, **kw
            )
        )
        if arb == fid and dlc == 8 and plain:
            if kind == "rx_bad_crc":
                shadow.crc_error()
            elif kind in ("rx_ok", "rx_out_of_range", "rx_bad_counter"):
                check = shadow.check(data[1] & 0x0F)
                if not check.accepted:
                    start_up = check.verdict in (Verdict.INITIAL, Verdict.UNCONFIRMED)
                    kind = "rx_ignored" if start_up else "rx_bad_counter"
        expected[kind] += 1

    with emulator(tmp_path, duration=6.0) as run:
        bus = run.bus
        for rnd in range(3):
            # Valid commands keep the plant running (and its watchdog fed, every 50 ms
            # of simulated time) between the bursts of bad frames.
            while True:
                for u in good:
                    send(bus, payload(u), "rx_ok")
                    last_valid = counter
                    counter = (counter + 1) % 15
                if run.sim_now() >= 0.5 + rnd:
                    break
                time.sleep(0.01)
            # bad CRC (an otherwise valid next frame)
            d = bytearray(payload(bad_values["crc"]))
            d[0] ^= 0x5A
            send(bus, bytes(d), "rx_bad_crc")
            # replay: the last valid counter again, correct CRC, other values
            send(
                bus, _with_counter(payload(bad_values["replay"]), fid, last_valid), "rx_bad_counter"
            )
            # counter 15 (never sent, invalid), correct CRC
            send(bus, _with_counter(payload(bad_values["counter15"]), fid, 15), "rx_bad_counter")
            # wrong DLC: 7 and 0 bytes
            send(bus, payload(bad_values["dlc"])[:7], "rx_bad_length", dlc=7)
            send(bus, b"", "rx_bad_length", dlc=0)
            # out of range with a valid CRC and the next counter: Tf1_cmd raw 0x7FFFFF
            # (4194303.5 W > 4e6 W), then CtrlState 5 (table 0..3).  Both pass the counter
            # check, so the following valid frame takes the counter after them.
            word = int.from_bytes(payload((0.0, bad_values["range"][1])), "little")
            word |= 0x7FFFFF << 16
            send(bus, _with_counter(word.to_bytes(8, "little"), fid, counter), "rx_out_of_range")
            counter = (counter + 1) % 15
            d = bytearray(payload(bad_values["state"]))
            d[1] = (d[1] & 0x0F) | (5 << 4)
            send(bus, _with_counter(bytes(d), fid, counter), "rx_out_of_range")
            counter = (counter + 1) % 15
            # not ours: IDs outside the DBC, an extended ID, a remote frame
            send(bus, payload(bad_values["extended"]), "rx_unknown", arb=0x7FF)
            send(bus, payload(bad_values["extended"]), "rx_unknown", ext=True)
            send(bus, b"", "rx_unknown", is_remote_frame=True)
            # a DBC frame the emulator does not receive (another node's): ignored
            send(
                bus,
                CODEC.encoder("PlantTemps").encode(SensorStatus=0, dT1=1.0, dT2=2.0).data,
                "rx_ignored",
                arb=CODEC.frame_id("PlantTemps"),
            )
        while run.sim_now() < 5.6:  # keep the watchdog fed; the run ends at 6 s
            send(bus, payload(good[0]), "rx_ok")
            counter = (counter + 1) % 15
            time.sleep(0.01)
    s = run.summary
    tr = run.trace()
    got = {k: s[k] for k in expected}
    assert got == expected, f"summary counters {got} != frames sent by kind {expected}"
    assert s["watchdog_trips"] == 0 and s["mode"] == "RUNNING"
    applied = set(zip(tr["u1"], tr["u2"], strict=True))
    assert applied <= {hold(), *good}, f"applied heat not from a valid frame: {applied}"
    assert set(good) <= applied
    for kind, u in bad_values.items():
        if kind != "remote":
            assert not np.isin(tr["u1"], u[0]).any() and not np.isin(tr["u2"], u[1]).any(), kind


@pytest.mark.parametrize("state", [CtrlState.WAITING, CtrlState.SAFE, CtrlState.FAULT])
def test_a_valid_command_from_a_controller_not_running_does_not_release_the_hold(
    tmp_path: Path, state: int
) -> None:
    """Waiting/safe/fault controllers send (valid) zero or other heat: the plant keeps
    holding until a running controller commands it."""
    with emulator(tmp_path, duration=1.5) as run:
        cmd = Commander(run.bus)
        for _ in range(10):
            cmd.send(50000.0, 50000.0, state=state)
            time.sleep(0.01)
    tr = run.trace()
    s = run.summary  # the first two confirm the sequence (E2E start-up), not used
    assert (s["rx_ok"], s["rx_ignored"], s["control_start"]) == (8, 2, None)
    assert np.all(tr["mode"] == PlantMode.HOLDING)
    assert np.all(tr["u1"] == hold()[0]) and np.all(tr["u2"] == hold()[1])


def test_after_skipped_ticks_the_sample_is_the_state_at_its_tick(tmp_path: Path) -> None:
    """Overruns skip ticks; the state broadcast at the next tick must be x(t) of that
    tick, with the heat applied before the skip held over the missed interval (the
    zero-order hold a real actuator has), not the new command applied retroactively.
    Deterministic: the ticks are driven by hand, skipping 3 and then 10."""
    from hil.runtime.loop import Tick

    bus = can.Bus(interface="virtual", channel=f"kiln-{uuid.uuid4().hex[:8]}")
    try:
        emu = Emulator(
            scenario=SC,
            rig=RIG,
            plant=build.true_plant(SC),
            bus=bus,
            codec=CODEC,
            telemetry=None,
            speed=SPEED,
            trace=True,
        )
        cmds = iter([(150000.0, 20000.0), (20000.0, 150000.0), (90000.0, 60000.0)])
        enc = CODEC.encoder("HeatCmd")
        for idx in (0, 1, 2, 5, 6, 16, 17):
            if idx in (1, 5, 16):  # a new command arrives just before these ticks
                u = next(cmds)
                emu.node.listener.on_message_received(
                    enc.encode(CtrlState=RUNNING, Tf1_cmd=u[0], Tf2_cmd=u[1])
                )
            emu.step(Tick(index=idx, deadline=0.0, wake=0.0))
    finally:
        bus.shutdown()
    tr = {k: np.asarray(v) for k, v in emu.trace.items()}
    assert list(tr["t"]) == pytest.approx([i * STEP for i in (0, 1, 2, 5, 6, 16, 17)])
    ref = build.true_plant(SC)
    for i in range(tr["t"].size - 1):
        st = ref.step(tr["t"][i + 1] - tr["t"][i], tr["u1"][i], tr["u2"][i], t=tr["t"][i])
        assert st.x1 == pytest.approx(tr["x1"][i + 1], abs=1e-9)
        assert st.x2 == pytest.approx(tr["x2"][i + 1], abs=1e-9)
        assert st.w1 == pytest.approx(tr["w1"][i + 1], abs=1e-6)
