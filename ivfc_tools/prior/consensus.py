"""Consensus mesh from a prior point set: closed solid -> oriented samples -> Poisson -> trimming -> smoothing.

points : (n, 3) float, NOCS frame. The mesh stays in NOCS space. The solid and its outward normals come from
a morphological closing on a voxel grid (:mod:`ivfc_tools.prior.solid`), so no normal-orientation heuristic
is involved. Everything is deterministic: open3d's Poisson runs with ``n_threads=1`` (it is bit-reproducible
only single-threaded), pymeshlab's with ``threads=1``.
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


def poisson_open3d(points, normals, depth: int = 8, scale: float = 2.0, point_weight: float = 4.0):
    """open3d screened Poisson, single-threaded. Returns (vertices (v, 3), faces (f, 3), density (v,))."""
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        pc, depth=depth, scale=scale, point_weight=point_weight, linear_fit=False, n_threads=1)
    return np.asarray(mesh.vertices).copy(), np.asarray(mesh.triangles).copy(), np.asarray(dens).copy()


def poisson_pymeshlab(points, normals, depth: int = 8, scale: float = 2.0, point_weight: float = 4.0):
    """pymeshlab screened Poisson (threads=1). Returns (vertices, faces, density) (density from vertex quality)."""
    pymeshlab = require("pymeshlab", "--recon pymeshlab")

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(points, dtype=np.float64),
                               v_normals_matrix=np.asarray(normals, dtype=np.float64)))
    ms.generate_surface_reconstruction_screened_poisson(depth=depth, scale=scale, pointweight=point_weight,
                                                        threads=1, preclean=True)
    m = ms.current_mesh()
    v = m.vertex_matrix().copy()
    try:
        q = m.vertex_quality_array().copy()
    except Exception:  # no quality stored: treat every vertex as dense
        q = np.ones(len(v))
    return v, m.face_matrix().astype(np.int64).copy(), q


def trim_and_clean(vertices, faces, density, points, density_quantile: float = 0.05,
                   min_share: float = 0.02) -> tuple[trimesh.Trimesh, dict]:
    """Low-density trimming that keeps the mesh watertight, then clean-up.

    Trimming works per connected component (cutting vertices out would open holes): the largest component
    is kept, another one when it is watertight, is the nearest surface of >= ``min_share`` of the prior
    points and its median density is above the ``density_quantile`` of all vertices. Coincident vertices
    are merged and faces that become degenerate by index (or duplicated) are dropped, which keeps a closed
    surface closed; the winding is made consistent and outward (positive volume).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    dens = np.asarray(density, dtype=np.float64)
    m = trimesh.Trimesh(v, f, process=False)
    labels = trimesh.graph.connected_component_labels(m.face_adjacency, node_count=len(f))
    n_comp = int(labels.max()) + 1 if len(labels) else 0
    thresh = float(np.quantile(dens, density_quantile)) if len(dens) else 0.0
    keep_faces = np.ones(len(f), dtype=bool)
    dropped = []
    if n_comp > 1:
        sizes = np.bincount(labels, minlength=n_comp)
        lo_corner = np.array([v[f[labels == i]].min((0, 1)) for i in range(n_comp)])
        order = sorted(range(n_comp), key=lambda i: (-sizes[i], *np.round(lo_corner[i], 9)))
        tri = closest_surface(m, points)[1]
        share = np.bincount(labels[tri], minlength=n_comp) / len(tri)
        keep_faces[:] = False
        for rank, i in enumerate(order):
            sel = labels == i
            if rank == 0:
                keep_faces |= sel
                continue
            c = trimesh.Trimesh(v, f[sel], process=False)
            if share[i] >= min_share and np.median(dens[np.unique(f[sel])]) > thresh and c.is_watertight:
                keep_faces |= sel
            else:
                dropped.append({"faces": int(sel.sum()), "area": round(float(c.area), 6),
                                "point_share": round(float(share[i]), 6)})
    out = trimesh.Trimesh(v, f[keep_faces], process=False)
    out.merge_vertices(digits_vertex=10)
    out.update_faces(out.unique_faces())
    ok = (out.faces[:, 0] != out.faces[:, 1]) & (out.faces[:, 1] != out.faces[:, 2]) & \
        (out.faces[:, 0] != out.faces[:, 2])
    out.update_faces(ok)
    out.remove_unreferenced_vertices()
    if not out.is_winding_consistent:
        trimesh.repair.fix_winding(out)
    if out.volume < 0:
        out.invert()
    out = trimesh.Trimesh(np.ascontiguousarray(out.vertices, dtype=np.float64),
                          np.ascontiguousarray(out.faces, dtype=np.int64), process=False)
    return out, {"components_kept": n_comp - len(dropped), "components_dropped": dropped,
                 "density_threshold": thresh}


