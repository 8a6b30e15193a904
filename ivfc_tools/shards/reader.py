"""Reading webdataset tar shards: the one tar iterator of every reader (train, inspect, preview, tests).

A sample is the run of consecutive tar members sharing a key; member name = ``<key>.<suffix>`` with the key
everything before the first dot of the file name (webdataset's ``base_plus_ext``). Non-file members are ignored;
a member named outside the shard (absolute, or with a ``..`` part: what a crafted tar would extract elsewhere) is
refused.
Every problem raises :class:`ShardError` with one line naming the shard (and the sample).
"""
from __future__ import annotations

import io
import tarfile
from typing import Collection, Iterator

import numpy as np
from PIL import Image

from .. import conventions as cv
from . import ShardError
from .exr import ExrError, read_exr
from .sample import Sample, SampleMeta

MEMBERS = (cv.MEMBER_JSON, cv.MEMBER_MAPS, cv.MEMBER_RGB)
"""The members every sample has."""
OPTIONAL_MEMBERS = (cv.MEMBER_POINTS,)
"""Members a sample may have (the instance model's surface points, written by ivfc render since they exist)."""
"""Member suffixes of every sample."""


def split_name(name: str) -> tuple[str, str]:
    """Tar member name -> (sample key, suffix): ``'a/b.maps.exr'`` -> ``('a/b', 'maps.exr')``."""
    folder, _, base = name.rpartition("/")
    key, _, suffix = base.partition(".")
    return (f"{folder}/{key}" if folder else key), suffix


def iter_shard(path, first: int = 0, stride: int = 1,
               suffixes: Collection[str] | None = None) -> Iterator[tuple[str, dict[str, bytes]]]:
    """(key, {suffix: bytes}) of every ``stride``-th sample from the ``first`` (0-based), in tar order.

    suffixes : read only these members (None: all; ``()``: none, for counting). Members of skipped samples are
    never read. :class:`ShardError` if the tar is unreadable or truncated, a member has no suffix, a sample's
    members are not consecutive or a member repeats.
    """
    try:
        tf = tarfile.open(path, "r:")
    except (tarfile.TarError, OSError) as e:
        raise ShardError(f"{path}: not a readable tar shard ({e})") from None
    with tf:
        seen: set[str] = set()
        cur, members, idx, keep = None, {}, -1, False
        try:
            for m in tf:
                if not m.isfile():
                    continue
                key, suffix = split_name(m.name)
                if unsafe_name(m.name):
                    raise ShardError(f"{path}: member {m.name!r} is named outside the shard (absolute or '..')")
                if not key or not suffix:
                    raise ShardError(f"{path}: member {m.name!r} is not named <key>.<suffix>")
                if key != cur:
                    if keep:
                        yield cur, members
                    if key in seen:
                        raise ShardError(f"{path}: members of sample {key} are not consecutive")
                    seen.add(key)
                    cur, members, idx = key, {}, idx + 1
                    keep = idx >= first and (idx - first) % stride == 0
                if keep and (suffixes is None or suffix in suffixes):
                    if suffix in members:
                        raise ShardError(f"{path}: sample {key} has two {suffix} members")
                    members[suffix] = tf.extractfile(m).read()
        except ShardError:
            raise
        except (tarfile.TarError, OSError, EOFError) as e:
            raise ShardError(f"{path}: truncated or corrupt tar shard ({e})") from None
        if keep:
            yield cur, members


def unsafe_name(name: str) -> bool:
    """Whether a tar member name points outside its archive: absolute, or with a ``..`` part."""
    return name.startswith(("/", "\\")) or ".." in name.replace("\\", "/").split("/")


def count_samples(path) -> int:
    """Number of samples of a shard, from its member headers only."""
    return sum(1 for _ in iter_shard(path, suffixes=()))


def decode_members(members: dict[str, bytes], where: str) -> Sample:
    """A sample's members -> :class:`Sample` (channels name -> (h, w) float32, meta from the ``json`` member,
    rgb (h, w, 3) uint8, points (n, 3) float32 from the optional ``points.npy`` member). ``where`` (e.g.
    ``'<shard>: sample <key>'``) starts every error message."""
    missing = [m for m in MEMBERS if m not in members]
    if missing:
        raise ShardError(f"{where}: missing member(s) {', '.join(missing)}")
    meta = SampleMeta.from_json(members[cv.MEMBER_JSON], where)
    try:
        channels, _ = read_exr(members[cv.MEMBER_MAPS], label=f"{where}: {cv.MEMBER_MAPS}")
    except ExrError as e:  # its message names the member
        raise ShardError(str(e)) from None
    try:
        rgb = np.asarray(Image.open(io.BytesIO(members[cv.MEMBER_RGB])).convert("RGB"))
    except Exception as e:  # PNG decoding (PIL raises many kinds)
        raise ShardError(f"{where}: {cv.MEMBER_RGB}: cannot decode ({type(e).__name__})") from None
    points = None
    if cv.MEMBER_POINTS in members:
        try:
            points = np.load(io.BytesIO(members[cv.MEMBER_POINTS]), allow_pickle=False)
        except Exception as e:  # not an .npy array (pickled objects are refused)
            raise ShardError(f"{where}: cannot decode {cv.MEMBER_POINTS} ({e})") from None
        if points.ndim != 2 or points.shape[1] != 3 or points.dtype != np.float32 or not np.isfinite(points).all():
            raise ShardError(f"{where}: {cv.MEMBER_POINTS} must hold finite (n, 3) float32 points, got "
                             f"{points.dtype} {points.shape}")
    return Sample(meta, channels, rgb, points)


def shard_paths(path) -> list:
    """``path`` itself if it is a file, else the ``*.tar`` shards of the folder in name order; ShardError if none."""
    from pathlib import Path

    p = Path(path)
    tars = sorted(p.glob("*.tar")) if p.is_dir() else [p]
    if not tars or not tars[0].exists():
        raise ShardError(f"{p}: no shards (*.tar) found")
    return tars


def iter_samples(path, limit: int | None = None) -> Iterator[Sample]:
    """Decoded :class:`Sample` s (meta, channels name -> (h, w) float32, rgb (h, w, 3) uint8) of a shard or of
    every shard of a render folder, in shard-name then tar order; at most ``limit``, and only those are read."""
    if limit is not None and limit <= 0:
        return
    k = 0
    for tar in shard_paths(path):
        for key, members in iter_shard(tar):
            yield decode_members(members, f"{tar}: sample {key}")
            k += 1
            if limit is not None and k >= limit:
                return
