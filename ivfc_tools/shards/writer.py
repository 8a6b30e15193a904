"""Writing deterministic webdataset tar shards: sample encoding (JSON, EXR, PNG) and the shard writer.

A shard is a plain tar (GNU format) whose members are ``<key>.json``, ``<key>.maps.exr``, ``<key>.rgb.png``
per sample (and ``<key>.points.npy`` when the sample has model points), all members sorted by name, every header
fixed (mtime 0, uid/gid 0, no user/group names, mode 0644),
so the same samples always give the same bytes (and sha256). It is written to ``<name>.tmp`` and renamed to
``<name>`` only when complete: a file named ``*.tar`` is always a complete shard. Reading: :mod:`.reader`.
"""
from __future__ import annotations

import hashlib
import io
import os
import struct
import tarfile
import zlib
from pathlib import Path

import numpy as np

from .. import conventions as cv
from . import ShardError
from .deflate import compress
from .exr import write_exr
from .sample import Sample

PNG_COMPRESS_LEVEL = 1
"""zlib level of the RGB crop PNGs (see :func:`encode_png_rgb`)."""
TMP_SUFFIX = ".tmp"


def _png_chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)


def encode_png_rgb(img: np.ndarray, level: int = PNG_COMPRESS_LEVEL) -> bytes:
    """(h, w, 3) uint8 -> standard 8-bit RGB PNG bytes: every row 'Up'-filtered, one zlib IDAT at ``level``.

    Compressed by :func:`.deflate.compress` (zlib-ng RLE from the pinned ``zlib-ng`` wheel). Faster than Pillow
    (whose adaptive per-row filter choice and zlib dominate its encode time) at about the same size; any PNG
    decoder reads it (tested against Pillow).
    """
    h, w, c = img.shape
    if c != 3:
        raise ValueError(f"expected (h, w, 3), got {img.shape}")
    a = np.ascontiguousarray(img, dtype=np.uint8).reshape(h, w * 3)
    rows = np.empty((h, w * 3 + 1), np.uint8)
    rows[:, 0] = 2  # filter type Up: byte - byte above (mod 256); first row has a zero row above
    rows[0, 1:] = a[0]
    np.subtract(a[1:], a[:-1], out=rows[1:, 1:])
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + _png_chunk(b"IDAT", compress(rows, level)) + _png_chunk(b"IEND", b""))


def encode_sample(sample: Sample, half: bool) -> dict[str, bytes]:
    """A :class:`~.sample.Sample` -> member suffix -> bytes (``json``, ``maps.exr``, ``rgb.png``[, ``points.npy``]);
    ``half``: coordinate channels as half floats (see :mod:`.exr`)."""
    meta_json = sample.meta.to_json()
    exr = write_exr(None, sample.channels, meta_json, half=half)  # the same JSON in the EXR header
    out = {cv.MEMBER_JSON: meta_json.encode(), cv.MEMBER_MAPS: exr, cv.MEMBER_RGB: encode_png_rgb(sample.rgb)}
    if sample.points is not None:
        out[cv.MEMBER_POINTS] = encode_points(sample.points)
    return out


def encode_points(points: np.ndarray) -> bytes:
    """(n, 3) points -> ``.npy`` bytes of little-endian float32 (deterministic: fixed header, no pickle)."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(points, dtype="<f4"), allow_pickle=False)
    return buf.getvalue()


def _tarinfo(name: str, size: int) -> tarfile.TarInfo:
    ti = tarfile.TarInfo(name)
    ti.size = size
    ti.mtime = 0
    ti.mode = 0o644
    ti.uid = ti.gid = 0
    ti.uname = ti.gname = ""
    ti.type = tarfile.REGTYPE
    return ti


class ShardWriter:
    """Stream samples into ``path.tmp`` (keys strictly increasing, members sorted), rename on :meth:`close`.

    Any OSError while writing removes the temp file and raises :class:`ShardError`; ``path`` is never partial.
    """

    def __init__(self, path):
        self.path = Path(path)
        self.tmp = self.path.with_name(self.path.name + TMP_SUFFIX)
        self.h = hashlib.sha256()
        self.closed = False
        self._last = None
        try:
            self._raw = open(self.tmp, "wb")
            self._tar = tarfile.open(fileobj=_HashingWriter(self._raw, self.h), mode="w", format=tarfile.GNU_FORMAT,
                                     copybufsize=1 << 24)  # a member in one write (not 16 kB pieces)
        except OSError as e:
            self._fail(e)

    def _fail(self, e: OSError):
        self.abort()
        raise ShardError(f"{self.path}: cannot write shard ({e.strerror or e})") from None

    def add(self, key: str, members: dict[str, bytes]) -> None:
        """Append one sample (member suffix -> bytes)."""
        if self._last is not None and key <= self._last:
            raise ShardError(f"{self.path}: sample keys must increase ({self._last!r} then {key!r})")
        self._last = key
        try:
            for suffix in sorted(members):
                data = members[suffix]
                self._tar.addfile(_tarinfo(f"{key}.{suffix}", len(data)), io.BytesIO(data))
        except OSError as e:
            self._fail(e)

    def close(self) -> str:
        """Finish the tar, fsync, rename to the final name; returns its sha256."""
        try:
            self._tar.close()
            self._raw.flush()
            os.fsync(self._raw.fileno())
            self._raw.close()
            os.replace(self.tmp, self.path)
        except OSError as e:
            self._fail(e)
        self.closed = True
        return self.h.hexdigest()

    def abort(self) -> None:
        """Drop the temp file (idempotent)."""
        if self.closed:
            return
        self.closed = True
        for f in (getattr(self, "_raw", None),):
            try:
                if f is not None:
                    f.close()
            except OSError:
                pass
        try:
            self.tmp.unlink(missing_ok=True)
        except OSError:
            pass


class _HashingWriter:
    """File-like wrapper hashing everything written (tarfile only needs write/tell)."""

    def __init__(self, f, h):
        self.f, self.h, self.pos = f, h, 0

    def write(self, b) -> int:
        self.h.update(b)
        self.pos += len(b)
        return self.f.write(b)

    def tell(self) -> int:
        return self.pos
