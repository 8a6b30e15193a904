"""zlib-format (RFC 1950) compression for the EXR and PNG writers, via libdeflate when the system has it.

libdeflate (``libdeflate.so.0``, loaded with ctypes; Debian/Ubuntu package ``libdeflate0``, also what OpenEXR
itself uses) compresses these maps 2.5-3x faster than Python's zlib at level 1 and a little smaller. Without it,
Python's zlib is used: the output is a valid zlib stream either way (any inflater reads it), but the compressed
bytes differ, so a render's shard sha256 is reproducible only with the same :data:`IMPLEMENTATION`.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import zlib

import numpy as np

LEVEL = 1
"""Compression level of every EXR chunk and PNG IDAT (fast; higher levels gain ~5% size at 2-6x the time)."""


def _load_libdeflate():
    if os.environ.get("IVFC_NO_LIBDEFLATE"):
        return None
    for name in ("libdeflate.so.0", ctypes.util.find_library("deflate")):
        if not name:
            continue
        try:
            lib = ctypes.CDLL(name)
            lib.libdeflate_alloc_compressor.restype = ctypes.c_void_p
            lib.libdeflate_alloc_compressor.argtypes = [ctypes.c_int]
            lib.libdeflate_zlib_compress.restype = ctypes.c_size_t
            lib.libdeflate_zlib_compress.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t,
                                                     ctypes.c_void_p, ctypes.c_size_t]
            lib.libdeflate_zlib_compress_bound.restype = ctypes.c_size_t
            lib.libdeflate_zlib_compress_bound.argtypes = [ctypes.c_void_p, ctypes.c_size_t]
            return lib
        except (OSError, AttributeError):
            continue
    return None


_LIB = _load_libdeflate()
_COMPRESSORS: dict[int, int] = {}
IMPLEMENTATION = "libdeflate" if _LIB is not None else f"zlib {zlib.ZLIB_RUNTIME_VERSION}"
"""Which compressor this process uses (recorded in the render manifest)."""


def compress(data, level: int = LEVEL) -> bytes:
    """zlib stream of ``data`` (bytes or a C-contiguous numpy array, compressed as its raw bytes)."""
    if _LIB is None:
        return zlib.compress(data if isinstance(data, (bytes, bytearray)) else memoryview(data).cast("B"), level)
    comp = _COMPRESSORS.get(level)
    if comp is None:
        comp = _COMPRESSORS[level] = _LIB.libdeflate_alloc_compressor(level)
        if not comp:
            raise MemoryError("libdeflate_alloc_compressor failed")
    if isinstance(data, np.ndarray):
        if not data.flags.c_contiguous:
            data = np.ascontiguousarray(data)
        src, n = data.ctypes.data, data.nbytes
    else:
        data = bytes(data)
        src, n = ctypes.cast(ctypes.c_char_p(data), ctypes.c_void_p), len(data)
    bound = _LIB.libdeflate_zlib_compress_bound(comp, n)
    out = ctypes.create_string_buffer(bound)
    got = _LIB.libdeflate_zlib_compress(comp, src, n, out, bound)
    if got == 0:
        raise RuntimeError("libdeflate_zlib_compress failed (output bound too small)")
    return ctypes.string_at(out, got)
