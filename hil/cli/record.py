"""``hil record``: record a rig's telemetry into an .rrd file (optionally watch it live)."""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path
from types import FrameType
from typing import Any
from urllib.parse import quote

from hil.cli._options import add_events_option, add_nice_option
from hil.cli._zenoh import add_zenoh_option
from hil.errors import EXIT_FAILED, EXIT_OK
from hil.recording.rrd import commit_recording, partial_path, rerun_cli
from hil.runtime.process import lower_priority

log = logging.getLogger(__name__)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "record", help="record telemetry into an .rrd file", description=__doc__
    )
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="FILE.rrd",
        help="recording to write (overwritten)",
    )
    p.add_argument(
        "--live",
        action="store_true",
        help="also show it live: native viewer with a display, else a web viewer "
        "on 127.0.0.1 (URL printed)",
    )
    p.add_argument("--rig", default=None, help="rig name (default: kiln)")
    add_zenoh_option(p)
    p.add_argument(
        "--ready-file",
        type=Path,
        default=None,
        metavar="PATH",
        help="write this file once subscribed (removed on exit)",
    )
    p.add_argument(
        "--flush-s",
        type=_positive,
        default=None,
        metavar="S",
        help="write each entity's samples at least every S wall seconds (what a "
        "killed recorder loses; shorter: a larger file and faster-growing memory; "
        "default 30, 1 with --live)",
    )
    p.add_argument(
        "--no-footer",
        dest="footer",
        action="store_false",
        help="no footer (rerun's index of every chunk) at the end of the file: "
        "the recorder's memory stays flat over hours instead of growing with the "
        "chunks written; `rerun rrd optimize` adds one later",
    )
    add_nice_option(p)
    add_events_option(
        p,
        what="the recorder's counts at exit (the 'recorder' event) and publishers joining, leaving",
    )
    p.add_argument(
        "--standby",
        action="store_true",
        help="load everything, then wait for SIGUSR1 before opening the Zenoh "
        "session and the file (a warm replacement for a recorder that is killed: "
        "its Python start-up is seconds on a busy machine)",
    )
    p.set_defaults(func=run)


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"not a positive number of seconds: {text!r}")
    return v


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class LiveViewer:
    """A gRPC server sink on loopback plus a viewer process connected to it.

    The recording streams to its own server (``sink``), so a viewer closed or
    killed mid-run costs nothing; the viewer is native when a display exists,
    else a web viewer served on 127.0.0.1 (``url``).
    """

    def __init__(self) -> None:
        import rerun as rr

        from hil.errors import HilError

        grpc = _free_port()
        self.sink: Any = rr.GrpcServerSink(bind_ip="127.0.0.1", port=grpc)
        proxy = f"rerun+http://127.0.0.1:{grpc}/proxy"
        args = [rerun_cli(), "--bind", "127.0.0.1"]
        self.url: str | None = None
        if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
            args += ["--port", str(_free_port())]
        else:
            web = _free_port()
            args += ["--serve-web", "--web-viewer-port", str(web)]
            self.url = f"http://127.0.0.1:{web}/?url={quote(proxy, safe='')}"
        try:
            # Own session: a Ctrl-C in the terminal reaches the recorder only; it stops the
            # web server itself (which also dies with a killed recorder), and a native
            # window stays open for the user.
            from hil.runtime.pdeath import preexec

            self.proc = subprocess.Popen(
                [*args, proxy],
                stdin=subprocess.DEVNULL,
                start_new_session=True,
                preexec_fn=preexec() if self.url is not None else None,
            )
        except OSError as exc:
            raise HilError(f"cannot start the rerun viewer ({args[0]}): {exc}") from exc
        if self.url is not None:
            self._wait_listening(web)

    def _wait_listening(self, port: int, timeout: float = 10.0) -> None:
        from hil.errors import HilError

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise HilError(f"the rerun viewer exited with status {self.proc.returncode}")
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                return
            except OSError:
                time.sleep(0.1)
        self.close()
        raise HilError(f"the rerun viewer did not listen on 127.0.0.1:{port}")

    def close(self) -> None:
        """Stop a web server; a native viewer window stays open for the user."""
        if self.url is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()


