"""zlib-format (RFC 1950) compression for the EXR and PNG writers: the fastest compressor for each kind of data.

* :func:`compress` (PNG rows): libdeflate (``libdeflate.so.0``, loaded with ctypes; Debian/Ubuntu package
  ``libdeflate0``, also what OpenEXR itself uses), 2.5-3x faster than Python's zlib at level 1 and a little
  smaller; Python's zlib if the system lacks it.
* :func:`compress_maps` (EXR blocks of float maps): zlib-ng (the ``zlib-ng`` wheel) level 1 with the RLE
  strategy (matches are runs: the maps' background and the masks): 1.6x faster than libdeflate level 1 on the
  sample EXRs at the same size (1.8 vs 2.9 ms a sample, 146 kB); on PNG rows it is slower and zlib-ng's
  default level 1 50% larger, hence the split. Falls back to :func:`compress` without the wheel.

The output is a valid zlib stream either way (any inflater reads it), but the compressed bytes depend on the
compressor, so a render's shard sha256 is reproducible only with the same :func:`implementation`.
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


def _load_zlib_ng():
    if os.environ.get("IVFC_NO_ZLIB_NG"):
        return None
    try:
        from zlib_ng import zlib_ng
    except ImportError:
        return None
    return zlib_ng


_LIB = _load_libdeflate()
_ZNG = _load_zlib_ng()
_COMPRESSORS: dict[int, int] = {}


def implementation() -> str:
    """Which compressors this process uses (recorded in the render manifest: the bytes depend on them)."""
    png = "libdeflate" if _LIB is not None else f"zlib {zlib.ZLIB_RUNTIME_VERSION}"
    exr = f"zlib-ng {_ZNG.ZLIBNG_VERSION} rle" if _ZNG is not None else png
    return f"exr: {exr} level {LEVEL}; png: {png} level {LEVEL}"


def compress_maps(data, level: int = LEVEL) -> bytes:
    """zlib stream of an EXR block (bytes or a C-contiguous array): zlib-ng when installed, else :func:`compress`."""
    if _ZNG is None:
        return compress(data, level)
    if isinstance(data, np.ndarray) and not data.flags.c_contiguous:
        data = np.ascontiguousarray(data)
    c = _ZNG.compressobj(level, _ZNG.DEFLATED, 15, 8, _ZNG.Z_RLE)
    return c.compress(data) + c.flush()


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
