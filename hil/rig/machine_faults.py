"""The machine's faults that ``hil up`` injects itself (the I/O; :mod:`hil.rig.injector`
times them): the wall clock stepped, the CAN interface down, the recording's filesystem
full, a second emulator on the same bus.

Each is checked before anything starts (:func:`check`): a fault that would move this
host's clock or fill a real disk is refused there, with what to do instead.
"""

from __future__ import annotations

import errno
import os
import shutil
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from hil.errors import ConfigError, HilError

MB = 1 << 20


def check(faults: Iterable[Any], *, record: Path | None, guest: bool) -> None:
    """Refuse, before anything starts, a machine fault this run cannot take: a
    ``clock_step`` outside the sandbox's guest (it moves the host's clock) unless it says
    ``host=true``; a ``clock_step`` or ``iface_down`` without root; a ``disk_full``
    without ``--record`` or on a filesystem with more than its ``max_free_MB`` free."""
    for f in faults:
        where = f"--fault {f.label()!r}"
        if f.kind == "clock_step" and not guest and not f.host:
            raise ConfigError(
                f"{where}: clock_step moves this host's wall clock (every program on it sees "
                "the step): it runs only inside the sandbox (hil up --bus sandbox), or with "
                "host=true"
            )
        if f.kind in ("clock_step", "iface_down") and os.geteuid() != 0:
            need = "CAP_SYS_TIME" if f.kind == "clock_step" else "CAP_NET_ADMIN"
            raise ConfigError(f"{where}: needs root ({need}): run it in the sandbox")
        if f.kind == "disk_full":
            if record is None:
                raise ConfigError(
                    f"{where}: disk_full fills the recording's filesystem: give --record"
                )
            free = free_mb(record.parent)
            if free > f.max_free_MB:
                raise ConfigError(
                    f"{where}: the filesystem of {record.parent} has {free:.0f} MB free, more "
                    f"than max_free_MB={f.max_free_MB:g}: disk_full fills only a small one made "
                    f"for the test (`mount -t tmpfs -o size=16m tmpfs DIR`, --record DIR/F.rrd)"
                )


def free_mb(path: Path) -> float:
    """MB free on the filesystem holding ``path`` (its nearest existing parent)."""
    p = path.resolve()
    while not p.exists():
        p = p.parent
    return shutil.disk_usage(p).free / MB


# --------------------------------------------------------------------------- clock


def step_clock(step_s: float) -> None:
    """Step CLOCK_REALTIME by ``step_s`` (CAP_SYS_TIME); CLOCK_MONOTONIC does not move."""
    time.clock_settime(time.CLOCK_REALTIME, time.time() + step_s)


# --------------------------------------------------------------------------- interface


#: linux/sockios.h and linux/if.h: an interface's flags read and set; the up flag.
SIOCGIFFLAGS, SIOCSIFFLAGS, IFF_UP = 0x8913, 0x8914, 0x1


def set_link(channel: str, *, up: bool) -> None:
    """``ip link set CHANNEL up|down``, done as ``ip`` does it but in this process (an
    ioctl on any socket, CAP_NET_ADMIN): no fork of a large process, which takes
    seconds on the sandbox's emulated CPU.  HilError naming the interface on failure."""
    import fcntl
    import socket
    import struct

    name = channel.encode()
    if not 0 < len(name) < 16:
        raise HilError(f"interface {channel!r}: not a network interface name")
    what = f"ip link set {channel} {'up' if up else 'down'}"
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
            got = fcntl.ioctl(sock, SIOCGIFFLAGS, struct.pack("16sH22x", name, 0))
            flags = struct.unpack("16sH22x", got)[1]
            flags = flags | IFF_UP if up else flags & ~IFF_UP
            fcntl.ioctl(sock, SIOCSIFFLAGS, struct.pack("16sH22x", name, flags))
    except OSError as exc:
        raise HilError(f"{what}: {exc.strerror or exc}") from None


# --------------------------------------------------------------------------- disk


class Filler:
    """A file beside the recording that fills its filesystem (``disk_full``)."""

    def __init__(self, record: Path, max_free_mb: float) -> None:
        self.path = record.parent / f".{record.name}.filler"
        self.max_free_mb = max_free_mb
        self.written = 0

    def fill(self) -> int:
        """Write until ENOSPC; bytes written.  HilError, nothing written, when the
        filesystem has more than ``max_free_mb`` free (never a real disk)."""
        free = free_mb(self.path.parent)
        if free > self.max_free_mb:
            raise HilError(
                f"disk_full: {self.path.parent} has {free:.0f} MB free, more than "
                f"max_free_MB={self.max_free_mb:g}: not filled"
            )
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            # The bulk allocated in the kernel (fast on the guest's emulated CPU: no data
            # copied through write), the rest written until the last byte is gone.
            st = os.statvfs(self.path.parent)
            size = st.f_bavail * st.f_frsize
            while size >= MB:
                try:
                    os.posix_fallocate(fd, 0, size)
                    self.written = size
                    break
                except OSError as exc:
                    if exc.errno not in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
                        if exc.errno in (errno.EOPNOTSUPP, errno.EINVAL):
                            break  # no fallocate on this filesystem: written below
                        raise
                    size -= MB
            os.lseek(fd, self.written, os.SEEK_SET)
            for size in (MB, 64 << 10, 4096, 512, 1):
                block = bytes(size)
                while True:
                    try:
                        n = os.write(fd, block)
                    except OSError as exc:
                        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
                            break
                        raise
                    self.written += n
                    if n < size:
                        break
        finally:
            os.close(fd)
        return self.written

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)


# --------------------------------------------------------------------------- second rig


def error_line(log_file: Path) -> str:
    """The last ``error: ...`` line of a log (else its last line; '' for none)."""
    try:
        lines = [ln.strip() for ln in log_file.read_text(errors="replace").splitlines()]
    except OSError:
        return ""
    lines = [ln for ln in lines if ln]
    errors = [ln for ln in lines if ln.startswith("error:") or " error: " in ln]
    return (errors or lines or [""])[-1]


def second_rig_argv(emulator_argv: list[str], ready_file: Path) -> list[str]:
    """The running emulator's command line for a second one: the same scenario, speed,
    channel, faults and config; without its files (ready, summary, trace, events) and its
    telemetry (whose port the first one holds: a refusal must come from the bus); its own
    ready file, on standby (started ahead, released at the fault's start) and listening
    for another plant once released."""
    own = ("--ready-file", "--summary", "--trace", "--events")
    out: list[str] = []
    skip = False
    for a in emulator_argv:
        if skip:
            skip = False
            continue
        if a in own:
            skip = True
            continue
        if a.split("=", 1)[0] in own or a in ("--standby", "--live", "--listen-first"):
            continue
        out.append(a)
    return [
        *out,
        "--no-telemetry",
        "--ready-file",
        str(ready_file),
        "--standby",
        "--listen-first",
    ]
