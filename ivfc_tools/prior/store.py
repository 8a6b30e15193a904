"""Read what ``ivfc build-prior`` wrote: ``PRIORS/<category>/consensus.obj|ply``, ``PRIORS/manifest.json``."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import trimesh


class PriorStoreError(FileNotFoundError):
    """A missing or unreadable priors file; ``str(e)`` is one line naming it."""


def load_consensus(priors_dir, category: str) -> trimesh.Trimesh:
    """The category's consensus mesh (NOCS frame, float64 vertices) from ``consensus.obj`` (else ``.ply``)."""
    d = Path(priors_dir) / category
    for name in ("consensus.obj", "consensus.ply"):
        p = d / name
        if p.is_file():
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
