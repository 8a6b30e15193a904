"""Consensus mesh from a prior point set: closed voxel solid -> its boundary surface -> decimation -> smoothing.

points : (n, 3) float, NOCS frame. The mesh stays in NOCS space. The solid comes from a morphological closing on
a voxel grid (:mod:`ivfc_tools.prior.solid`); its boundary surface (:mod:`ivfc_tools.prior.surface`) is a closed
2-manifold with exactly the solid's topology, so no surface fit can add tunnels or open holes (screened Poisson
on samples of the same solid did: slabs under two Poisson cells thick came out with spurious tunnels). The
decimation is open3d's quadric edge collapse or pymeshlab's topology-preserving one (``recon``); the result is
checked again either way. Everything is deterministic (single-threaded, no randomness).
"""
from __future__ import annotations

import numpy as np
import open3d as o3d
import trimesh

from ..extras import require

RECONSTRUCTORS = ("open3d", "pymeshlab")
CLOSING_RADII = (0.03, 0.04, 0.025, 0.05, 0.02)
"""Closing radii tried in order until the mesh is watertight, manifold, has its category's expected topology and
meets the fidelity tolerances (:func:`ivfc_tools.prior.topology.check`): a larger radius bridges wider gaps
between sparse points (fewer spurious tunnels), a smaller one follows the points more closely."""


def closest_surface(mesh: trimesh.Trimesh, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distance (n,), nearest face id (n,)) from points (n, 3) to the mesh surface (open3d, exact)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
    q = np.asarray(points, dtype=np.float32)
    ans = scene.compute_closest_points(o3d.core.Tensor(q))
    d = np.linalg.norm(ans["points"].numpy().astype(np.float64) - q, axis=1)
    return d, ans["primitive_ids"].numpy().astype(np.int64)


def decimate(mesh: trimesh.Trimesh, max_faces: int, recon: str = "open3d") -> trimesh.Trimesh:
    """Quadric edge collapse to at most ``max_faces`` faces: open3d's, or pymeshlab's with
    ``preservetopology`` (``recon``). Both deterministic."""
    if len(mesh.faces) <= max_faces:
        return mesh
    if recon == "pymeshlab":
        pymeshlab = require("pymeshlab", "--recon pymeshlab")
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(mesh.vertices, dtype=np.float64),
                                   face_matrix=np.asarray(mesh.faces, dtype=np.int32)))
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(max_faces), preservetopology=True,
                                                    preservenormal=True)
        m = ms.current_mesh()
        return trimesh.Trimesh(m.vertex_matrix().copy(), m.face_matrix().astype(np.int64).copy(), process=False)
    om = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(mesh.vertices, dtype=np.float64)),
                                   o3d.utility.Vector3iVector(np.asarray(mesh.faces, dtype=np.int32)))
    om = om.simplify_quadric_decimation(int(max_faces))
    return trimesh.Trimesh(np.asarray(om.vertices).copy(), np.asarray(om.triangles).astype(np.int64), process=False)


def is_manifold(mesh: trimesh.Trimesh) -> bool:
    """Closed 2-manifold: every edge in exactly two faces and one fan of faces around every used vertex.

    Vertex test: the link edges (b, c) of the faces (v, b, c) around v connect the half-edges (v, b) and
    (v, c); a manifold vertex's link is one cycle, so the number of connected fans equals the vertex count.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(mesh.faces, dtype=np.int64)
    if len(f) == 0:
        return False
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e[:, 0] * (f.max() + 1) + e[:, 1], return_counts=True)
    if not np.all(counts == 2):
        return False
    n = int(f.max()) + 1
    rot = [f, f[:, [1, 2, 0]], f[:, [2, 0, 1]]]  # (v, b, c) for each corner
    v = np.concatenate([r[:, 0] for r in rot])
    b = np.concatenate([r[:, 1] for r in rot])
    c = np.concatenate([r[:, 2] for r in rot])
    keys, inv = np.unique(np.concatenate([v * n + b, v * n + c]), return_inverse=True)
    m = len(v)
    g = coo_matrix((np.ones(m), (inv[:m], inv[m:])), shape=(len(keys), len(keys)))
    n_fans = connected_components(g, directed=False)[0]
    return bool(n_fans == len(np.unique(f)))


def build_consensus(points: np.ndarray, recon: str = "open3d", category: str | None = None, radii=CLOSING_RADII,
                    delta: float = 0.0045, grid: float = 0.004, taubin: int = 5, max_dist: float = 0.01,
                    max_faces: int = 60000) -> tuple[trimesh.Trimesh, dict]:
    """Prior points (n, 3) NOCS -> watertight consensus Trimesh (NOCS) and an info dict.

    Closed solid of the points (:mod:`solid`: closing radius r from ``radii``, skin ``delta``, grid spacing
    ``grid``) -> its boundary surface (:func:`ivfc_tools.prior.surface.extract`) -> quadric decimation to
    <= ``max_faces`` (``recon``) -> ``taubin`` Taubin smoothing iterations. The first r whose mesh is
    watertight, manifold and passes :func:`ivfc_tools.prior.topology.check` for ``category`` (tolerance
    ``max_dist``) wins; otherwise the closed one within the tolerances, then the one with the expected
    topology or the genus nearest to it, then the one with the smallest mean distance. The info dict holds
    every attempt's topology and failures (``attempts``).
    """
    if recon not in RECONSTRUCTORS:
        raise ValueError(f"unknown reconstructor {recon!r} (expected one of {', '.join(RECONSTRUCTORS)})")
    from . import solid, surface, topology

    pts = np.asarray(points, dtype=np.float64)
    best = None
    attempts = []
    for attempt, r in enumerate(radii):
        field = solid.closing_field(pts, r=r, delta=delta, h=grid)
        mesh, info = surface.extract(field, pts)
        mesh = decimate(mesh, max_faces, recon)
        if taubin:
            trimesh.smoothing.filter_taubin(mesh, lamb=0.5, nu=0.53, iterations=taubin)
        if mesh.volume < 0:
            mesh.invert()
        mesh = trimesh.Trimesh(np.ascontiguousarray(mesh.vertices, dtype=np.float64),
                               np.ascontiguousarray(mesh.faces, dtype=np.int64), process=False)
        info.update(max_faces=max_faces, recon=recon, closing_radius=r, skin=delta, grid=grid,
                    taubin_iterations=taubin, attempt=attempt)
        ok = bool(mesh.is_watertight and is_manifold(mesh))
        topo = topology.genus(mesh)
        fid = topology.fidelity(mesh, pts, tol=max_dist)
        fails = ([] if ok else ["not a closed manifold"]) + topology.check(category, topo, fid, tol=max_dist)
        dist = fid["prior_to_mesh_mean"]
        info["prior_to_mesh_mean"] = dist
        attempts.append({"closing_radius": r, "genus": topo["genus"], "components": topo["components"],
                         "prior_to_mesh_mean": round(dist, 6), "failures": fails})
        topo_ok = ok and not any(x.startswith(("genus", "components")) for x in fails)
        tol_ok = ok and not any(x.startswith(("prior->mesh", f"{fid['prior_within_tol']:.1%}")) for x in fails)
        exp = topology.EXPECTED_TOPOLOGY.get(category, {}).get("genus")
        off = abs(topo["genus"] - exp) if exp is not None else 0
        key = (ok, tol_ok, topo_ok, -off, -dist if ok else 0.0)
        if best is None or key > best[0]:
            best = (key, mesh, info)
        if not fails:
            break
    best[2]["attempts"] = attempts
    return best[1], best[2]
