"""The C reference controller's shared library through ctypes, for the equivalence tests.

The structures mirror ``controller/embedded/law.h`` (their sizes are checked against the
library's own ``sizeof``); ``kh_out`` mirrors :class:`controller.law.kiln.ControlOutput`.
"""

from __future__ import annotations

import ctypes
from dataclasses import fields
from functools import cache

import numpy as np

from controller.law.kiln import ControlOutput
from hil.rig.embedded import Built, build


class Ramp(ctypes.Structure):
    _fields_ = [
        ("lo", ctypes.c_double),
        ("hi", ctypes.c_double),
        ("e_lo", ctypes.c_double),
        ("e_hi", ctypes.c_double),
        ("on", ctypes.c_int32),
        ("pad", ctypes.c_int32),
    ]


class Design(ctypes.Structure):
    _fields_ = [
        *((n, ctypes.c_double) for n in ("Tamb", "a1", "a2", "A", "B", "C", "cmin", "cmax")),
        ("eta", ctypes.c_double * 2),
        ("phi", ctypes.c_double * 2),
        ("sigma", Ramp),
        ("eps", Ramp),
        ("sigma_override", ctypes.c_double),
        ("command_limit_W", ctypes.c_double),
        ("bound", ctypes.c_int32),
        ("pad", ctypes.c_int32),
    ]


#: kh_out's doubles: the fields of ControlOutput, whose order the C struct keeps, but
#: the failing condition (an int and its value at the end of the struct).
OUT_FIELDS = tuple(f.name for f in fields(ControlOutput) if f.name != "failing")

#: kh_out as a numpy record (the library fills an array of them in one call).
OUT_DTYPE = np.dtype(
    [(n, np.float64) for n in OUT_FIELDS]
    + [("failing", np.int32), ("pad", np.int32), ("failing_value", np.float64)]
)


@cache
def built() -> Built:
    """The build in the user cache (built once, then found by its hash)."""
    return build()


@cache
def library() -> ctypes.CDLL:
    lib = ctypes.CDLL(str(built().library))
    lib.kh_sizeof_design.restype = ctypes.c_size_t
    lib.kh_sizeof_out.restype = ctypes.c_size_t
    assert lib.kh_sizeof_design() == ctypes.sizeof(Design)
    assert lib.kh_sizeof_out() == OUT_DTYPE.itemsize
    lib.kh_law_batch.argtypes = [
        ctypes.POINTER(Design),
        ctypes.c_void_p,
        ctypes.c_void_p,
        ctypes.c_void_p,
        ctypes.c_void_p,
        ctypes.c_int64,
    ]
    lib.kh_law_batch.restype = None
    lib.kh_e2e_seed.argtypes = [ctypes.c_uint16]
    lib.kh_e2e_seed.restype = ctypes.c_uint8
    lib.kh_e2e_crc.argtypes = [ctypes.c_uint8, ctypes.c_char_p]
    lib.kh_e2e_crc.restype = ctypes.c_uint8
    lib.kh_monitor_init.argtypes = [ctypes.c_void_p, ctypes.c_int32]
    lib.kh_monitor_check.argtypes = [ctypes.c_void_p, ctypes.c_int32, ctypes.c_void_p]
    lib.kh_monitor_check.restype = ctypes.c_int32
    lib.kh_sizeof_e2e_rx.restype = ctypes.c_size_t
    lib.kh_harness_e2e_init.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double]
    lib.kh_harness_e2e_state.argtypes = [ctypes.c_void_p]
    lib.kh_harness_e2e_state.restype = ctypes.c_int32
    lib.kh_e2e_rx_crc_error.argtypes = [ctypes.c_void_p]
    lib.kh_e2e_rx_no_new_data.argtypes = [ctypes.c_void_p]
    lib.kh_e2e_rx_no_new_data.restype = ctypes.c_int32
    lib.kh_e2e_rx_check.argtypes = [
        ctypes.c_void_p,
        ctypes.c_int32,
        ctypes.c_double,
        ctypes.c_void_p,
        ctypes.c_void_p,
    ]
    lib.kh_e2e_rx_check.restype = ctypes.c_int
    return lib


def law_batch(
    designs: list[Design], idx: np.ndarray, inputs: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The C law on every row of ``inputs`` (n x 6) with ``designs[idx[i]]``: (out, rc)."""
    lib = library()
    n = len(idx)
    arr = (Design * len(designs))(*designs)
    idx32 = np.ascontiguousarray(idx, dtype=np.int32)
    inp = np.ascontiguousarray(inputs, dtype=np.float64)
    out = np.zeros(n, dtype=OUT_DTYPE)
    rc = np.zeros(n, dtype=np.int32)
    lib.kh_law_batch(arr, idx32.ctypes.data, inp.ctypes.data, out.ctypes.data, rc.ctypes.data, n)
    return out, rc
