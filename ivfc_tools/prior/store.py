"""Read what ``ivfc build-prior`` wrote: ``PRIORS/<category>/consensus.obj|ply``, ``PRIORS/manifest.json``."""
from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path

import numpy as np
import trimesh

from ..errors import IvfcError


class PriorStoreError(IvfcError, FileNotFoundError):
    """A missing or unreadable priors file; ``str(e)`` is one line naming it."""


def _read_plain_obj(p: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """(vertices (n, 3) float64, faces (m, 3) int64) of an OBJ made of comment lines, then ``v x y z`` lines, then
    ``f a b c`` lines (1-based, no slashes), as build-prior writes it: parsed 3x faster than trimesh's general
    reader. None for any other OBJ (or faces out of range); the caller falls back to trimesh."""
    data = p.read_bytes()
    try:
        body = data[data.index(b"v ") if data.startswith(b"v ") else data.index(b"\nv ") + 1:]
        i = body.index(b"\nf ")
    except ValueError:
        return None
    vpart, fpart = body[:i + 1], body[i + 1:]
    if not fpart.endswith(b"\n"):
        fpart += b"\n"
    if (b"#" in body or b"/" in fpart or b"\r" in body or vpart.count(b"v ") != vpart.count(b"\n")
            or fpart.count(b"f ") != fpart.count(b"\n")):
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy warns (and stops) on text it cannot parse: not a plain OBJ
        try:
            v = np.fromstring(vpart.replace(b"v ", b" ").decode("ascii"), sep=" ")
            f = np.fromstring(fpart.replace(b"f ", b" ").decode("ascii"), sep=" ", dtype=np.int64)
        except (ValueError, UnicodeDecodeError, DeprecationWarning):
            return None
    if v.size % 3 or f.size % 3 or v.size != 3 * vpart.count(b"\n") or f.size != 3 * fpart.count(b"\n"):
        return None
    v, f = v.reshape(-1, 3), f.reshape(-1, 3) - 1
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        return None
    return v, f


CONSENSUS_FILES = ("consensus.obj", "consensus.ply")
"""A category's consensus mesh file names under ``PRIORS/<category>/``, in the order they are looked for."""


def consensus_file(priors_dir, category: str) -> Path | None:
    """``PRIORS/<category>/consensus.obj`` (else ``.ply``) if present, else None."""
    d = Path(priors_dir) / category
    return next((d / n for n in CONSENSUS_FILES if (d / n).is_file()), None)


def load_consensus(priors_dir, category: str) -> trimesh.Trimesh:
    """The category's consensus mesh (NOCS frame, float64 vertices) from ``consensus.obj`` (else ``.ply``);
    PriorStoreError naming the file if it is missing, unreadable, has no faces or non-finite vertices."""
    p = consensus_file(priors_dir, category)
    if p is None:
        raise PriorStoreError(f"{Path(priors_dir) / category / CONSENSUS_FILES[0]}: missing consensus mesh for "
                              f"{category!r} (run ivfc build-prior)")
    plain = _read_plain_obj(p) if p.suffix == ".obj" else None
    if plain is None:
        try:
            m = trimesh.load(p, force="mesh", process=False)
        except Exception as e:
            raise PriorStoreError(f"{p}: unreadable consensus mesh ({type(e).__name__})") from None
        plain = np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces)
    if len(plain[1]) == 0 or not np.isfinite(plain[0]).all():
        raise PriorStoreError(f"{p}: consensus mesh has no faces or non-finite vertices")
    return trimesh.Trimesh(*plain, process=False)


def load_prior_points(priors_dir, category: str) -> np.ndarray:
    """The category's prior points (1024, 3) float32, NOCS frame."""
    p = Path(priors_dir) / category / "prior_points.npy"
    if not p.is_file():
        raise PriorStoreError(f"{p}: missing prior points for {category!r} (run ivfc build-prior)")
    return np.load(p)


def load_manifest(priors_dir) -> dict:
    """``PRIORS/manifest.json`` as a dict (method, params, inputs, versions, categories, outputs)."""
    p = Path(priors_dir) / "manifest.json"
    if not p.is_file():
        raise PriorStoreError(f"{p}: missing priors manifest (run ivfc build-prior)")
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise PriorStoreError(f"{p}: invalid JSON ({e.msg} at line {e.lineno})") from None


def manifest_hash(priors_dir) -> str:
    """SHA-256 hex of the manifest file's bytes (identifies a priors build; outputs' hashes are inside it)."""
    p = Path(priors_dir) / "manifest.json"
    if not p.is_file():
        raise PriorStoreError(f"{p}: missing priors manifest (run ivfc build-prior)")
    return hashlib.sha256(p.read_bytes()).hexdigest()


def priors_hash(priors_dir, categories) -> str:
    """What identifies the priors a render used: :func:`manifest_hash`; for a priors folder without a manifest
    (hand-made), ``'consensus-sha256:'`` + sha256 over (category name, consensus file bytes) of ``categories``
    in sorted order."""
    try:
        return manifest_hash(priors_dir)
    except PriorStoreError:
        pass
    h = hashlib.sha256()
    for c in sorted(categories):
        p = consensus_file(priors_dir, c)
        if p is None:
            raise PriorStoreError(f"{Path(priors_dir) / c / CONSENSUS_FILES[0]}: missing consensus mesh for {c!r}")
        h.update(c.encode())
        h.update(p.read_bytes())
    return "consensus-sha256:" + h.hexdigest()
