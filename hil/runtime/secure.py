"""The privileged frames at a daemon's and at ``hil send``'s end: the key file, the
receive gate and the signer.

:func:`read_key` reads the AES-128 key and refuses a file that someone else could
read or replace.  :class:`PrivilegedRx` is what a daemon takes its privileged frames
from instead of the listener: the newest one it accepted, by the rig's
``[security]`` mode (:mod:`hil.config.security`), every other one rejected and
counted by kind (:class:`~hil.protocol.secoc.AuthVerdict`).  :class:`Signer` gives
``hil send`` the authenticator frame for each payload frame it sends.
"""

from __future__ import annotations

import logging
import os
import stat
from collections.abc import Callable, Iterable
from pathlib import Path

from hil.config.security import SecuritySection
from hil.errors import ConfigError
from hil.protocol.codec import Codec
from hil.protocol.secoc import (
    SIG_FRESHNESS,
    SIG_LINK,
    SIG_MAC,
    AuthVerdict,
    FreshnessCounter,
    Mac,
    SecOCParams,
    SecuredRx,
    parse_key,
    read_secoc,
    sign,
)
from hil.runtime.bus import Received

log = logging.getLogger(__name__)


def read_key(path: str | Path) -> bytes:
    """The key in ``path``: a regular file owned by this user (or root) that no group
    or other user may read or write; otherwise a ConfigError naming the file."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except FileNotFoundError:
        raise ConfigError(f"{p}: key file not found") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot open the key file: {exc.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"{p}: the key file is not a regular file")
        if st.st_mode & 0o077:
            raise ConfigError(
                f"{p}: key file mode {stat.S_IMODE(st.st_mode):04o} lets group or others "
                f"read or write it: chmod 600 {p}"
            )
        if st.st_uid not in (os.geteuid(), 0):
            raise ConfigError(
                f"{p}: key file owned by uid {st.st_uid}, not by this user ({os.geteuid()}) or root"
            )
        data = os.read(fd, 4096)
    finally:
        os.close(fd)
    return parse_key(data, str(p))


def secured_pdus(codec: Codec) -> dict[str, SecOCParams]:
    """The DBC's secured PDUs: payload frame name -> its SecOC parameters."""
    return read_secoc(codec.database, str(codec.dbc_path))


class _Counts:
    """Counts by verdict, a warning at the 1st, 10th, 100th... reject of each kind."""

    def __init__(self, name: str, owner: str) -> None:
        self.name, self.owner = name, owner
        self.by_kind: dict[str, int] = {}

    def add(self, v: AuthVerdict, why: str = "") -> None:
        n = self.by_kind[v.value] = self.by_kind.get(v.value, 0) + 1
        if not v.accepted and (n in (1, 10, 100, 1000) or n % 10000 == 0):
            log.warning(
                "%s: %s frame rejected (%s, %d so far)%s",
                self.owner,
                self.name,
                v.value,
                n,
                f": {why}" if why else "",
            )


