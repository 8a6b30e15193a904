"""Shard specs as webdataset users write them -> local shard files.

A spec is a comma-separated list (commas inside ``{...}`` belong to a brace pattern) or a Python list of items:

* brace patterns, expanded first as webdataset's ``braceexpand`` does: ``shard-{000000..000009}.tar`` (a numeric
  range, zero-padded to the width of its first bound), ``{a,b}`` alternatives, nested or several per item;
* a local directory (its ``*.tar``), file or glob;
* ``pipe:CMD``: the tar stream is the standard output of the shell command CMD (``pipe:curl -s URL``,
  ``pipe:aws s3 cp s3://b/k -``);
* ``PROTOCOL://...`` URLs (``http(s)``, ``s3``, ``gs``, ...) through fsspec, if installed (``file://`` is local).

The training reader reads samples by offset (random access), so a ``pipe:`` or remote shard is copied once into
the shard cache (``$IVFC_SHARD_CACHE``, default ``~/.cache/ivfc/shards``) under a name derived from the item's
sha256; a cached copy is reused (delete it to fetch again). Copies are written under a unique temporary name and
renamed, so concurrent ranks fetching the same shard never see a partial file.
"""
from __future__ import annotations

import hashlib
import os
import re
import shutil
import subprocess
from pathlib import Path

from .. import fsutil
from ..errors import IvfcError, one_line


class ShardSpecError(IvfcError, ValueError):
    """A spec item that names no shard, or a shard that cannot be fetched; the message names the item."""


_RANGE = re.compile(r"^(-?\d+)\.\.(-?\d+)$")


def split_items(spec: str, keep_empty: bool = False) -> list[str]:
    """``'a,b{1,2},c'`` -> ``['a', 'b{1,2}', 'c']``: split at commas outside braces (empty items dropped unless
    keep_empty)."""
    out, depth, cur = [], 0, []
    for ch in str(spec):
        if ch == "," and depth == 0:
            out.append("".join(cur))
            cur = []
            continue
        depth += ch == "{"
        depth -= ch == "}" and depth > 0
        cur.append(ch)
    out.append("".join(cur))
    return out if keep_empty else [s for s in out if s]


def _closing(s: str, start: int) -> int:
    """Index of the ``}`` matching the ``{`` at ``start``, or -1."""
    depth = 0
    for i in range(start, len(s)):
        depth += s[i] == "{"
        depth -= s[i] == "}"
        if depth == 0:
            return i
    return -1


def expand_braces(s: str) -> list[str]:
    """All strings of a brace pattern, in order: ``'s-{00..02}.tar'`` -> ``['s-00.tar', 's-01.tar', 's-02.tar']``,
    ``'{a,b}{1..2}'`` -> ``['a1', 'a2', 'b1', 'b2']``. A ``{...}`` holding neither ``..`` nor a top-level comma is
    kept as text."""
    i = s.find("{")
    while i >= 0:
        j = _closing(s, i)
        if j < 0:
            raise ShardSpecError(f"{s}: unbalanced '{{' in shard pattern")
        body = s[i + 1:j]
        m = _RANGE.match(body)
        if m:
            a, b = m.groups()
            width = len(a.lstrip("-")) if a.lstrip("-").startswith("0") else 0
            step = 1 if int(b) >= int(a) else -1
            alts = [f"{v:0{width}d}" for v in range(int(a), int(b) + step, step)]
        else:
            alts = split_items(body, keep_empty=True)
        if m or len(alts) > 1:
            head, tail = s[:i], s[j + 1:]
            return [head + x + rest for alt in alts for x in expand_braces(alt) for rest in expand_braces(tail)]
        i = s.find("{", j + 1)
    return [s]


def cache_dir() -> Path:
    """Where fetched shards are kept: ``$IVFC_SHARD_CACHE``, else ``$XDG_CACHE_HOME/ivfc/shards`` (~/.cache)."""
    env = os.environ.get("IVFC_SHARD_CACHE")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "ivfc" / "shards"


def _cached_name(item: str) -> Path:
    base = re.sub(r"[^A-Za-z0-9._-]", "_", item.rstrip("/ ").rsplit("/", 1)[-1].split()[-1])[-80:] or "shard.tar"
    return cache_dir() / f"{hashlib.sha256(item.encode()).hexdigest()[:16]}-{base}"


def is_remote(item: str) -> bool:
    """A ``pipe:`` command or a URL other than ``file://``."""
    return item.startswith("pipe:") or ("://" in item and not item.startswith("file://"))


def fetch(item: str) -> str:
    """Local path of a ``pipe:`` / URL shard, copied into :func:`cache_dir` on first use."""
    dst = _cached_name(item)
    if dst.is_file():
        return str(dst)
    try:
        dst.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ShardSpecError(f"{dst.parent}: cannot create the shard cache ({e.strerror or e})") from None
    if item.startswith("pipe:"):
        cmd = item[len("pipe:"):]
        with fsutil.atomic_path(dst) as tmp:
            with open(tmp, "wb") as f:
                r = subprocess.run(cmd, shell=True, stdout=f, stderr=subprocess.PIPE)
            if r.returncode != 0:
                err = r.stderr.decode(errors="replace").strip().splitlines()
                raise ShardSpecError(f"{item}: command exited with status {r.returncode}"
                                     + (f" ({err[-1]})" if err else ""))
        return str(dst)
    try:
        import fsspec
    except ImportError:
        raise ShardSpecError(f"{item}: URL shards need fsspec (pip install fsspec, plus its protocol's "
                             "package, e.g. s3fs, gcsfs, aiohttp for http)") from None
    try:
        with fsspec.open(item, "rb") as src, fsutil.atomic_open(dst) as out:
            shutil.copyfileobj(src, out, 1 << 20)
    except (OSError, ValueError, ImportError) as e:
        raise ShardSpecError(f"{item}: cannot fetch ({type(e).__name__}: {one_line(e)})") from None
    return str(dst)
