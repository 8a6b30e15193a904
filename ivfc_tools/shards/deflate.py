"""zlib-format (RFC 1950) compression for the EXR and PNG writers, from pinned Python wheels only, so that a
render writes the same bytes on every machine that installed the same wheels (``setup.cfg`` pins them).

* :func:`compress` (PNG rows): libdeflate level 1 through the ``deflate`` wheel (which bundles its own
  libdeflate build, portable C: the same bytes on any CPU); on 256² RGB crops 2.3x faster than Python's zlib
  level 1 and 5% smaller (bench/compress_bench.py). Python's zlib when the wheel is missing.
* :func:`compress_maps` (EXR blocks of float maps): zlib-ng (the ``zlib-ng`` wheel) level 1 with the RLE
  strategy (matches are runs: the maps' background and the masks): 1.6x faster than libdeflate level 1 on the
  sample EXRs at the same size; on PNG rows it is slower and zlib-ng's level 1 50% larger, hence the split.
  Falls back to :func:`compress` without the wheel.

The output is a valid zlib stream either way (any inflater reads it), but the compressed bytes depend on the
compressor: :func:`implementation` names both (with the wheel versions); the render records it per shard and
refuses to mix shards of different compressors in one output.
"""
from __future__ import annotations

import os
import zlib

import numpy as np

LEVEL = 1
"""Compression level of every EXR chunk and PNG IDAT (fast; higher levels gain ~5% size at 2-6x the time)."""


def _load_deflate():
    if os.environ.get("IVFC_NO_LIBDEFLATE"):
        return None
    try:
        import deflate
    except ImportError:
        return None
    return deflate


def _load_zlib_ng():
    if os.environ.get("IVFC_NO_ZLIB_NG"):
        return None
    try:
        from zlib_ng import zlib_ng
    except ImportError:
        return None
    return zlib_ng


def _wheel_version(dist: str) -> str:
    import importlib.metadata as md

    try:
        return md.version(dist)
    except md.PackageNotFoundError:
        return "?"


_LIB = _load_deflate()
_ZNG = _load_zlib_ng()


def implementation() -> str:
    """Which compressors this process uses, with versions (recorded per shard: the bytes depend on them)."""
    png = (f"libdeflate (deflate wheel {_wheel_version('deflate')})" if _LIB is not None
           else f"zlib {zlib.ZLIB_RUNTIME_VERSION}")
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
    if isinstance(data, np.ndarray):
        data = memoryview(np.ascontiguousarray(data)).cast("B")
    if _LIB is None:
        return zlib.compress(data, level)
    return _LIB.zlib_compress(data, level)
