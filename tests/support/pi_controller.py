"""A controller that is not the rig's: two PI loops, python-can and cantools only.

It knows nothing of kiln-hil but the DBC and the environment ``hil up`` gives every
controller (docs/controllers.md).  One HeatCmd per valid PlantTemps frame, on the
newest one when it falls behind, E2E Profile 1 by hand from the DBC's attributes.
CtrlState WAITING with zero heat until the plant's delivered heat (PlantStatus) is
known, then RUNNING from that heat (bumpless) towards the scenario's step references,
timed on the plant's clock from its session's ControlStart (PlantClock, PlantSession),
so that a restart resumes the scenario; SAFE with zero heat on SIGTERM.
"""

import os
import signal
import tomllib

import can
import cantools

KP, TI = (700.0, 550.0), 20.0  # W/K per channel, s
SETTLE_S = 2.0  # s (plant time) of WAITING before taking the plant


def crc8(data_id: int, body: bytes) -> int:
    """CRC-8 SAE J1850 (0x1D, start 0, no final XOR) over the data ID and bytes 1..7."""
    crc = 0
    for b in bytes([data_id & 0xFF, data_id >> 8]) + body:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def main() -> None:
    env = os.environ
    db = cantools.database.load_file(env["KILN_HIL_DBC"])
    with open(env["KILN_HIL_SCENARIO"], "rb") as f:
        sc = tomllib.load(f)
    steps = sorted((r["t"], r["channel"], r["value"]) for r in sc.get("references", []))
    ref = [sc["initial"]["dT1"], sc["initial"]["dT2"]]
    names = ("PlantTemps", "PlantStatus", "PlantClock", "PlantSession", "HeatCmd")
    temps, status, clock, session, cmd = (db.get_message_by_name(n) for n in names)
    dt = temps.cycle_time / 1000.0  # one command per PlantTemps frame (its cycle, sim s)
    ids = {m.frame_id for m in (temps, status, clock, session)}
    bus = can.Bus(
        interface=env["KILN_HIL_INTERFACE"],
        channel=env["KILN_HIL_CHANNEL"],
        can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids],
    )
    counter, integ, sim, t0, known, start = 0, None, None, None, False, None

    def send(state: int, u: tuple[float, float]) -> None:
        nonlocal counter
        data = bytearray(
            cmd.encode(
                {
                    "HeatCmd_CRC": 0,
                    "HeatCmd_Counter": counter,
                    "CtrlState": state,
                    "Tf1_cmd": u[0],
                    "Tf2_cmd": u[1],
                }
            )
        )
        data[0] = crc8(cmd.dbc.attributes["E2E_DataID"].value, bytes(data[1:]))
        bus.send(can.Message(arbitration_id=cmd.frame_id, data=data, is_extended_id=False))
        counter = (counter + 1) % 15

    def stop(*_: object) -> None:
        send(2, (0.0, 0.0))  # SAFE, zero heat
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, stop)
    data_id = {m.frame_id: m.dbc.attributes["E2E_DataID"].value for m in db.messages}

    def ok(msg: can.Message) -> bool:
        return crc8(data_id[msg.arbitration_id], bytes(msg.data[1:8])) == msg.data[0]

    delivered = None
    while True:
        msg, last, n = bus.recv(1.0), None, 0
        while msg is not None:  # all that is queued; then act once, on the newest data
            if msg.arbitration_id == temps.frame_id:
                last, n, sim = msg, n + 1, None if sim is None else sim + dt
            elif ok(msg):
                m = db.get_message_by_frame_id(msg.arbitration_id)
                s = m.decode(msg.data, decode_choices=False)
                if m is status:
                    delivered = (float(s["Tf1_act"]), float(s["Tf2_act"]))
                elif m is clock:
                    sim = float(s["SimTime"])
                elif not known:  # PlantSession: under control already? resume the scenario
                    known = True
                    t0 = float(s["ControlStart"]) if int(s["SessionFlags"]) & 1 else None
            msg = bus.recv(0.0)
        if last is None or not ok(last):
            continue
        meas = temps.decode(last.data, decode_choices=False)
        start = sim if start is None else start
        if delivered is None or sim is None or not known or sim - start < SETTLE_S:
            send(0, (0.0, 0.0))  # WAITING (a moment first, as the rig's start-up settles)
            continue
        e = (ref[0] - float(meas["dT1"]), ref[1] - float(meas["dT2"]))
        if integ is None:
            integ = [delivered[i] - KP[i] * e[i] for i in (0, 1)]
        integ = [min(max(integ[i] + KP[i] / TI * e[i] * n * dt, 0.0), 4.0e5) for i in (0, 1)]
        u = [min(max(integ[i] + KP[i] * e[i], 0.0), 4.0e5) for i in (0, 1)]
        send(1, (u[0], u[1]))  # RUNNING
        t0 = sim if t0 is None else t0
        for at, ch, value in steps:
            if sim - t0 >= at:
                ref[ch - 1] = value


if __name__ == "__main__":
    main()
