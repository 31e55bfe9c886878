"""The emulator's per-tick trace (``--trace``): flat in memory however long the run.

One float64 row per tick (:data:`KEYS`).  With a file, rows are spooled to
``FILE.part`` every :data:`CHUNK_ROWS` ticks and turned into the ``.npz`` at the
end (an hour at 100 Hz is 29 MB on disk, a few hundred kB in memory); without
one, they stay in memory (in-process tests).

Nothing is lost on an error: the ``.npz`` is written under a temporary name, synced and
renamed when complete, and the spool is removed only then.  A run that ends in an
exception (a full disk) keeps ``FILE.part``, every row spooled so far
(:func:`read_spool` reads it back).
"""

from __future__ import annotations

import contextlib
import logging
import os
from array import array
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

log = logging.getLogger("plant_emulator")

KEYS = ("t", "x1", "x2", "w1", "w2", "u1", "u2", "m1", "m2", "mode")
CHUNK_ROWS = 512  # one 40 kB write every 512 ticks


def read_spool(part: Path) -> dict[str, np.ndarray]:
    """The rows of a spool file a run left (whole rows only), one array per key."""
    data = np.fromfile(part, dtype=float)
    rows = data.size // len(KEYS)
    table = data[: rows * len(KEYS)].reshape(-1, len(KEYS))
    return {k: table[:, i].copy() for i, k in enumerate(KEYS)}


class Trace:
    def __init__(self, path: Path | None = None) -> None:
        self.path = path
        self._rows = array("d")
        self._part = None if path is None else path.with_name(path.name + ".part")
        self._fh = None if self._part is None else self._part.open("wb")
        self._saved = False

    def append(self, row: Sequence[float]) -> None:
        """One tick's values, in the order of :data:`KEYS`."""
        self._rows.extend(row)
        if self._fh is not None and len(self._rows) >= CHUNK_ROWS * len(KEYS):
            self._rows.tofile(self._fh)
            del self._rows[:]

    def arrays(self) -> dict[str, np.ndarray]:
        """Every row so far, one array per key."""
        data = np.frombuffer(self._rows, dtype=float)
        if self._fh is not None:
            self._fh.flush()
            assert self._part is not None
            data = np.concatenate([np.fromfile(self._part, dtype=float), data])
        table = data.reshape(-1, len(KEYS))
        return {k: table[:, i].copy() for i, k in enumerate(KEYS)}

    def items(self) -> Iterator[tuple[str, np.ndarray]]:
        return iter(self.arrays().items())

    def save(self, control_start: float | None) -> None:
        """Write the ``.npz`` (``control_start`` NaN when the plant was never controlled):
        to a temporary name, synced, then renamed; then remove the spool.  On an error
        the temporary file goes and the spool stays."""
        assert self.path is not None
        arrays = {
            "control_start": np.asarray(np.nan if control_start is None else control_start),
            **self.arrays(),
        }
        tmp = self.path.with_name(f"{self.path.name}.{os.getpid()}.tmp")
        try:
            with tmp.open("wb") as fh:
                np.savez(fh, allow_pickle=False, **arrays)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, self.path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        self._saved = True
        self.close()

    def close(self) -> None:
        """Close the spool; remove it only once the ``.npz`` is saved (after an error it
        stays, with what was spooled, and a log line says where)."""
        if self._fh is not None:
            fh, self._fh = self._fh, None
            assert self._part is not None
            if self._saved:
                fh.close()
                self._part.unlink(missing_ok=True)
                return
            try:  # what is still in memory, if the disk takes it
                self._rows.tofile(fh)
                del self._rows[:]
                fh.close()
            except OSError as exc:
                log.error("trace: the last rows could not be spooled: %s", exc)
                with contextlib.suppress(OSError):
                    fh.close()
            log.error("trace: not saved; the rows spooled so far are kept in %s", self._part)
