"""``hil up``'s own faults: kill and restart a daemon, start and stop a babbling node,
and the machine's faults (:mod:`hil.rig.machine_faults`): the wall clock stepped, the
CAN interface down, the recording's filesystem full, ``hil up`` killed, a second rig.

The daemons inject bus, sensor, actuator and plant faults themselves; what needs a
process of its own, or the machine, is done here, timed by the plant's clock read off
the bus (on the monotonic clock: a step of the wall clock does not move it).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.errors import EXIT_ERROR, HilError
from hil.faults.schedule import FaultSchedule, event_fields
from hil.faults.spec import MACHINE_KINDS, PROCESS_KINDS
from hil.rig import machine_faults
from hil.rig.supervisor import Child, ChildFailed, Supervisor
from hil.runtime.events import EventLog
from hil.runtime.pdeath import preexec
from hil.runtime.standby import standby_file

if TYPE_CHECKING:
    from hil.config.schema import Rig
    from hil.rig.options import UpOptions

log = logging.getLogger("hil.up")


def _read_origin(ready_file: Path) -> Callable[[], float | None]:
    """The emulator's sim-time origin (wall s) from its ready file, None until written."""

    def read() -> float | None:
        try:
            return float(ready_file.read_text())
        except (OSError, ValueError):
            return None

    return read


