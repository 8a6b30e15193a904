"""Geometry checks of the procedural NOCS-frame meshes (ivfc_tools.synth.shapes)."""
import numpy as np
import pytest
import trimesh

from ivfc_tools.conventions import CATEGORIES, SYMMETRIC
from ivfc_tools.synth.shapes import N_AROUND, make_shape, part_names, sample_metric_diagonal

SEEDS = range(6)
_CACHE: dict = {}


def shape(cat, seed):
    if (cat, seed) not in _CACHE:
        _CACHE[cat, seed] = make_shape(cat, np.random.default_rng(seed))
    return _CACHE[cat, seed]


def part_vertices(s, label):
    return s.mesh.vertices[np.unique(s.mesh.faces[s.part == label])]


def full_rings(h, r, n=N_AROUND):
    """True if the points (height h, radius r about the axis) form whole rings: at every height each
    non-zero radius occurs a multiple of n times (the radial profile is the same at all angles)."""
    keys = np.stack([np.round(h, 8), np.round(r, 8)], 1)
    uniq, counts = np.unique(keys, axis=0, return_counts=True)
    on_axis = uniq[:, 1] == 0
    return bool(np.all(counts[~on_axis] % n == 0) and on_axis.sum() <= 2 and len(uniq) < len(h) / n + 3)


@pytest.mark.parametrize("cat", CATEGORIES)
def test_nocs_frame_and_mesh_quality(cat):
    for seed in SEEDS:
        s = shape(cat, seed)
        m = s.mesh
        lo, hi = m.bounds
        assert np.abs((lo + hi) / 2).max() < 1e-9
        assert abs(np.linalg.norm(hi - lo) - 1.0) < 1e-9
        assert 1000 <= len(m.faces) <= 8000
        assert s.part.shape == (len(m.faces),) and s.part.dtype.kind == "i"
        assert set(np.unique(s.part)) == set(range(len(part_names(cat))))  # every named part exists
        assert m.area_faces.min() > 1e-10  # no degenerate faces
        assert m.is_winding_consistent
        # every connected piece is a closed surface wound outward (cups are closed thin-walled solids)
        pieces = m.split(only_watertight=False)
        assert all(p.is_watertight for p in pieces)
        assert all(p.volume > 0 for p in pieces)
        assert m.volume > 0


@pytest.mark.parametrize("cat", sorted(SYMMETRIC))
def test_symmetric_about_y(cat):
    for seed in SEEDS:
        v = shape(cat, seed).mesh.vertices
        # the vertex set is invariant under a quarter turn about y ...
        q = v @ np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]).T
        tree = trimesh.points.PointCloud(v).kdtree
        dist, _ = tree.query(q)
        assert dist.max() < 1e-9
        # ... and the radius is the same all around every ring (profile constant across angles)
        assert full_rings(v[:, 1], np.hypot(v[:, 0], v[:, 2]))


def test_cups_are_hollow():
    """Mugs and bowls have an interior: straight down the axis one crosses only a thin floor."""
    for cat in ("mug", "bowl"):
        for seed in SEEDS:
            m = shape(cat, seed).mesh
            hits, _, _ = m.ray.intersects_location([[0.0, 1.0, 0.0]], [[0.0, -1.0, 0.0]])
            ys = np.sort(hits[:, 1])
            assert len(ys) == 2  # floor top and bottom only
            assert ys[1] - ys[0] < 0.08  # thin floor
            assert m.bounds[1, 1] - ys[1] > 0.1  # deep interior above the floor


def test_mug_handle_on_plus_x():
    for seed in SEEDS:
        s = shape("mug", seed)
        body, handle = part_vertices(s, 0), part_vertices(s, 1)
        assert handle[:, 0].max() > body[:, 0].max() + 0.05
        assert handle[:, 0].mean() > body[:, 0].max()
        assert abs(handle[:, 2].mean()) < 1e-6  # centred on the x-y plane
        assert s.mesh.bounds[1, 0] == pytest.approx(handle[:, 0].max())
        # the handle lies within the body's height
        assert body[:, 1].min() < handle[:, 1].min() and handle[:, 1].max() < body[:, 1].max()
    keys = ["handle_span", "handle_reach", "handle_thickness", "handle_width"]
    vals = np.array([[shape("mug", sd).params[k] for k in keys] for sd in SEEDS])
    assert np.all(vals.std(0) > 0.05 * vals.mean(0))


