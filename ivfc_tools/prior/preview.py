"""``preview.png`` of a consensus mesh: shaded views, cross-sections through the NOCS planes, the prior points.

Layout (2 rows x 4 panels, :data:`SIZE` pixels, each panel ~300 px with the object filling it):

* row 1: the mesh alone, orthographic and flat-shaded (Lambert, one light fixed in the camera frame, upper
  left front), seen from the front (+z), the side (+x, a mug's handle side), the top (+y) and a 3/4 view;
* row 2: the sections of the mesh by the planes x = 0, y = 0 and z = 0 (NOCS), drawn in the side, top and front
  view frames (closed loops black, open polylines red with their ends marked: a hole in the surface), and the
  prior points alone in the 3/4 view, coloured by NOCS + 0.5.

A missing handle is a missing loop in the y = 0 and z = 0 sections, a holey lid an open polyline in the x = 0 and
z = 0 sections. Deterministic bytes: fixed size, dpi and views, the Agg backend, no Software metadata.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

SIZE = (1280, 680)
"""(width, height) of preview.png in pixels."""
_DPI = 100
_LIGHT = np.array([-0.4, 0.6, 0.7]) / np.linalg.norm([-0.4, 0.6, 0.7])  # toward the light, camera frame
_BASE = np.array([0.78, 0.80, 0.86])


def view_rotation(toward_viewer, up) -> np.ndarray:
    """(3, 3) rotation NOCS -> camera (x right, y up, z toward the viewer) of an orthographic view from the
    direction ``toward_viewer`` (NOCS, from the object to the eye) with ``up`` projected to the image's up."""
    z = np.asarray(toward_viewer, dtype=np.float64)
    z = z / np.linalg.norm(z)
    x = np.cross(up, z)
    x = x / np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


VIEWS = {
    "front (+z)": view_rotation([0, 0, 1], [0, 1, 0]),
    "side (+x)": view_rotation([1, 0, 0], [0, 1, 0]),
    "top (+y)": view_rotation([0, 1, 0], [0, 0, -1]),
    "3/4": view_rotation([1.0, 0.9, 1.4], [0, 1, 0]),
}
"""Shaded views: name -> rotation NOCS -> camera."""
SECTION_VIEW = {0: "side (+x)", 1: "top (+y)", 2: "front (+z)"}
"""Section by the plane <axis> = 0 is drawn in the frame of the view looking along that axis."""


@dataclass
class Loop:
    """One connected piece of a plane section: ``points`` (k, 3) NOCS in order along it; ``closed`` when it
    returns to its start (every crossed edge has two crossed faces), else an open polyline ending at a hole."""

    points: np.ndarray
    closed: bool


def section_loops(mesh: trimesh.Trimesh, axis: int, offset: float = 0.0) -> list[Loop]:
    """The section of ``mesh`` by the plane ``xyz[axis] = offset`` (NOCS) as loops and open polylines.

    Each mesh edge with its ends on opposite sides (a vertex on the plane counts as below) gives one point;
    each face with two such edges joins them. Pieces are the connected components of that graph, longest first.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    if len(f) == 0:
        return []
    d = v[:, axis] - offset
    e = np.sort(f[:, [[0, 1], [1, 2], [2, 0]]], axis=2).reshape(-1, 2)
    edges, inv = np.unique(e, axis=0, return_inverse=True)
    inv = inv.reshape(-1, 3)
    above = d > 0
    crossing = above[edges[:, 0]] != above[edges[:, 1]]
    fc = crossing[inv]
    faces2 = np.flatnonzero(fc.sum(1) == 2)
    if len(faces2) == 0:
        return []
    pair = np.sort(np.where(fc[faces2], inv[faces2], -1), axis=1)[:, 1:]  # the two crossed edges of each face
    nodes = np.flatnonzero(crossing)
    local = np.full(len(edges), -1)
    local[nodes] = np.arange(len(nodes))
    a, b = local[pair[:, 0]], local[pair[:, 1]]
    n = len(nodes)
    g = coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)).tocsr()
    g = (g + g.T).tocsr()
    deg = np.diff(g.indptr)
    d0, d1 = d[edges[nodes, 0]], d[edges[nodes, 1]]
    t = (d0 / (d0 - d1))[:, None]
    pts = v[edges[nodes, 0]] * (1 - t) + v[edges[nodes, 1]] * t
    ncomp, lab = connected_components(g, directed=False)
    out = []
    seen = np.zeros(n, bool)
    for c in range(ncomp):
        members = np.flatnonzero(lab == c)
        ends = members[deg[members] == 1]
        start = int(ends[0]) if len(ends) else int(members[0])
        order = [start]
        seen[start] = True
        cur = start
        while True:
            nxt = [j for j in g.indices[g.indptr[cur]:g.indptr[cur + 1]] if not seen[j]]
            if not nxt:
                break
            cur = int(nxt[0])
            seen[cur] = True
            order.append(cur)
        closed = bool(np.all(deg[members] == 2))
        p = pts[order]
        out.append(Loop(np.concatenate([p, p[:1]]) if closed else p, closed))
    return sorted(out, key=lambda lp: -float(np.linalg.norm(np.diff(lp.points, axis=0), axis=1).sum()))


def shaded_faces(mesh: trimesh.Trimesh, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(triangles (f, 3, 2) in image coordinates, RGB (f, 3)) in back-to-front order for the view ``rot``:
    Lambert shading of each face by the fixed light (ambient 0.25)."""
    tri = np.asarray(mesh.vertices)[np.asarray(mesh.faces)] @ rot.T
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    shade = 0.25 + 0.75 * np.clip(n @ _LIGHT, 0, 1)
    order = np.argsort(tri[:, :, 2].mean(1), kind="stable")  # far first (painter's algorithm)
    return tri[order][:, :, :2], _BASE[None] * shade[order, None]