class Injector:
    """``hil up``'s own faults: SIGKILL and restart a daemon, start and stop a babbling
    node; timed by the plant's clock read off the bus (:class:`hil.runtime.inject.BusClock`),
    each start and end published on ``kiln-hil/<rig>/campaign/events``.

    A daemon killed on purpose is not a failure of the run (:meth:`absorb`); its log is
    kept as ``<name>.<n>.log``.  A restarted controller resumes the scenario from the
    plant's session.  A restarted emulator is a new plant session (initial state,
    HOLDING, clock from 0): the running controller takes it over when its frames come,
    keeping its scenario origin, so on the new clock the scenario runs again from its
    start and the run ends later by the time the first emulator had run.
    """

    def __init__(
        self,
        faults: list[Any],
        sup: Supervisor,
        *,
        rig: Rig,
        args: UpOptions,
        speed: float,
        channel: str,
        py: list[str],
        run_dir: Path,
        children: dict[str, Child],
        ready_timeout: float,
    ) -> None:
        from hil.config.dbc import load_codec
        from hil.runtime.bus import open_bus
        from hil.runtime.inject import BusClock
        from hil.telemetry.connect import open_telemetry

        self.sup, self.args, self.channel, self.py, self.run_dir = sup, args, channel, py, run_dir
        self.speed = speed
        self.children = dict(children)
        self.ready_timeout = ready_timeout
        self.schedule = FaultSchedule(faults)
        codec = load_codec(rig, args.config)
        ids = [codec.frame_id(n) for n in ("PlantClock", "PlantSession")]
        self.bus = open_bus(
            interface=rig.bus.interface,
            channel=channel,
            options=rig.bus.options(),
            extra={
                "can_filters": [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]
            },
        )
        self.clock = BusClock(
            self.bus, codec, speed, plant_origin=_read_origin(self.children["emulator"].ready_file)
        )
        self.tel = (
            open_telemetry(rig, role="campaign", source="campaign")
            if rig.telemetry.enabled
            else None
        )
        self.injected: list[dict[str, object]] = []
        self.killed: list[Child] = []
        self.restarts: dict[str, int] = {}
        self.restart_wall: dict[str, float] = {}
        self.standby: dict[str, list[Child]] = {}
        self.babblers: dict[int, Child] = {}
        self.errors: list[str] = []
        # What hil up itself injected, as it happens: the one record a kill_up leaves.
        self.events = EventLog(run_dir / "up.events.jsonl", source="up")
        self._in: set[int] = set()  # the clock steps and iface_downs in force (fault ids)
        self._fillers: dict[int, machine_faults.Filler] = {}
        self.disk_full: list[dict[str, object]] = []
        self._rigs: dict[int, _SecondRig] = {}
        self.second_rig: list[dict[str, object]] = []

    def _publish(self, stream: str, t: float, **fields: object) -> None:
        if self.tel is not None:
            self.tel.publish(stream, t if t == t else 0.0, **fields)

    def tick(self) -> None:
        self.clock.poll()
        for rig in self._rigs.values():
            rig.poll()
        tf = self.clock.fault_time()
        started, ended = self.schedule.transitions(tf)
        if not (started or ended):
            return
        t_sim = self.clock.sim_time()
        self._emit(started, "start", tf, t_sim)
        for f in started:
            self._start(f)
        self._emit(ended, "end", tf, t_sim)
        for f in ended:
            self._end(f)

    def _emit(self, faults: list[Any], phase: str, tf: float | None, t_sim: float) -> None:
        for f in faults:
            fields = event_fields(f, phase)
            log.warning("fault time %.3f s: hil up %s %s", tf or 0.0, fields["event"], f.label())
            self._publish("events", t_sim, **fields)
            entry: dict[str, object] = {
                "t": t_sim,
                "t_fault": tf,
                "phase": phase,
                "kind": f.kind,
                "label": f.label(),
                "wall": time.time(),
            }
            self.injected.append(entry)
            self.events.emit(
                "injected",
                t=t_sim if t_sim == t_sim else None,
                phase=phase,
                kind=f.kind,
                label=f.label(),
                t_fault=tf,
            )

    def _babbler(self, f: Any, n: int) -> Child:
        argv = [
            *self.py,
            "babble",
            "--channel",
            self.channel,
            "--frame",
            str(f.frame),
            "--data",
            f.data,
            "--rate-hz",
            str(f.rate_hz),
            "--seed",
            str(n),
            "--standby",
            "--wall-s",
            str(f.duration_s / self.speed + 5.0),
        ]
        if self.args.config:
            argv += ["--config", str(self.args.config)]
        child = Child(f"babble-{n}", argv, self.run_dir)
        child.argv = [
            *argv,
            "--ready-file",
            str(child.ready_file),
            "--summary",
            str(child.summary_file),
        ]
        return child

    def prepare(self) -> None:
        """Spawn the babblers now, on standby: warm when their fault starts."""
        for n, f in enumerate(f for f in self.schedule.faults if f.kind == "babble"):
            child = self._babbler(f, n)
            standby_file(child.ready_file).unlink(missing_ok=True)
            self.babblers[id(f)] = self.sup.spawn(child)
        for n, f in enumerate((f for f in self.schedule.faults if f.kind == "second_rig"), 1):
            # Ahead, on standby: started at the fault, a fork of this large process and a
            # Python start-up would take seconds of the guest's one CPU.
            name = f"second_rig-{n}"
            ready = self.run_dir / f"{name}.ready"
            argv = machine_faults.second_rig_argv(list(self.children["emulator"].argv), ready)
            self._rigs[id(f)] = _SecondRig(name, argv, self.run_dir, ready)
        for f in self.schedule.faults:
            if f.kind in PROCESS_KINDS:
                # Warm, its bus open, its telemetry not yet (the Zenoh port of its role is
                # the running one's): released at the restart.
                self._spawn_standby(f.kind.removeprefix("kill_"))

    def _spawn_standby(self, name: str) -> None:
        n = self.restarts.get(name, 0) + 1
        old = self.children[name]
        if not getattr(old, "standby", True):  # not a hil process: started afresh at the end
            return
        argv = [a for a in old.argv if a not in ("--standby", "--live")]
        for flag in ("--out", "--log"):  # the recorder's and the tap's file: its own
            if flag in argv:
                i = argv.index(flag) + 1
                f = Path(argv[i])
                argv[i] = str(f.with_name(f"{f.stem}.{n + 1}{f.suffix}"))
        new = _Replacement(name, [*argv, "--standby"], self.run_dir, n=n)
        new.nice, new.env = old.nice, old.env
        standby_file(new.ready_file).unlink(missing_ok=True)
        self.sup.spawn(new)
        self.standby.setdefault(name, []).append(new)

    def _release(self, child: Child) -> None:
        """SIGUSR1 to a child on standby (once it says it is)."""

        deadline = time.monotonic() + self.ready_timeout
        while not standby_file(child.ready_file).exists():
            if child.returncode is not None or time.monotonic() > deadline:
                raise ChildFailed(
                    f"{child.name} did not reach standby; its log "
                    f"({child.log_file}):\n{child.tail()}"
                )
            time.sleep(0.01)
        assert child.proc is not None
        child.proc.send_signal(signal.SIGUSR1)

    def _start(self, f: Any) -> None:
        if f.kind in PROCESS_KINDS:
            name = f.kind.removeprefix("kill_")
            child = self.children[name]
            if child.returncode is None:
                assert child.proc is not None
                child.proc.send_signal(signal.SIGKILL)
                child.proc.wait()
                self.killed.append(child)
                self._forget(child)
        elif f.kind == "babble":
            babbler = self.babblers.get(id(f))
            if babbler is not None:
                self._release(babbler)
        elif f.kind in MACHINE_KINDS:
            self._machine(f, start=True)

    def _end(self, f: Any) -> None:
        if f.kind in PROCESS_KINDS:
            name = f.kind.removeprefix("kill_")
            pending = self.standby.get(name)
            t0 = time.monotonic()
            if not pending:  # a controller of the user's: the same command again
                old = self.children[name]
                fresh = _Replacement(
                    name, list(old.argv), self.run_dir, n=self.restarts.get(name, 0) + 1
                )
                fresh.env, fresh.standby = old.env, False  # type: ignore[attr-defined]
                self.restarts[name] = self.restarts.get(name, 0) + 1
                self.sup.spawn(fresh)
                self.children[name] = fresh
                self.restart_wall[name] = time.monotonic() - t0
                log.info("%s restarted afresh: %s", name, " ".join(fresh.argv))
                return
            child = pending.pop(0)
            self.restarts[name] = self.restarts.get(name, 0) + 1
            child.ready_file.unlink(missing_ok=True)  # the first one's
            self._release(child)
            self.sup.wait_ready(child, ready_timeout=self.ready_timeout)
            self.children[name] = child
            self.restart_wall[name] = time.monotonic() - t0
            log.info("%s restarted (ready %.2f s after its release)", name, self.restart_wall[name])
        elif f.kind == "babble":
            babbler = self.babblers.get(id(f))
            if babbler is not None:
                self.sup.stop_one(babbler)
                self._forget(babbler)
        elif f.kind in MACHINE_KINDS:
            self._machine(f, start=False)

    # ------------------------------------------------------------------ the machine's
    def _machine(self, f: Any, *, start: bool) -> None:
        """A machine fault's start or end; a failure is the run's error, not a crash."""
        try:
            getattr(self, f"_{f.kind}")(f, start)
        except (OSError, HilError) as exc:
            what = f"{f.label()} ({'start' if start else 'end'}): {exc}"
            log.error("hil up could not inject %s", what)
            self.errors.append(what)

    def _clock_step(self, f: Any, start: bool) -> None:
        if start:
            machine_faults.step_clock(f.step_s)
            self._in.add(id(f))
            log.warning("wall clock stepped by %+g s", f.step_s)
        elif id(f) in self._in:
            self._in.discard(id(f))
            machine_faults.step_clock(-f.step_s)
            log.warning("wall clock stepped back by %+g s", -f.step_s)

    def _iface_down(self, f: Any, start: bool) -> None:
        if start:
            machine_faults.set_link(self.channel, up=False)
            self._in.add(id(f))
        elif id(f) in self._in:
            self._in.discard(id(f))
            machine_faults.set_link(self.channel, up=True)

    def _disk_full(self, f: Any, start: bool) -> None:
        if start:
            if self.args.record is None:
                raise HilError("disk_full without --record: nothing to fill")
            filler = machine_faults.Filler(self.args.record.resolve(), f.max_free_MB)
            self._fillers[id(f)] = filler
            try:
                filler.fill()
            finally:
                self.disk_full.append(
                    {
                        "label": f.label(),
                        "filler": str(filler.path),
                        "filled_MB": filler.written / machine_faults.MB,
                    }
                )
            log.warning(
                "%s: filled with %.1f MB: full",
                filler.path.parent,
                filler.written / machine_faults.MB,
            )
            # The recorder holds up to its flush period in memory: it writes now, so
            # that the full disk is met within the fault's window.
            rec = self.children.get("recorder")
            if rec is not None and rec.proc is not None and rec.returncode is None:
                rec.proc.send_signal(signal.SIGUSR2)
        elif id(f) in self._fillers:
            self._fillers.pop(id(f)).remove()

    def _kill_up(self, f: Any, start: bool) -> None:
        if start:
            self.events.close()  # flushed already: every entry is on disk
            log.warning("hil up SIGKILLs itself: no report follows")
            os.kill(os.getpid(), signal.SIGKILL)

    def _second_rig(self, f: Any, start: bool) -> None:
        rig = self._rigs.get(id(f))
        if rig is None:
            return
        if start:
            rig.release()
        elif rig.result is None:
            self.second_rig.append(rig.finish())

    def _in_force(self, f: Any) -> bool:
        """Whether machine fault ``f`` has started and not yet ended."""
        rig = self._rigs.get(id(f))
        return (
            id(f) in self._in
            or id(f) in self._fillers
            or (rig is not None and rig.t0 is not None and rig.result is None)
        )

    def _restore(self) -> None:
        """End the machine faults still in force (the run ended inside one): their
        ``end`` entries, then undone (the clock set back, the interface up, the filler
        deleted, the second rig judged and stopped)."""
        in_force = [f for f in self.schedule.faults if self._in_force(f)]
        if in_force:
            self._emit(in_force, "end", self.clock.fault_time(), self.clock.sim_time())
        for f in in_force:
            self._machine(f, start=False)
        for rig in self._rigs.values():
            if rig.result is None:  # never released: the run ended before its fault
                self.second_rig.append(rig.finish())

    def _forget(self, child: Child) -> None:
        if child in self.sup.children:
            self.sup.children.remove(child)

    def absorb(self, dead: Child) -> bool:
        """True when ``dead`` ended on purpose (killed here, or a babbler done)."""
        if dead in self.killed or dead.name.startswith("babble-"):
            self._forget(dead)
            return True
        return False

    def close(self) -> None:
        self._restore()
        self.events.close()
        for child in [*self.babblers.values(), *(c for cs in self.standby.values() for c in cs)]:
            if child.returncode is None:
                self.sup.stop_one(child)
            self._forget(child)
        self.bus.shutdown()
        if self.tel is not None:
            self.tel.close()

    def report(self) -> dict[str, object]:
        out: dict[str, object] = {
            "injected": self.injected,
            "restarts": self.restarts,
            "restart_wall_s": self.restart_wall,
            "errors": self.errors,
        }
        bab: dict[str, Any] = {}
        for child in self.babblers.values():
            if child.summary_file.exists():
                bab[child.name] = json.loads(child.summary_file.read_text())
        if bab:
            out["babble"] = bab
        if self.second_rig:
            out["second_rig"] = self.second_rig
        if self.disk_full:
            out["disk_full"] = self.disk_full
        return out


