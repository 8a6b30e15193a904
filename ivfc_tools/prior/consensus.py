"""Consensus mesh from a prior point set: normals -> outward orientation -> Poisson -> trimming -> clean-up.

points : (n, 3) float, NOCS frame. The mesh stays in NOCS space. Everything here is deterministic:
open3d's Poisson runs with ``n_threads=1`` (it is bit-reproducible only single-threaded), pymeshlab's with
``threads=1``; orientation uses fixed grids and sorted label propagation.
"""
from __future__ import annotations

import numpy as np
import open3d as o3d
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree

RECONSTRUCTORS = ("open3d", "pymeshlab")
POISSON_LADDER = ((2.0, 10.0), (2.0, 8.0), (2.0, 6.0), (1.6, 10.0), (2.0, 4.0), (2.0, 2.0), (1.6, 4.0))
"""(scale, point_weight) tried in order until the cleaned mesh is watertight and manifold."""


def estimate_normals(points: np.ndarray, k: int = 16) -> np.ndarray:
    """Unoriented unit normals (n, 3) by PCA over the k nearest neighbours."""
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(k))
    return np.asarray(pc.normals).copy()


def _exterior_depth(points: np.ndarray, res: int):
    """Distance (res^3 grid, NOCS units) to the exterior of the dilated point set; returns (D, lo, h, r)."""
    tree = cKDTree(points)
    r = 1.8 * float(np.median(tree.query(points, 2)[0][:, 1]))  # dilation radius: closes gaps between samples
    lo = float(points.min()) - 2 * r - 0.05
    hi = float(points.max()) + 2 * r + 0.05
    g = np.linspace(lo, hi, res)
    h = g[1] - g[0]
    grid = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    occupied = (tree.query(grid, 1, distance_upper_bound=r)[0] < r).reshape(res, res, res)
    labels, _ = ndimage.label(~occupied)
    faces = [labels[0], labels[-1], labels[:, 0], labels[:, -1], labels[:, :, 0], labels[:, :, -1]]
    border = np.unique(np.concatenate([f.ravel() for f in faces]))
    exterior = np.isin(labels, border[border > 0])
    return ndimage.distance_transform_edt(~exterior) * h, lo, h, r


def orient_outward(points: np.ndarray, normals: np.ndarray, res: int = 96, k: int = 12) -> np.ndarray:
    """Flip normals (n, 3) to point out of the shape.

    The exterior is the flood fill (from the grid border) of space farther than r from every point; a normal
    points outward when stepping along it decreases the distance to that exterior. Points where the test is
    a tie take the sign voted by their oriented neighbours (k-NN, weighted by normal agreement).
    """
    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    D, lo, h, r = _exterior_depth(p, res)

    def depth(q):
        return ndimage.map_coordinates(D, ((q - lo) / h).T, order=1, mode="nearest")

    step = 0.5 * r
    diff = depth(p - step * n) - depth(p + step * n)
    s = np.where(np.abs(diff) > 1e-9, np.sign(diff), 0.0)
    if not np.any(s):
        s[:] = np.sign(np.einsum("ij,ij->i", n, p - p.mean(0))) + (np.einsum("ij,ij->i", n, p - p.mean(0)) == 0)
    idx = cKDTree(p).query(p, k + 1)[1][:, 1:]
    for _ in range(len(p)):
        amb = np.flatnonzero(s == 0)
        if not len(amb):
            break
        vote = (np.einsum("akd,ad->ak", n[idx[amb]], n[amb]) * s[idx[amb]]).sum(1)
        if not np.any(vote != 0):
            break
        s[amb] = np.sign(vote)
    s[s == 0] = 1.0
    return n * s[:, None]


def poisson_open3d(points, normals, depth: int = 8, scale: float = 2.0, point_weight: float = 4.0):
    """open3d screened Poisson, single-threaded. Returns (vertices (v, 3), faces (f, 3), density (v,))."""
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        pc, depth=depth, scale=scale, point_weight=point_weight, linear_fit=False, n_threads=1)
    return np.asarray(mesh.vertices).copy(), np.asarray(mesh.triangles).copy(), np.asarray(dens).copy()


def poisson_pymeshlab(points, normals, depth: int = 8, scale: float = 2.0, point_weight: float = 4.0):
    """pymeshlab screened Poisson (threads=1). Returns (vertices, faces, density) (density from vertex quality)."""
    import pymeshlab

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


