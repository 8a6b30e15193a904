"""zlib-format (RFC 1950) compression for the EXR and PNG writers, from pinned Python wheels only, so that a
render writes the same bytes on every machine that installed the same wheels (``setup.cfg`` pins them).

:func:`compress` (EXR blocks and PNG rows): zlib-ng (the ``zlib-ng`` wheel) level 1 with the RLE strategy
(matches are runs at distance 1 only, no hash chains: the maps' background and masks, and the zero differences of
'Up'-filtered RGB rows). On the sample EXRs 1.6x faster than libdeflate level 1 at the same size; on the RGB crops
of REAL275/CAMERA25-layout frames 25-35% faster than libdeflate level 1 and 5-8% smaller (bench/compress_bench.py;
zlib-ng's default level-1 strategy is 50% larger). Without the wheel: libdeflate level 1 through the ``deflate``
wheel (which bundles its own libdeflate build, portable C), then Python's zlib.

The output is a valid zlib stream either way (any inflater reads it), but the compressed bytes depend on the
compressor: :func:`implementation` names it (with its version); the render records it per shard and
refuses to mix shards of different compressors in one output.
"""
from __future__ import annotations

import os
import zlib

import numpy as np

LEVEL = 1
"""Compression level of every EXR chunk and PNG IDAT (for the fallbacks; zlib-ng's RLE strategy has one speed)."""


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
    """Which compressor this process uses, with its version (recorded per shard: the bytes depend on it)."""
    if _ZNG is not None:
        name = f"zlib-ng {_ZNG.ZLIBNG_VERSION} rle"
    elif _LIB is not None:
        name = f"libdeflate (deflate wheel {_wheel_version('deflate')})"
    else:
        name = f"zlib {zlib.ZLIB_RUNTIME_VERSION}"
    return f"exr and png: {name} level {LEVEL}"


def compress(data, level: int = LEVEL) -> bytes:
    """zlib stream of ``data`` (bytes or a numpy array, compressed as its raw bytes): zlib-ng RLE, else
    libdeflate, else Python's zlib (see the module docstring)."""
    if isinstance(data, np.ndarray):
        data = memoryview(np.ascontiguousarray(data)).cast("B")
    if _ZNG is not None:
        c = _ZNG.compressobj(level, _ZNG.DEFLATED, 15, 8, _ZNG.Z_RLE)
        return c.compress(data) + c.flush()
    if _LIB is not None:
        return _LIB.zlib_compress(data, level)
    return zlib.compress(data, level)
