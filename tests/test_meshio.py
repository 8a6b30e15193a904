"""ivfc_tools.meshio on deliberately messy model files written by the tests."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from ivfc_tools.meshio import (
    MeshError,
    farthest_point_sampling,
    load_nocs_mesh,
    nocs_points,
    normalize_to_nocs,
    sample_surface,
)

# an axis-aligned box [0,2]x[0,1]x[0,4] with outward winding (1-based OBJ indices)
BOX_V = np.array([[0, 0, 0], [2, 0, 0], [2, 1, 0], [0, 1, 0], [0, 0, 4], [2, 0, 4], [2, 1, 4], [0, 1, 4]], float)


def _box_faces():
    m = trimesh.Trimesh(BOX_V, trimesh.convex.convex_hull(BOX_V).faces, process=False)
    m.fix_normals()
    assert m.volume > 0
    return np.asarray(m.faces)


def _write_obj(path, v, f, header="", extra=""):
    lines = [header] + [f"v {a!r} {b!r} {c!r}" if isinstance(a, str) else f"v {a} {b} {c}" for a, b, c in v]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n" + extra)
    return path


def test_messy_obj_groups_materials_missing_mtl_duplicates_degenerate(tmp_path):
    faces = _box_faces()
    text = ["mtllib does_not_exist.mtl", "o part_a", "g body", "usemtl red"]
    text += [f"v {a} {b} {c}" for a, b, c in BOX_V]
    text += ["vt 0 0", "vt 1 0", "vt 1 1", "vn 0 0 1"]
    half = len(faces) // 2
    text += [f"f {a + 1}/1/1 {b + 1}/2/1 {c + 1}/3/1" for a, b, c in faces[:half]]
    text += ["o part_b", "g lid", "usemtl blue_missing_texture"]
    text += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces[half:]]
    text += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces[:3]]  # duplicates
    text += ["f 1 1 2", "f 1 2 2", "v 1 0 0", "f 1 2 9"]  # degenerate (index and collinear zero-area)
    p = tmp_path / "messy.obj"
    p.write_text("\n".join(text) + "\n")
    m = load_nocs_mesh(p, "flat")
    assert isinstance(m, trimesh.Trimesh) and m.vertices.dtype == np.float64
    assert len(m.faces) == 12  # duplicates and degenerate faces removed, both groups kept
    lo, hi = m.vertices.min(0), m.vertices.max(0)
    np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(hi - lo), 1.0, atol=1e-12)
    np.testing.assert_allclose((hi - lo) / np.linalg.norm(hi - lo), [2, 1, 4] / np.linalg.norm([2, 1, 4]))
    assert m.is_watertight and m.volume > 0
    # "shapenet" applies the same normalization
    np.testing.assert_allclose(load_nocs_mesh(p, "shapenet").vertices, m.vertices)


def test_camera_kind_unflips_z_and_keeps_normals_outward(tmp_path):
    faces = _box_faces()
    v = (BOX_V - BOX_V.mean(0)) / np.linalg.norm([2, 1, 4])
    # NOCS CAMERA files are stored z-flipped, outward-wound in the file's own (mirrored) frame
    stored = v * [1, 1, -1]
    p = _write_obj(tmp_path / "model.obj", stored, faces[:, ::-1])
    raw = trimesh.load(p, process=False)
    assert raw.volume > 0
    m = load_nocs_mesh(p, "camera")
    assert m.volume > 0  # outward again
    np.testing.assert_allclose(np.sort(m.vertices, axis=0), np.sort(v, axis=0), atol=1e-12)
    # a vertex with z > 0 in the file ends at z < 0
    assert np.allclose(m.vertices[np.argmax(stored[:, 2] > 0)][2], -stored[np.argmax(stored[:, 2] > 0)][2])
    n_out = m.face_normals @ np.array([0, 0, 1.0])
    top = m.triangles_center[:, 2] > m.vertices[:, 2].max() - 1e-9
    assert (n_out[top] > 0.99).all()


def test_real_kind_divides_by_extent_norm(tmp_path):
    faces = _box_faces()
    ext = np.array([0.2, 0.1, 0.4])  # metres
    v = BOX_V / 10.0 - ext / 2
    p = _write_obj(tmp_path / "mug_x.obj", v, faces)
    (tmp_path / "mug_x.txt").write_text("0.2 0.1 0.4\n")
    m = load_nocs_mesh(p, "real")
    np.testing.assert_allclose(m.vertices.max(0) - m.vertices.min(0), ext / np.linalg.norm(ext), atol=1e-12)
    other = tmp_path / "ext.txt"
    other.write_text("0.4 0.2 0.8")
    np.testing.assert_allclose(load_nocs_mesh(p, "real", extents_file=other).vertices, m.vertices / 2, atol=1e-12)
    (tmp_path / "mug_x.txt").unlink()
    with pytest.raises(MeshError, match="mug_x.txt"):
        load_nocs_mesh(p, "real")


def test_nocs_kind_is_identity_and_nonwatertight_inconsistent_winding_load(tmp_path):
    faces = _box_faces().copy()
    faces[0] = faces[0][::-1]  # inconsistent winding
    faces = faces[:-1]  # a hole: not watertight
    v = (BOX_V - 1) * 0.1
    m = load_nocs_mesh(_write_obj(tmp_path / "open.obj", v, faces), "nocs")
    np.testing.assert_allclose(np.sort(m.vertices, 0), np.sort(v, 0))
    assert len(m.faces) == 11 and not m.is_watertight
    pts = sample_surface(m, 500, np.random.default_rng(0))
    assert np.abs(trimesh.proximity.signed_distance(m, pts[:50])).max() < 1e-9


@pytest.mark.parametrize("name,content,reason", [
    ("empty.obj", "", "empty file"),
    ("nan.obj", "v 0 0 0\nv nan 0 0\nv 0 1 0\nv 1 1 1\nf 1 3 4\nf 1 2 3\n", "NaN/inf"),
    ("inf.obj", "v 0 0 0\nv inf 0 0\nv 0 1 0\nf 1 2 3\n", "NaN/inf"),
    ("zero.obj", "v 0.3 0.3 0.3\nv 0.3 0.3 0.3\nv 0.3 0.3 0.3\nf 1 2 3\n", "zero extent"),
    ("points_only.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n", ""),
    ("garbage.obj", "this is not\nan obj file at all\n", ""),
    ("flatline.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n", "non-degenerate"),
])
def test_bad_files_raise_one_line_error_naming_the_file(tmp_path, name, content, reason):
    p = tmp_path / name
    p.write_text(content)
    with pytest.raises(MeshError) as ei:
        load_nocs_mesh(p, "flat")
    msg = str(ei.value)
    assert "\n" not in msg and msg.startswith(str(p) + ": ") and reason in msg
    assert isinstance(ei.value, ValueError) and ei.value.path == str(p)


def test_missing_file_and_unknown_kind(tmp_path):
    with pytest.raises(MeshError, match="no such file"):
        load_nocs_mesh(tmp_path / "nope.obj", "flat")
    with pytest.raises(ValueError, match="kind"):
        load_nocs_mesh(tmp_path / "nope.obj", "blender")


def test_ply_and_scene_inputs_concatenate(tmp_path):
    a = trimesh.creation.box(extents=[1, 1, 1])
    b = trimesh.creation.icosphere(subdivisions=1, radius=0.5)
    b.apply_translation([3, 0, 0])
    scene = trimesh.Scene([a, b])
    p = tmp_path / "scene.glb"
    scene.export(p)
    m = load_nocs_mesh(p, "flat")
    assert len(m.faces) == len(a.faces) + len(b.faces)
    ext = m.vertices.max(0) - m.vertices.min(0)
    np.testing.assert_allclose(ext / np.linalg.norm(ext), np.array([4, 1, 1]) / np.linalg.norm([4, 1, 1]), atol=1e-6)


def test_normalize_to_nocs_returns_center_and_scale():
    m = trimesh.Trimesh(BOX_V + [5, -3, 1], _box_faces(), process=False)
    n, c, s = normalize_to_nocs(m)
    np.testing.assert_allclose(c, [6, -2.5, 3])
    assert s == pytest.approx(1 / np.linalg.norm([2, 1, 4]))
    np.testing.assert_allclose((m.vertices - c) * s, n.vertices)


def test_sample_surface_area_weighted_and_seeded():
    # two disjoint triangles, areas 1 : 3
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [5, 0, 0], [8, 0, 0], [5, 2, 0]], float)
    m = trimesh.Trimesh(v, [[0, 1, 2], [3, 4, 5]], process=False)
    p = sample_surface(m, 20000, np.random.default_rng(1))
    frac = np.mean(p[:, 0] >= 5)
    assert abs(frac - 0.75) < 0.015
    left = p[p[:, 0] < 5]
    assert (left[:, 0] >= 0).all() and (left[:, 1] >= 0).all() and (2 * left[:, 0] + left[:, 1] <= 2 + 1e-12).all()
    np.testing.assert_array_equal(p, sample_surface(m, 20000, np.random.default_rng(1)))


def test_fps_covers_better_than_random_and_is_subset():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(4096, 3))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    sub = farthest_point_sampling(pts, 256, seed=3)
    rnd = pts[rng.choice(4096, 256, replace=False)]

    def cover(s):  # largest distance from any point to its nearest sample
        return np.sqrt(((pts[:, None] - s[None]) ** 2).sum(-1).min(1)).max()

    assert cover(sub) < 0.6 * cover(rnd)
    assert (np.isin(sub.view([("", sub.dtype)] * 3), pts.view([("", pts.dtype)] * 3))).all()
    assert len(np.unique(sub, axis=0)) == 256
    np.testing.assert_array_equal(sub, farthest_point_sampling(pts, 256, seed=3))
    with pytest.raises(ValueError):
        farthest_point_sampling(pts[:10], 11)


def test_nocs_points_on_surface_uniform_and_deterministic():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.4)
    p = nocs_points(sphere, np.random.default_rng(7))
    assert p.shape == (1024, 3)
    r = np.linalg.norm(p, axis=1)
    assert np.abs(r - 0.4).max() < 2e-3
    d = np.sqrt(((p[:, None] - p[None]) ** 2).sum(-1))
    np.fill_diagonal(d, np.inf)
    nn = d.min(1)
    assert nn.min() > 0.6 * nn.mean()  # FPS: evenly spread, no clumps (i.i.d. samples give ~0.07)
    np.testing.assert_array_equal(p, nocs_points(sphere, np.random.default_rng(7)))
    q = nocs_points(sphere, np.random.default_rng(7), n_dense=512, n_mid=256, n_out=128)
    assert q.shape == (128, 3)
