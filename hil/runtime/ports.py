"""Who holds a TCP port: the process named when a Zenoh endpoint is already taken.

A recorder left running by an earlier run (a ghost) keeps its fixed Zenoh port, and the
next ``hil record`` fails with "Address already in use".  :func:`port_holder` reads the
kernel's socket tables (``/proc/net/tcp``, ``tcp6``) and the processes' descriptors, so
that the error can say which process it is.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

_LISTEN = "0A"  # TCP_LISTEN in /proc/net/tcp's "st" column
#: The port in a Zenoh "address already in use" error: ``tcp/127.0.0.1:17447``.
_ENDPOINT_IN_USE = re.compile(r"tcp/\[?[^\s\]]*?\]?:(\d+)\b.*?[Aa]ddress already in use", re.S)


def listening_inodes(port: int, proc: Path = Path("/proc")) -> set[str]:
    """The socket inodes listening on TCP ``port`` (IPv4 and IPv6)."""
    found: set[str] = set()
    for table in ("tcp", "tcp6"):
        try:
            lines = (proc / "net" / table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            if len(cols) < 10 or cols[3] != _LISTEN:
                continue
            if int(cols[1].rsplit(":", 1)[1], 16) == port:
                found.add(cols[9])
    return found


def port_holder(port: int, proc: Path = Path("/proc")) -> str | None:
    """``pid N (command line)`` of the process listening on TCP ``port``, or None
    (nothing listens, or the holder is another user's and cannot be read)."""
    inodes = {f"socket:[{i}]" for i in listening_inodes(port, proc)}
    if not inodes:
        return None
    for entry in proc.iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fds = os.listdir(entry / "fd")
        except OSError:
            continue
        for fd in fds:
            try:
                target = os.readlink(entry / "fd" / fd)
            except OSError:
                continue
            if target in inodes:
                try:
                    raw = (entry / "cmdline").read_bytes()
                except OSError:
                    raw = b""
                cmd = raw.replace(b"\0", b" ").decode(errors="replace").strip()
                return f"pid {entry.name} ({cmd or '?'})"
    return None


def explain_in_use(message: str) -> str | None:
    """For an error saying a TCP endpoint is already in use: which process holds it."""
    m = _ENDPOINT_IN_USE.search(message)
    if m is None:
        return None
    port = int(m.group(1))
    holder = port_holder(port)
    if holder is None:
        return f"port {port} is taken (by a process this user cannot see)"
    return (
        f"port {port} is held by {holder}: a process of an earlier run still running? "
        "stop it, or give this one another endpoint"
    )