def decimate(mesh: trimesh.Trimesh, max_faces: int) -> trimesh.Trimesh:
    """Quadric edge-collapse (open3d, deterministic) to at most ``max_faces`` faces."""
    if len(mesh.faces) <= max_faces:
        return mesh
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


def build_consensus(points: np.ndarray, depth: int = 8, recon: str = "open3d", category: str | None = None,
                    radii=CLOSING_RADII,
                    delta: float = 0.0045, grid: float = 0.004, taubin: int = 10, max_dist: float = 0.01,
                    n_samples: int = 20000, max_faces: int = 60000) -> tuple[trimesh.Trimesh, dict]:
    """Prior points (n, 3) NOCS -> watertight consensus Trimesh (NOCS) and an info dict.

    Closed solid of the points (:mod:`solid`: closing radius r from ``radii``, skin ``delta``, grid spacing
    ``grid``) -> ``n_samples`` oriented surface points (normals = field gradient, outward) -> screened
    Poisson (``depth``) -> component trimming -> quadric decimation to <= ``max_faces`` -> ``taubin`` Taubin
    smoothing iterations. The first r whose mesh is watertight, manifold and passes
    :func:`ivfc_tools.prior.topology.check` for ``category`` (tolerance ``max_dist``) wins; otherwise the closed one
    within the tolerances, then the one with the expected topology or the
    genus nearest to it, then the one with the smallest mean distance. The info dict holds every
    attempt's topology and failures (``attempts``).
    """
    if recon not in RECONSTRUCTORS:
        raise ValueError(f"unknown reconstructor {recon!r} (expected one of {', '.join(RECONSTRUCTORS)})")
    from . import solid, topology

    pts = np.asarray(points, dtype=np.float64)
    fn = poisson_open3d if recon == "open3d" else poisson_pymeshlab
    best = None
    attempts = []
    for attempt, r in enumerate(radii):
        field = solid.closing_field(pts, r=r, delta=delta, h=grid)
        q, n = solid.surface_samples(field, max_points=n_samples)
        v, f, dens = fn(q, n, depth=depth, scale=1.3, point_weight=4.0)
        if len(f) == 0:
            continue
        mesh, info = trim_and_clean(v, f, dens, pts)
        info.update(max_faces=max_faces, recon=recon, depth=depth, closing_radius=r, skin=delta, grid=grid,
                    samples=int(len(q)), taubin_iterations=taubin, poisson_scale=1.3, poisson_point_weight=4.0,
                    attempt=attempt, poisson_faces=int(len(mesh.faces)))
        ok = bool(mesh.is_watertight and is_manifold(mesh))
        if ok:  # decimate and smooth only a closed surface (both keep it closed; checked again below)
            mesh = decimate(mesh, max_faces)
            if taubin:
                trimesh.smoothing.filter_taubin(mesh, lamb=0.5, nu=0.53, iterations=taubin)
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
    if best is None:
        raise ValueError("Poisson reconstruction produced no faces")
    best[2]["attempts"] = attempts
    return best[1], best[2]