def test_laptop_screen_at_minus_x_hinge():
    for seed in SEEDS:
        s = shape("laptop", seed)
        base, screen, keys = part_vertices(s, 0), part_vertices(s, 1), part_vertices(s, 2)
        # keyboard base at the bottom, horizontal; keys on top of it
        assert base[:, 1].min() == pytest.approx(s.mesh.bounds[0, 1])
        assert base[:, 1].max() - base[:, 1].min() < 0.1
        assert keys[:, 1].min() > base[:, 1].min() and keys[:, 1].mean() > base[:, 1].max() - 0.01
        # screen rises from a hinge on the -x side, spanning the width along z
        assert screen[:, 1].max() > base[:, 1].max() + 0.2
        low = screen[screen[:, 1] < screen[:, 1].min() + 0.02]
        assert low[:, 0].mean() < base[:, 0].min() + 0.05
        assert np.ptp(screen[:, 2]) == pytest.approx(np.ptp(base[:, 2]), rel=0.02)
        # open angle from the base: direction of the screen's long axis in the x-y plane
        top = screen[screen[:, 1] > screen[:, 1].max() - 0.02]
        d = top[:, :2].mean(0) - low[:, :2].mean(0)
        ang = np.rad2deg(np.arctan2(d[1], d[0]))
        assert 90.0 < ang < 140.0
        assert ang == pytest.approx(s.params["open_angle_deg"], abs=4.0)


def test_camera_lens_towards_plus_x():
    for seed in SEEDS:
        s = shape("camera", seed)
        body, lens = part_vertices(s, 0), part_vertices(s, 1)
        assert lens[:, 0].max() == pytest.approx(s.mesh.bounds[1, 0])
        assert lens[:, 0].max() > body[:, 0].max() + 0.03
        # the lens is a revolution about an x-parallel axis
        c = (lens[:, 1:].max(0) + lens[:, 1:].min(0)) / 2
        rad = np.linalg.norm(lens[:, 1:] - c, axis=1)
        assert full_rings(lens[:, 0], rad)
        assert np.abs(c - (lens[lens[:, 0] == lens[:, 0].max()][:, 1:]).mean(0)).max() < 1e-9
        ext = np.ptp(body, axis=0)
        assert ext[2] > ext[1] and ext[2] > ext[0]  # body width along z
        grip, button = part_vertices(s, 2), part_vertices(s, 3)
        assert grip[:, 2].mean() > 0 and button[:, 1].min() > body[:, 1].mean()


@pytest.mark.parametrize("cat", CATEGORIES)
def test_intra_class_variation(cat):
    ext = np.array([np.ptp(shape(cat, sd).mesh.vertices, axis=0) for sd in SEEDS])
    # normalized extents (unit diagonal) really differ between instances
    assert np.ptp(ext, axis=0).max() > 0.08
    pairwise = np.linalg.norm(ext[:, None] - ext[None], axis=-1)[np.triu_indices(len(ext), 1)]
    assert np.median(pairwise) > 0.02


def test_bottle_kinds_cover_profiles():
    kinds = {make_shape("bottle", np.random.default_rng(sd)).params["kind"] for sd in range(40)}
    assert kinds == {"wine", "water", "sauce", "jar", "beer"}


@pytest.mark.parametrize("cat", CATEGORIES)
def test_deterministic(cat):
    a, b = make_shape(cat, np.random.default_rng(7)), make_shape(cat, np.random.default_rng(7))
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices) and np.array_equal(a.mesh.faces, b.mesh.faces)
    assert np.array_equal(a.part, b.part) and a.params == b.params
    c = make_shape(cat, np.random.default_rng(8))
    assert a.params != c.params
    assert a.mesh.vertices.shape != c.mesh.vertices.shape or not np.allclose(a.mesh.vertices, c.mesh.vertices)


def test_metric_diagonals_and_api():
    rng = np.random.default_rng(0)
    ranges = {"bottle": (0.20, 0.32), "bowl": (0.15, 0.25), "camera": (0.12, 0.20), "can": (0.12, 0.20),
              "laptop": (0.35, 0.50), "mug": (0.12, 0.18)}
    for cat, (lo, hi) in ranges.items():
        d = np.array([sample_metric_diagonal(cat, rng) for _ in range(200)])
        assert lo <= d.min() and d.max() <= hi and np.ptp(d) > 0.5 * (hi - lo)
    assert part_names("mug") == ("body", "handle")
    assert part_names("laptop")[1:] == ("screen", "keyboard")
    with pytest.raises(ValueError, match="unknown category"):
        make_shape("chair", rng)
    import json
    json.dumps(make_shape("camera", rng).params)
