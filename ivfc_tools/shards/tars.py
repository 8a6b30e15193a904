"""Deterministic webdataset tar shards of samples: encoding, writing (temp name + rename), reading, hashing.

A shard is a plain tar (GNU format) whose members are ``<key>.json``, ``<key>.maps.exr``, ``<key>.rgb.png``
per sample, all members sorted by name, every header fixed (mtime 0, uid/gid 0, no user/group names, mode 0644),
so the same samples always give the same bytes (and sha256). It is written to ``<name>.tmp`` and renamed to
``<name>`` only when complete: a file named ``*.tar`` is always a complete shard.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import struct
import tarfile
import zlib
from pathlib import Path

import numpy as np
from PIL import Image

from ..errors import IvfcError
from .. import conventions as cv
from .deflate import compress
from .exr import read_exr, write_exr

PNG_COMPRESS_LEVEL = 1
"""zlib level of the RGB crop PNGs (see :func:`encode_png_rgb`)."""
TMP_SUFFIX = ".tmp"


class ShardError(IvfcError, OSError):
    """A shard that cannot be written or read; ``str(e)`` is one line naming the file."""


def _png_chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)


def encode_png_rgb(img: np.ndarray, level: int = PNG_COMPRESS_LEVEL) -> bytes:
    """(h, w, 3) uint8 -> standard 8-bit RGB PNG bytes: every row 'Up'-filtered, one zlib IDAT at ``level``.

    Compressed by :mod:`.deflate` (libdeflate: ~2.6x faster than zlib here). 5x faster than Pillow (whose
    adaptive per-row filter choice and zlib dominate its encode time) at about the same size; any PNG decoder
    reads it (tested against Pillow).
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


def encode_sample(sample, half: bool) -> dict[str, bytes]:
    """maps.Sample -> member suffix -> bytes (``json``, ``maps.exr``, ``rgb.png``)."""
    meta_json = json.dumps(sample.meta, sort_keys=True, indent=None, separators=(",", ":"))
    exr = write_exr(None, sample.channels, meta_json, half=half)  # the same JSON in the EXR header
    return {cv.MEMBER_JSON: meta_json.encode(), cv.MEMBER_MAPS: exr, cv.MEMBER_RGB: encode_png_rgb(sample.rgb)}


def sha256_file(path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                return h.hexdigest()
            h.update(b)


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


def write_shard(path, samples: list[tuple[str, dict[str, bytes]]]) -> str:
    """Write (key, members) samples, sorted by key, as one deterministic tar at ``path``; returns sha256."""
    w = ShardWriter(path)
    for key, members in sorted(samples, key=lambda km: km[0]):
        w.add(key, members)
    return w.close()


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


def read_shard(path) -> list[tuple[str, dict[str, bytes]]]:
    """A shard -> [(key, {suffix: bytes})] in member order; :class:`ShardError` if unreadable."""
    out: dict[str, dict[str, bytes]] = {}
    try:
        with tarfile.open(path, mode="r:") as tar:
            for m in tar:
                if not m.isfile():
                    continue
                key, _, suffix = m.name.partition(".")
                out.setdefault(key, {})[suffix] = tar.extractfile(m).read()
    except (OSError, tarfile.TarError, EOFError) as e:
        raise ShardError(f"{path}: unreadable shard ({e})") from None
    return list(out.items())


def decode_members(members: dict[str, bytes]) -> tuple[dict[str, np.ndarray], dict, np.ndarray | None]:
    """Sample members -> (channels name -> (h, w) float32, meta, rgb (h, w, 3) uint8 or None)."""
    channels, meta = read_exr(members[cv.MEMBER_MAPS])
    if cv.MEMBER_JSON in members:
        meta = json.loads(members[cv.MEMBER_JSON])
    rgb = None
    if cv.MEMBER_RGB in members:
        rgb = np.asarray(Image.open(io.BytesIO(members[cv.MEMBER_RGB])).convert("RGB"))
    return channels, meta, rgb
