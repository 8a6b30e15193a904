"""Topology-preserving thinning: simple-point removal keeps components, tunnels and cavities and well-composedness."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy import ndimage

from ivfc_tools.prior import surface, thinning, topology
from ivfc_tools.prior.consensus import is_manifold


def _topo(w):
    corner, faces = surface.boundary_mesh(w)
    m = trimesh.Trimesh(corner.astype(float), faces, process=False)
    return topology.genus(m), is_manifold(m)


def _nb(cube):
    return np.asarray(cube, dtype=bool).reshape(1, 27)


def test_removable_cases():
    end = np.zeros((3, 3, 3), bool)
    end[1, 1, :] = True  # the centre of a straight 6-run: removing it splits the run
    assert not thinning.removable(_nb(end))[0]
    tip = np.zeros((3, 3, 3), bool)
    tip[1, 1, 1:] = True  # the end of a run
    assert thinning.removable(_nb(tip))[0]
    assert not thinning.removable(_nb(np.ones((3, 3, 3), bool)))[0]  # interior voxel: would open a cavity
    alone = np.zeros((3, 3, 3), bool)
    alone[1, 1, 1] = True
    assert not thinning.removable(_nb(alone))[0]  # an isolated voxel: would delete a component
    face = np.zeros((3, 3, 3), bool)
    face[:, :, :2] = True  # on a flat face of a slab
    assert thinning.removable(_nb(face))[0]
    ring = np.zeros((3, 3, 3), bool)
    ring[:, :, 1] = True
    ring[1, 1, 1] = True  # the centre of a one-voxel sheet: removing it opens a tunnel
    assert not thinning.removable(_nb(ring))[0]


@pytest.mark.parametrize("seed", range(4))
def test_thinning_random_solids_keeps_topology_and_manifold(seed):
    rng = np.random.default_rng(seed)
    b = np.pad(ndimage.binary_dilation(rng.random((18, 18, 18)) < 0.03, iterations=2), 1)
    f = rng.random(b.shape)
    w = surface.make_well_composed(b, f)
    before, ok = _topo(w)
    assert ok and before["genus"] > 5  # tunnels and cavities to keep
    th, removed = thinning.thin(w, np.zeros_like(w), priority=f)
    after, ok2 = _topo(th)
    assert ok2 and after == before
    assert removed == w.sum() - th.sum() and removed > 0.6 * w.sum()
    assert np.array_equal(surface.make_well_composed(th, f), th)  # still well-composed
    assert ndimage.label(th)[1] == ndimage.label(w)[1]


def test_thinning_a_ring_toward_a_cut_ring_keeps_the_handle_and_the_target():
    """A thick voxel torus thinned toward a C-shaped target (the torus with a gap): genus 1 stays (a bridge is
    left in the gap) and every target voxel stays."""
    a = np.arange(44) - 21.5
    x, y, z = np.meshgrid(a, a, a[12:32], indexing="ij")
    thick = np.pad(np.hypot(np.hypot(x, y) - 12, z) < 7, 1)
    target = np.pad((np.hypot(np.hypot(x, y) - 12, z) < 3) & ~((x > 0) & (np.abs(y) < 4)), 1)
    w = surface.make_well_composed(thick, np.zeros(thick.shape))
    th, _ = thinning.thin(w, target, priority=ndimage.distance_transform_edt(~target))
    assert _topo(th)[0]["genus"] == 1 and _topo(th)[1]
    assert np.all(th[target])
    # away from the gap the result is the target (the thick shell is gone)
    far = x < -4
    assert np.array_equal(th[1:-1, 1:-1, 1:-1][far], target[1:-1, 1:-1, 1:-1][far])
