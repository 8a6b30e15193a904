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


def load_consensus(priors_dir, category: str) -> trimesh.Trimesh:
    """The category's consensus mesh (NOCS frame, float64 vertices) from ``consensus.obj`` (else ``.ply``)."""
    d = Path(priors_dir) / category
    for name in ("consensus.obj", "consensus.ply"):
        p = d / name
        if p.is_file():
            plain = _read_plain_obj(p) if name.endswith(".obj") else None
            if plain is not None:
                return trimesh.Trimesh(*plain, process=False)
            try:
                m = trimesh.load(p, force="mesh", process=False)
            except Exception as e:
                raise PriorStoreError(f"{p}: unreadable consensus mesh ({type(e).__name__})") from None
            return trimesh.Trimesh(np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces), process=False)
    raise PriorStoreError(f"{d / 'consensus.obj'}: missing consensus mesh for {category!r} (run ivfc build-prior)")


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
