"""The sensor noise of a sweep: counter-based standard normals, one pair per (variant, sample).

The noise a variant's controller reads at sample i is a pure function of (seed, the
variant's index in the whole sweep, i): a SplitMix64 hash of the three picks two
entries (one per kiln) of :data:`TABLE`, 65,536 standard normals made once by
Box-Muller.  No generator state is carried, so a variant sees the same noise
whichever block, worker or engine runs it; the compiled loop
(:mod:`hil.analysis.compiled`) computes the same integers and reads the same table,
so its noise is bit for bit numpy's (no libm call in the loop).  Pure: no I/O.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Arr = NDArray[np.float64]
U64 = NDArray[np.uint64]

GOLDEN = np.uint64(0x9E3779B97F4A7C15)
M1 = np.uint64(0xBF58476D1CE4E5B9)
M2 = np.uint64(0x94D049BB133111EB)
S30, S27, S31, S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
#: 2**-53: a 53-bit integer times this is a double in [0, 1).
UNIT = 1.0 / 9007199254740992.0
TWO_PI = 6.283185307179586


def mix64(z: U64) -> U64:
    """The SplitMix64 finaliser (wrapping uint64 arithmetic)."""
    z = (z ^ (z >> S30)) * M1
    z = (z ^ (z >> S27)) * M2
    return z ^ (z >> S31)


def stream_keys(seed: int, ids: NDArray[np.int64]) -> U64:
    """The per-variant key: hash of the sweep's seed and each variant's global index."""
    with np.errstate(over="ignore"):
        s = mix64(np.asarray([seed], dtype=np.int64).astype(np.uint64) + GOLDEN)
        return mix64(s ^ (np.asarray(ids, dtype=np.int64).astype(np.uint64) * GOLDEN + GOLDEN))


def _table(bits: int = 16) -> Arr:
    """2**bits standard normals: Box-Muller on hashed uniforms (made once, at import)."""
    k = np.arange(1 << (bits - 1), dtype=np.uint64)
    with np.errstate(over="ignore"):
        h = mix64(k * GOLDEN + M1)
        g = mix64(h + GOLDEN)
    u1 = ((h >> S11).astype(np.float64) + 1.0) * UNIT  # (0, 1]: log is finite
    u2 = (g >> S11).astype(np.float64) * UNIT
    r = np.sqrt(-2.0 * np.log(u1))
    a = TWO_PI * u2
    return np.concatenate([r * np.cos(a), r * np.sin(a)])


#: The standard normals the noise is drawn from (65,536; mean ~0, sd ~1).
TABLE = _table()
S48, S32, LOW16 = np.uint64(48), np.uint64(32), np.uint64(0xFFFF)


def normal_pairs(keys: U64, i: int) -> tuple[Arr, Arr]:
    """Two standard normals per key at sample i (two entries of :data:`TABLE`)."""
    with np.errstate(over="ignore"):
        h = mix64(keys ^ (np.uint64(i) * M2 + GOLDEN))
    return TABLE[(h >> S48).astype(np.intp)], TABLE[((h >> S32) & LOW16).astype(np.intp)]