def _frame(ax, xy: np.ndarray, title: str) -> None:
    """Equal-aspect limits hugging the points (n, 2) with a 6 % margin; no axes."""
    lo, hi = xy.min(0), xy.max(0)
    c, h = (lo + hi) / 2, max(float((hi - lo).max()) / 2 * 1.06, 1e-3)
    ax.set_xlim(c[0] - h, c[0] + h)
    ax.set_ylim(c[1] - h, c[1] + h)
    ax.set_aspect("equal")
    ax.set_axis_off()
    ax.set_title(title, fontsize=9)


def save_preview(path, mesh: trimesh.Trimesh, prior: np.ndarray, title: str = "", max_faces: int = 6000) -> None:
    """Write preview.png (layout in the module doc). The shaded views draw at most ``max_faces`` faces (a
    quadric-decimated copy, which keeps matplotlib fast); the sections use the full mesh."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection, PolyCollection

    from .consensus import decimate

    small = decimate(mesh, max_faces)
    verts = np.asarray(mesh.vertices)
    fig, axes = plt.subplots(2, 4, figsize=(SIZE[0] / _DPI, SIZE[1] / _DPI), dpi=_DPI)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.9, wspace=0.04, hspace=0.12)
    for ax, (name, rot) in zip(axes[0], VIEWS.items()):
        tri, col = shaded_faces(small, rot)
        ax.add_collection(PolyCollection(tri, facecolors=col, edgecolors=col, linewidths=0.2))
        _frame(ax, (verts @ rot.T)[:, :2], name)
    for ax, axis in zip(axes[1], (0, 1, 2)):
        rot = VIEWS[SECTION_VIEW[axis]]
        loops = section_loops(mesh, axis)
        closed = [(lp.points @ rot.T)[:, :2] for lp in loops if lp.closed]
        open_ = [(lp.points @ rot.T)[:, :2] for lp in loops if not lp.closed]
        ax.add_collection(LineCollection(closed, colors="k", linewidths=1.0))
        ax.add_collection(LineCollection(open_, colors="r", linewidths=1.6))
        for p in open_:
            ax.plot(p[[0, -1], 0], p[[0, -1], 1], "o", color="r", ms=4)
        _frame(ax, (verts @ rot.T)[:, :2], f"section {'xyz'[axis]}=0 ({SECTION_VIEW[axis].split()[0]} view): "
                                           f"{len(closed)} closed, {len(open_)} open")
    ax = axes[1, 3]
    rot = VIEWS["3/4"]
    q = np.asarray(prior, dtype=np.float64) @ rot.T
    o = np.argsort(q[:, 2], kind="stable")
    ax.scatter(q[o, 0], q[o, 1], s=3, c=np.clip(np.asarray(prior)[o] + 0.5, 0, 1), linewidths=0)
    _frame(ax, np.concatenate([q[:, :2], (verts @ rot.T)[:, :2]]), f"prior points ({len(q)}), 3/4 view")
    fig.suptitle(title, fontsize=11)
    fig.savefig(path, format="png", dpi=_DPI, metadata={"Software": None})
    plt.close(fig)