class _Replacement(Child):
    """A daemon's replacement for a restart fault: same name and argv (so the same ready
    and summary files), its own log ``<name>.<n + 1>.log``."""

    def __init__(self, name: str, argv: list[str], run_dir: Path, *, n: int) -> None:
        super().__init__(name, argv, run_dir)
        self.n = n

    @property
    def log_file(self) -> Path:
        return self.run_dir / f"{self.name}.{self.n + 1}.log"


class _SecondRig:
    """A second ``hil emulator`` on the rig's channel (``second_rig``), expected to refuse
    (another plant broadcasts).  Started on standby when the rig starts, released at the
    fault's start.  Not a child of the supervisor, so its end is not the run's; it dies
    with ``hil up`` (the parent-death signal)."""

    def __init__(self, name: str, argv: list[str], run_dir: Path, ready_file: Path) -> None:
        self.name = name
        self.log_file = run_dir / f"{name}.log"
        self.standby = standby_file(ready_file)
        self.standby.unlink(missing_ok=True)
        with self.log_file.open("wb") as fh:
            self.proc = subprocess.Popen(
                argv,
                stdout=fh,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
                preexec_fn=preexec(signal.SIGTERM),
            )
        self.t0: float | None = None  # monotonic, its release
        self.rc: int | None = None
        self.wall_s: float | None = None
        self.result: dict[str, object] | None = None
        self._pending = False
        log.info("second rig on standby (pid %d): %s", self.proc.pid, " ".join(argv))

    def release(self) -> None:
        """SIGUSR1 once it is on standby (now, or at a later :meth:`poll`)."""
        self._pending = True
        self.poll()

    def poll(self) -> None:
        if self._pending and self.rc is None and self.standby.exists():
            self._pending = False
            self.t0 = time.monotonic()
            self.proc.send_signal(signal.SIGUSR1)
            log.warning("second rig released (pid %d)", self.proc.pid)
        if self.rc is None and (rc := self.proc.poll()) is not None:
            self.rc = rc
            if self.t0 is not None:
                self.wall_s = time.monotonic() - self.t0
            log.info("second rig exited with status %d after %s s", rc, self.wall_s)

    def finish(self) -> dict[str, object]:
        """Its outcome; still running at the fault's end: not refused, stopped now."""
        self.poll()
        message = machine_faults.error_line(self.log_file)
        # Refused as the emulator refuses a bus another plant is on (a BusError), not
        # some other failure of its start.
        refused = self.rc == EXIT_ERROR and "another plant is broadcasting" in message
        if self.rc is None:
            if self.t0 is not None:
                log.error("the second rig is still running at the fault's end: not refused")
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.result = {
            "refused": refused,
            "rc": self.rc,
            "message": message,
            "wall_s": self.wall_s,
            "released": self.t0 is not None,
            # Off standby at all: on a CPU the SCHED_FIFO daemons saturate it may not be.
            "woke": "SIGUSR1: starting" in self.log_file.read_text(errors="replace"),
            "log": str(self.log_file),
        }
        return self.result
