"""prior.store reads consensus meshes: build-prior's plain OBJ by the fast path, anything else by trimesh."""
import numpy as np
import pytest
import trimesh

from ivfc_tools.prior.build import _write_obj
from ivfc_tools.prior.store import PriorStoreError, _read_plain_obj, load_consensus


def test_plain_obj_fast_path_equals_trimesh(tmp_path):
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    mesh.vertices += np.random.default_rng(0).normal(0, 1e-3, mesh.vertices.shape)
    (tmp_path / "mug").mkdir()
    p = tmp_path / "mug" / "consensus.obj"
    _write_obj(p, mesh)
    v, f = _read_plain_obj(p)
    ref = trimesh.load(p, process=False)
    np.testing.assert_array_equal(v, ref.vertices)
    np.testing.assert_array_equal(f, ref.faces)
    np.testing.assert_allclose(v, mesh.vertices, atol=1e-8)  # 9 significant digits
    got = load_consensus(tmp_path, "mug")
    assert got.vertices.dtype == np.float64 and len(got.faces) == len(mesh.faces)


@pytest.mark.parametrize("text", [
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//1\n",  # normals, slashes
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3 3\n",  # a quad
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n",  # index out of range
    "v 0 0 0\nv 1 x 0\nv 0 1 0\nf 1 2 3\n",  # not a number
    "v 0 0 0\nf 1 1 1\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",  # interleaved
])
def test_other_objs_fall_back_to_trimesh(tmp_path, text):
    p = tmp_path / "x.obj"
    p.write_text(text)
    assert _read_plain_obj(p) is None


def test_trimesh_fallback_and_missing(tmp_path):
    (tmp_path / "can").mkdir()
    trimesh.creation.box().export(tmp_path / "can" / "consensus.obj")  # trimesh's own OBJ (with normals)
    assert len(load_consensus(tmp_path, "can").faces) == 12
    with pytest.raises(PriorStoreError, match="missing consensus mesh"):
        load_consensus(tmp_path, "laptop")