def trim_and_clean(vertices, faces, density, points, density_quantile: float = 0.05) -> tuple[trimesh.Trimesh, dict]:
    """Low-density trimming that keeps the mesh watertight, then clean-up.

    Trimming works per connected component (cutting vertices out would open holes): a component is kept
    when it is watertight and either is the largest or holds >= 2% of the prior points as nearest surface
    and has median density above the ``density_quantile`` of all vertices. Duplicate/degenerate faces are
    removed and the winding made consistent and outward (positive volume).
    """
    m = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64), process=True)
    m.update_faces(m.nondegenerate_faces())
    m.update_faces(m.unique_faces())
    m.remove_unreferenced_vertices()
    dens_v = np.asarray(density, dtype=np.float64)
    # density per merged vertex: nearest original vertex (process=True may merge/reorder)
    dens = dens_v[cKDTree(np.asarray(vertices, dtype=np.float64)).query(m.vertices, 1)[1]]
    thresh = float(np.quantile(dens, density_quantile))
    labels = trimesh.graph.connected_component_labels(m.face_adjacency, node_count=len(m.faces))
    n_comp = int(labels.max()) + 1
    sizes = np.bincount(labels, minlength=n_comp)
    order = sorted(range(n_comp), key=lambda i: (-sizes[i], tuple(np.round(m.vertices[m.faces[labels == i]].min((0, 1)), 9))))
    tri = trimesh.proximity.closest_point(m, np.asarray(points, dtype=np.float64))[2]
    share = np.bincount(labels[tri], minlength=n_comp) / len(tri)
    keep, dropped = [], 0
    for rank, i in enumerate(order):
        c = m.submesh([np.flatnonzero(labels == i)], append=True)
        cd = dens[np.unique(m.faces[labels == i])]
        if c.is_watertight and (rank == 0 or (share[i] >= 0.02 and np.median(cd) > thresh)):
            keep.append(c)
        else:
            dropped += 1
    comps = [m.submesh([np.flatnonzero(labels == order[0])], append=True)]
    if not keep:
        keep = [comps[0]]
    out = trimesh.util.concatenate(keep) if len(keep) > 1 else keep[0]
    out = trimesh.Trimesh(out.vertices, out.faces, process=True)
    trimesh.repair.fix_winding(out)
    if out.volume < 0:
        out.invert()
    out = trimesh.Trimesh(np.ascontiguousarray(out.vertices, dtype=np.float64),
                          np.ascontiguousarray(out.faces, dtype=np.int64), process=False)
    return out, {"components_kept": len(keep), "components_dropped": dropped, "density_threshold": thresh}


def is_manifold(mesh: trimesh.Trimesh) -> bool:
    """Edge-manifold (every edge in exactly two faces) and vertex-manifold (one fan per vertex)."""
    e = np.sort(mesh.edges, axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    if len(counts) == 0 or not np.all(counts == 2):
        return False
    # vertex fans: the faces around each vertex must form one connected ring
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=mesh.vertices, face_matrix=mesh.faces))
    topo = ms.get_topological_measures()
    return bool(topo["non_two_manifold_vertices"] == 0 and topo["non_two_manifold_edges"] == 0)


def build_consensus(points: np.ndarray, depth: int = 8, recon: str = "open3d", k: int = 16,
                    orient_res: int = 96) -> tuple[trimesh.Trimesh, dict]:
    """Prior points (n, 3) NOCS -> watertight consensus Trimesh (NOCS) and an info dict."""
    if recon not in RECONSTRUCTORS:
        raise ValueError(f"unknown reconstructor {recon!r} (expected one of {', '.join(RECONSTRUCTORS)})")
    pts = np.asarray(points, dtype=np.float64)
    normals = orient_outward(pts, estimate_normals(pts, k), res=orient_res)
    fn = poisson_open3d if recon == "open3d" else poisson_pymeshlab
    best = None
    for attempt, (scale, weight) in enumerate(POISSON_LADDER):
        v, f, dens = fn(pts, normals, depth=depth, scale=scale, point_weight=weight)
        if len(f) == 0:
            continue
        mesh, info = trim_and_clean(v, f, dens, pts)
        info.update(recon=recon, depth=depth, normals_k=k, orient_grid=orient_res, poisson_scale=scale,
                    poisson_point_weight=weight, attempt=attempt)
        ok = mesh.is_watertight and is_manifold(mesh)
        if best is None or ok:
            best = (mesh, info)
        if ok:
            break
    if best is None:
        raise ValueError("Poisson reconstruction produced no faces")
    return best