def run(args: argparse.Namespace) -> int:
    lower_priority(args.nice, "recorder")  # first: threads started later inherit it
    parent = os.getppid()  # hil up, whose death (the parent-death signal) aborts the run
    from hil.recording.allocator import purge_freed_pages

    purge_freed_pages()  # before rerun is loaded: its allocator reads it once
    from hil.recording.layout import warm_up
    from hil.recording.run import DEFAULT_FLUSH_S, LIVE_FLUSH_S, open_recording, run_recorder
    from hil.runtime.events import EventLog
    from hil.telemetry.keys import DEFAULT_RIG
    from hil.telemetry.session import open_session

    stop, hurry = threading.Event(), threading.Event()
    signalled: list[int] = []

    def later(event: threading.Event) -> None:
        # Set from a thread of its own: this handler runs in the main thread, which may
        # be inside stop.wait() holding the Event's lock (set() here would deadlock).
        threading.Thread(target=event.set, name="on-signal", daemon=True).start()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        if stop.is_set() or signalled:  # the second one: no more waiting for late samples
            log.info("recorder: %s again, finishing now", signal.Signals(signum).name)
            later(hurry)
            return
        signalled.append(signum)
        if os.getppid() != parent:  # hil up died: nobody waits for late samples
            log.info(
                "recorder: %s, its supervisor gone: finishing now", signal.Signals(signum).name
            )
            later(hurry)
        log.info("recorder: %s, finishing the recording", signal.Signals(signum).name)
        later(stop)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    # SIGUSR2: write what is held now, not at the next flush (hil up's disk_full fault
    # meets the full disk within its window).
    write_now = threading.Event()
    signal.signal(signal.SIGUSR2, lambda _s, _f: later(write_now))

    rig = args.rig or DEFAULT_RIG
    ready_file: Path | None = args.ready_file

    def ready() -> None:
        if ready_file is not None:
            tmp = ready_file.with_name(ready_file.name + ".tmp")
            tmp.write_text(f"{os.getpid()}\n")
            tmp.replace(ready_file)

    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.standby:  # hil.recording.run (rerun, zenoh) is imported by now: the costly part
        from hil.cli._daemon import standby

        warm_up()
        if not standby(args, stop.is_set):
            return 0
    session = open_session(args.zenoh, role="record")
    events = EventLog(args.events, source="recorder")
    viewer: LiveViewer | None = None
    try:
        if args.live:
            viewer = LiveViewer()
            if viewer.url:
                print(f"live web viewer: {viewer.url}", flush=True)
        args.out.unlink(missing_ok=True)  # an earlier run's file is not this run's
        rec = open_recording(
            partial_path(args.out),
            footer=args.footer,
            extra_sinks=[viewer.sink] if viewer else [],
        )
        flush_s = args.flush_s or (LIVE_FLUSH_S if args.live else DEFAULT_FLUSH_S)
        stats = run_recorder(
            session,
            rec=rec,
            rig=rig,
            stop=stop,
            on_ready=ready,
            flush_s=flush_s,
            hurry=hurry,
            events=events,
            write_now=write_now,
        )
    finally:
        events.close()
        session.close()
        if viewer is not None:
            viewer.close()
        if ready_file is not None:
            ready_file.unlink(missing_ok=True)
    from hil.runtime.pdeath import pdeath_signal

    if pdeath_signal() and os.getppid() != parent:
        log.error(
            "recorder: its supervisor (pid %d) died: the run did not end, the recording stays %s",
            parent,
            partial_path(args.out),
        )
        return EXIT_FAILED
    committed, why = commit_recording(args.out, footer=args.footer)
    if not committed:
        log.error("recorder: %s", why)
        return EXIT_FAILED
    log.info("recorder: wrote %s", args.out)
    return EXIT_FAILED if (stats.lost or stats.overflow or stats.sink_errors) else EXIT_OK
