"""Per-category report numbers and ``preview.png`` (mesh from three views with the prior points)."""
from __future__ import annotations

import numpy as np
import trimesh

from .chamfer import chamfer_distance, mean_chamfer
from .consensus import closest_surface, is_manifold


def mesh_report(mesh: trimesh.Trimesh, prior: np.ndarray, clouds=None, seed: int = 0) -> dict:
    """Geometry checks of a consensus mesh against its prior points (n, 3) and instance clouds (m, k, 3)."""
    d = closest_surface(mesh, prior)[0]
    surf = trimesh.sample.sample_surface(mesh, len(prior), seed=seed)[0]
    lo, hi = mesh.bounds
    rep = {
        "watertight": bool(mesh.is_watertight),
        "manifold": bool(is_manifold(mesh)),
        "winding_consistent": bool(mesh.is_winding_consistent),
        "volume": float(mesh.volume),
        "vertices": int(len(mesh.vertices)),
        "faces": int(len(mesh.faces)),
        "prior_to_mesh_mean": float(d.mean()),
        "prior_to_mesh_max": float(d.max()),
        "chamfer_prior_mesh": chamfer_distance(prior, surf),
        "bbox_extents": [float(x) for x in hi - lo],
        "bbox_center": [float(x) for x in (hi + lo) / 2],
        "prior_bbox_extents": [float(x) for x in np.ptp(prior, axis=0)],
    }
    if clouds is not None and len(clouds):
        rep["mean_chamfer_to_instances"] = mean_chamfer(prior, clouds)
        rep["mean_chamfer_mesh_to_instances"] = mean_chamfer(surf, clouds)
    return rep


def save_preview(path, mesh: trimesh.Trimesh, prior: np.ndarray, title: str = "", max_faces: int = 6000) -> None:
    """PNG: three views (front, side, top) of the mesh coloured by NOCS + 0.5, prior points overlaid.

    At most ``max_faces`` faces are drawn (a quadric-decimated copy), which keeps matplotlib fast."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from .consensus import decimate

    small = decimate(mesh, max_faces)
    tri = small.vertices[small.faces]
    col = np.clip(tri.mean(1) + 0.5, 0, 1)
    fig = plt.figure(figsize=(9, 3.2), dpi=80)
    for i, (elev, azim, name) in enumerate([(15, -60, "3/4"), (0, -90, "front (+z)"), (90, -90, "top (+y)")]):
        ax = fig.add_subplot(1, 3, i + 1, projection="3d")
        # NOCS y is up: plot (x, z, y) so matplotlib's vertical axis is y
        ax.add_collection3d(Poly3DCollection(tri[:, :, [0, 2, 1]], facecolors=col, edgecolors="none", alpha=0.6))
        ax.scatter(prior[:, 0], prior[:, 2], prior[:, 1], s=0.6, c="k")
        ax.set_xlim(-0.5, 0.5), ax.set_ylim(-0.5, 0.5), ax.set_zlim(-0.5, 0.5)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=elev, azim=azim)
        ax.set_title(name, fontsize=8)
        ax.set_axis_off()
    fig.suptitle(title, fontsize=9)
    fig.savefig(path, format="png", metadata={"Software": None})
    plt.close(fig)
