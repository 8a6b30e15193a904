"""Test shapes for the prior tests (NOCS-sized, y up): an open mug with a handle, a closed can."""
from __future__ import annotations

import numpy as np
import trimesh


def y_up(m: trimesh.Trimesh) -> trimesh.Trimesh:
    """Rotate a z-up trimesh primitive so that its axis is NOCS y (in place; returns it)."""
    return m.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))


def keep(m: trimesh.Trimesh, sel) -> trimesh.Trimesh:
    """The faces of m where sel(face centres (f, 3)) is true."""
    return trimesh.Trimesh(m.vertices, m.faces[sel(m.triangles_center)], process=False)


def mug(handle: bool = True) -> tuple[trimesh.Trimesh, trimesh.Trimesh | None]:
    """(mug, its handle part) y up: open cup of radius 0.25 (wall 0.03, height 0.55, rim at y = 0.275) and, when
    ``handle``, a ring (major radius 0.12, tube 0.018) in the x-y plane centred at x = 0.34 outside the wall.
    Not watertight (separate pieces); sample it."""
    outer = trimesh.creation.cylinder(radius=0.25, height=0.55, sections=96)
    inner = trimesh.creation.cylinder(radius=0.22, height=0.52, sections=96).apply_translation([0, 0, 0.03])
    below = lambda c: c[:, 2] < 0.27  # noqa: E731  (top caps off: an open cup)
    parts = [keep(outer, below), keep(inner, below),
             trimesh.creation.annulus(0.22, 0.25, 0.005, sections=96).apply_translation([0, 0, 0.2725])]
    ring = None
    if handle:
        ring = trimesh.creation.torus(0.12, 0.018, major_sections=64, minor_sections=16)
        ring.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        ring.apply_translation([0.34, 0, 0])
        ring = keep(ring, lambda c: c[:, 0] > 0.25)  # the part outside the wall
        parts.append(ring)
    return y_up(trimesh.util.concatenate(parts)), ring


def voxel_mug(handle: bool = True, h: float = 0.01) -> trimesh.Trimesh:
    """A closed 2-manifold mug y up (genus 1 with the handle, 0 without): the boundary of voxels of spacing ``h``
    (centres on the grid h * i - 0.5, so the planes x, y, z = 0 pass through voxel centres) of a cup (wall radii
    0.22-0.25, |y| <= 0.275, bottom 0.03 thick) and a handle ring in the x-y plane (centre x = 0.34, major radius
    0.12, tube radius 0.025) joined to the wall."""
    from ivfc_tools.prior import surface

    a = np.arange(int(round(1 / h)) + 1) * h - 0.5
    x, y, z = np.meshgrid(a, a, a, indexing="ij")
    r = np.hypot(x, z)
    b = ((r >= 0.22) & (r <= 0.25) & (np.abs(y) <= 0.275)) | ((r <= 0.25) & (y >= -0.275) & (y <= -0.245))
    if handle:
        b |= (np.hypot(np.hypot(x - 0.34, y) - 0.12, z) <= 0.025) & (r >= 0.235)
    corner, faces = surface.boundary_mesh(surface.make_well_composed(b, np.zeros(b.shape)))
    return trimesh.Trimesh((corner - 0.5) * h - 0.5, faces, process=False)