class PrivilegedRx:
    """A daemon's privileged frames, through the rig's ``[security]``.

    ``get(frame, now)`` once per cycle after the node's drain: the newest accepted
    frame of that name (a :class:`~hil.runtime.bus.Received`, kept until a newer one
    is accepted), or None.  ``latest(name)`` and ``arrived(rec, now)`` are the node's
    (:class:`hil.runtime.node.Node`); ``wall()`` the daemon's wall clock.
    """

    def __init__(
        self,
        owner: str,
        frames: Iterable[str],
        *,
        codec: Codec,
        security: SecuritySection,
        latest: Callable[[str], Received | None],
        arrived: Callable[[Received, float], float],
        wall: Callable[[], float],
    ) -> None:
        self.owner = owner
        self.mode = security.mode
        self._latest, self._arrived, self._wall = latest, arrived, wall
        pdus = secured_pdus(codec)
        names = tuple(frames)
        for n in names:
            if n not in pdus:
                raise ConfigError(
                    f"{codec.dbc_path}: frame {n} has no authenticator frame "
                    "(a message with SecOC_AuthenticPdu " + repr(n) + ")"
                )
        self.params = {n: pdus[n] for n in names}
        key = read_key(security.key_file) if security.key_file is not None else None
        self._rx: dict[str, SecuredRx[Received]] = {}
        if key is not None:
            for n in names:
                self._rx[n] = SecuredRx(
                    Mac(key, pdus[n]),
                    window_s=security.freshness_window_s,
                    wait_s=security.authenticator_wait_s,
                )
        self._seen: dict[str, float | None] = dict.fromkeys(names)
        self._seen_auth: dict[str, float | None] = dict.fromkeys(names)
        self._accepted: dict[str, Received | None] = dict.fromkeys(names)
        self.counts = {n: _Counts(n, owner) for n in names}

    def describe(self) -> str:
        """One line for the daemon's start-up log."""
        frames = ", ".join(self.params)
        if self.mode == "authenticated":
            return f"privileged frames ({frames}) taken only with a valid authenticator"
        if self.mode == "unauthenticated":
            return (
                f"privileged frames ({frames}) taken WITHOUT authentication "
                "(security.allow_unauthenticated: a lab bench)"
            )
        return (
            f"privileged frames ({frames}) refused: no security.key_file, and "
            "security.allow_unauthenticated is false"
        )

    def get(self, frame: str, now: float) -> Received | None:
        """The newest accepted ``frame`` after this cycle's drain (see the class)."""
        rec = self._latest(frame)
        rx = self._rx.get(frame)
        counts = self.counts[frame]
        if rec is not None and rec.rx_time != self._seen[frame]:
            self._seen[frame] = rec.rx_time
            if self.mode == "unauthenticated":
                counts.add(AuthVerdict.UNAUTHENTICATED)
                self._accepted[frame] = rec
            elif rx is None:
                counts.add(AuthVerdict.REFUSED, "privileged frames are off")
            else:
                dropped = rx.payload(rec, rec.frame.raw, rec.frame.counter, self._arrived(rec, now))
                if dropped is not None:
                    counts.add(dropped, "a newer payload came before its authenticator")
        if rx is not None:
            auth = self._latest(self.params[frame].auth)
            if auth is not None and auth.rx_time != self._seen_auth[frame]:
                self._seen_auth[frame] = auth.rx_time
                s = auth.frame.signals
                verdict, item = rx.authenticator(
                    int(s[SIG_LINK]),
                    int(s[SIG_FRESHNESS]),
                    int(s[SIG_MAC]),
                    self._arrived(auth, now),
                    self._wall(),
                )
                counts.add(verdict)
                if item is not None:
                    self._accepted[frame] = item
            if (missing := rx.expire(now)) is not None:
                counts.add(missing, "no authenticator frame followed it")
        return self._accepted[frame]

    def summary(self) -> dict[str, object]:
        """The daemon summary's ``privileged`` entry: the mode and the counts by frame."""
        return {"mode": self.mode, **{n: dict(c.by_kind) for n, c in self.counts.items()}}

    @property
    def rejected(self) -> int:
        """Privileged frames rejected so far (every kind)."""
        return sum(
            v
            for c in self.counts.values()
            for k, v in c.by_kind.items()
            if not AuthVerdict(k).accepted
        )


class Signer:
    """``hil send``'s authenticator frames for one payload frame (one key)."""

    def __init__(self, key: bytes, params: SecOCParams) -> None:
        self.params = params
        self._mac = Mac(key, params)
        self._fresh = FreshnessCounter(params)

    @property
    def auth_frame(self) -> str:
        return self.params.auth

    def signals(self, pdu: bytes, wall: float) -> dict[str, int]:
        """The authenticator frame's signals for payload frame ``pdu`` sent at ``wall``."""
        return sign(self._mac, self._fresh, pdu, wall)
