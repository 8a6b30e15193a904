"""Discover per-category model files in the supported layouts and turn them into NOCS point clouds.

Layouts (``--layout``):
* ``shapenet``     ShapeNetCore ``<dir>/<synset>/<id>/models/model_normalized.obj`` (normalized at load)
* ``nocs-camera``  NOCS CAMERA ``<dir>[/obj_models]/train/<synset>/<id>/model.obj`` (z-flipped at load);
                   without a ``train`` folder ``<dir>/<synset>/<id>/model.obj``
* ``nocs-real``    NOCS Real ``<dir>[/obj_models]/real_train/<name>.obj`` + ``<name>.txt`` extents; the category
                   is the model name's leading letters when they name a category (NOCS's real model names:
                   ``bottle3_scene5_norm``, ``mug2_scene3_norm``, ``can_arizona_tea_norm``), or
                   ``--category-map``'s entry
* ``flat``         ``<dir>/<category>/*.{obj,ply,off,stl,glb,gltf}`` (normalized at load)
* ``auto``         the first of the above that finds any file
"""
from __future__ import annotations

import json
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..conventions import CATEGORIES, CATEGORY_OF_SYNSET, SYNSETS
from ..meshio import MeshError, load_nocs_mesh, nocs_points, sample_surface

LAYOUTS = ("auto", "shapenet", "nocs-camera", "nocs-real", "flat")
MESH_SUFFIXES = (".obj", ".ply", ".off", ".stl", ".glb", ".gltf")


@dataclass
class CategoryClouds:
    """Point clouds of one category: ``points`` (m, n, 3) NOCS (FPS), ``dense`` (m, 4096, 3) area samples."""

    category: str
    points: np.ndarray
    dense: np.ndarray
    used: list = field(default_factory=list)  # paths (str)
    skipped: list = field(default_factory=list)  # {"path", "reason"}


def _root(base: Path, sub: str) -> Path:
    for cand in (base / sub, base / "obj_models" / sub):
        if cand.is_dir():
            return cand
    return base


def load_category_map(path) -> dict[str, str]:
    """``--category-map`` JSON ``{model name (file stem): category}``; ValueError naming the file and entry."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{p}: not a readable JSON object ({type(e).__name__})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{p}: expected a JSON object {{model name: category}}")
    for k, v in data.items():
        if v not in CATEGORIES:
            raise ValueError(f"{p}: {k}: unknown category {v!r} (expected one of {','.join(CATEGORIES)})")
    return data


def real_model_category(name: str, category_map: dict | None = None) -> str | None:
    """Category of a NOCS real model named ``name`` (file stem): the map's entry, else the leading letters
    before any digits or "_" when they are a category name (``mug2_scene3_norm`` -> mug), else None."""
    if category_map and name in category_map:
        return category_map[name]
    m = re.match(r"[a-z]+", name.lower())
    return m.group(0) if m and m.group(0) in CATEGORIES else None


def discover(meshes: Path, layout: str, categories=CATEGORIES, category_map: dict | None = None,
             unassigned: list | None = None) -> tuple[str, dict[str, list[tuple[Path, str]]]]:
    """Model files per category: (resolved layout, {category: [(path, meshio kind), ...]} sorted by path).

    nocs-real models whose category is unknown are appended to ``unassigned`` as {"path", "reason"}."""
    meshes = Path(meshes)
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}")
    if layout == "auto":
        for cand in LAYOUTS[1:]:
            skipped: list = []
            found = discover(meshes, cand, categories, category_map, skipped)[1]
            if any(found.values()):
                if unassigned is not None:
                    unassigned.extend(skipped)
                return cand, found
        return "auto", {c: [] for c in categories}
    out: dict[str, list] = {c: [] for c in categories}
    if layout == "shapenet":
        for c in categories:
            out[c] = [(p, "shapenet") for p in sorted((meshes / SYNSETS[c]).glob("*/models/model_normalized.obj"))]
    elif layout == "nocs-camera":
        root = _root(meshes, "train")
        for c in categories:
            out[c] = [(p, "camera") for p in sorted((root / SYNSETS[c]).glob("*/model.obj"))]
    elif layout == "nocs-real":
        root = _root(meshes, "real_train")
        for p in sorted(root.glob("*.obj")):
            cat = real_model_category(p.stem, category_map)
            if cat in out:
                out[cat].append((p, "real"))
            elif unassigned is not None:
                unassigned.append({"path": str(p), "reason": f"category {cat} not requested" if cat else
                                   "unknown category (name has no category prefix; add it to --category-map)"})
    elif layout == "flat":
        for c in categories:
            d = meshes / c
            if not d.is_dir() and (meshes / SYNSETS[c]).is_dir():
                d = meshes / SYNSETS[c]
            out[c] = [(p, "flat") for p in sorted(d.rglob("*")) if p.suffix.lower() in MESH_SUFFIXES and p.is_file()]
    assert set(CATEGORY_OF_SYNSET.values()) >= set(out)
    return layout, out


def _mesh_rng(seed: int, path: Path, root: Path) -> np.random.Generator:
    """Per-mesh generator keyed by its path relative to the input folder (stable when others are added)."""
    try:
        rel = path.relative_to(root).as_posix()
    except ValueError:
        rel = path.as_posix()
    return np.random.default_rng([seed, zlib.crc32(rel.encode())])


def load_category(category: str, entries, root: Path, seed: int = 0, n_points: int = 1024,
                  n_dense: int = 4096) -> CategoryClouds:
    """Load, NOCS-normalize and sample each (path, kind); unusable files go to ``skipped`` with the reason."""
    pts, dense, used, skipped = [], [], [], []
    for path, kind in entries:
        try:
            mesh = load_nocs_mesh(path, kind)
            rng = _mesh_rng(seed, Path(path), Path(root))
            dense.append(sample_surface(mesh, n_dense, rng))
            pts.append(nocs_points(mesh, rng, n_dense=n_dense, n_mid=max(n_points, n_dense // 2), n_out=n_points))
            used.append(str(path))
        except (MeshError, ValueError) as e:
            reason = e.reason if isinstance(e, MeshError) else str(e)
            skipped.append({"path": str(path), "reason": reason})
    shape = (0, n_points, 3)
    return CategoryClouds(category, np.array(pts) if pts else np.zeros(shape),
                          np.array(dense) if dense else np.zeros((0, n_dense, 3)), used, skipped)
