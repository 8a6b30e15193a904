"""``ivfc build-prior`` behaviour not covered elsewhere: every mesh layout (and auto), a category with no usable
mesh next to a good one (exit 1), chamfer-mean / spd-ae / pymeshlab consensus meshes watertight and manifold,
``--mug-frame spd`` keeping SPD's mug prior as shipped."""
import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from ivfc_tools import conventions as cv
from ivfc_tools.data import SPD_MEAN_POINTS
from ivfc_tools.meshio import load_nocs_mesh
from ivfc_tools.prior import store
from ivfc_tools.prior.cli import build_prior
from ivfc_tools.prior.consensus import is_manifold
from ivfc_tools.prior.loading import discover


def _shape(cat, seed):
    from ivfc_tools.synth.shapes import make_shape

    return make_shape(cat, np.random.default_rng(seed)).mesh.copy()


@pytest.fixture(scope="module")
def flat_meshes(tmp_path_factory):
    """3 good bottles and one mug file that is not a mesh, in the flat layout."""
    root = tmp_path_factory.mktemp("flat")
    (root / "bottle").mkdir()
    for i in range(3):
        m = _shape("bottle", i)
        m.apply_scale(0.1 + 0.03 * i)
        m.export(root / "bottle" / f"b{i}.obj")
    (root / "mug").mkdir()
    (root / "mug" / "broken.obj").write_text("v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    return root


def test_every_layout_and_auto(tmp_path):
    """shapenet / nocs-camera / nocs-real (with and without obj_models/) found with their kinds; auto resolves to
    the layout that has files; camera models are z-flipped, real models divided by the extents' norm."""
    m = _shape("can", 0)
    m.apply_translation([0.01, 0.02, 0.03])
    syn = cv.SYNSETS["can"]
    trees = {
        "shapenet": (tmp_path / "sn", f"{syn}/abc/models/model_normalized.obj"),
        "nocs-camera": (tmp_path / "nc", f"obj_models/train/{syn}/abc/model.obj"),
        "nocs-real": (tmp_path / "nr", "real_train/can_red_norm.obj"),
    }
    for layout, (root, rel) in trees.items():
        (root / rel).parent.mkdir(parents=True)
        m.export(root / rel)
    (tmp_path / "nr" / "real_train" / "can_red_norm.txt").write_text("0.3 0.4 1.2\n")
    kinds = {"shapenet": "shapenet", "nocs-camera": "camera", "nocs-real": "real"}
    for layout, (root, rel) in trees.items():
        got, found = discover(root, layout, ("can", "mug"))
        assert got == layout and found == {"can": [(root / rel, kinds[layout])], "mug": []}
        assert discover(root, "auto", ("can", "mug")) == (layout, found)
        for other in set(trees) - {layout}:
            assert discover(root, other, ("can",))[1] == {"can": []}
    assert discover(tmp_path / "nc" / "obj_models", "nocs-camera", ("can",))[1]["can"]  # without obj_models/
    cam = load_nocs_mesh(*discover(tmp_path / "nc", "nocs-camera", ("can",))[1]["can"][0])
    np.testing.assert_allclose(cam.vertices, m.vertices * [1, 1, -1], atol=1e-6)
    real = load_nocs_mesh(*discover(tmp_path / "nr", "nocs-real", ("can",))[1]["can"][0])
    np.testing.assert_allclose(real.vertices, m.vertices / 1.3, atol=1e-6)
    sn = load_nocs_mesh(*discover(tmp_path / "sn", "shapenet", ("can",))[1]["can"][0])
    lo, hi = sn.bounds
    np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-9)
    assert np.linalg.norm(hi - lo) == pytest.approx(1.0)


def _watertight(priors, cat, close=True):
    """Consensus mesh watertight, manifold, positive volume; ``close``: within 0.02 of its prior points on average
    (not asked of a 40-epoch spd-ae, whose points are still a loose cloud)."""
    mesh = store.load_consensus(priors, cat)
    assert mesh.is_watertight and is_manifold(mesh) and mesh.volume > 0, cat
    if close:
        pts = store.load_prior_points(priors, cat).astype(np.float64)
        assert trimesh.proximity.closest_point(mesh, pts)[1].mean() < 0.02


@pytest.mark.slow
def test_a_category_without_usable_meshes_exits_1(flat_meshes, tmp_path):
    out = tmp_path / "P"
    r = CliRunner().invoke(build_prior, ["--meshes", str(flat_meshes), "--layout", "flat", "--categories",
                                         "bottle,mug", "--method", "chamfer-mean", "--epochs", "30", "--points", "256",
                                         "--grid", "0.008", "--out", str(out)])
    assert r.exit_code == 1, r.output
    assert "mug" in r.output and "Traceback" not in r.output


@pytest.mark.slow
@pytest.mark.parametrize("method,recon", [("chamfer-mean", "open3d"), ("chamfer-mean", "pymeshlab"),
                                          ("spd-ae", "open3d")])
@pytest.mark.slow
def test_built_consensus_is_watertight_and_manifold(flat_meshes, tmp_path, method, recon):
    pytest.importorskip("pymeshlab") if recon == "pymeshlab" else None
    out = tmp_path / "P"
    # pymeshlab only decimates the voxel surface (as open3d does); it runs at the default 1024 points, open3d at
    # 256 to keep the test short (from 256 points SPD's bottle misses the fidelity tolerance with either)
    n_points = "1024" if recon == "pymeshlab" else "256"
    args = ["--meshes", str(flat_meshes), "--layout", "flat", "--categories", "bottle", "--method", method,
            "--points", n_points, "--grid", "0.008", "--recon", recon, "--allow-topology", "--out", str(out)]
    args += ["--epochs", "40", "--ae-width", "0.125", "--ae-lr", "1e-3"] if method == "spd-ae" else ["--epochs", "60"]
    r = CliRunner().invoke(build_prior, args)
    assert r.exit_code == 0, r.output
    assert store.load_manifest(out)["method"] == method
    _watertight(out, "bottle", close=method == "chamfer-mean")


@pytest.mark.slow
def test_mug_frame_spd_keeps_spds_mug_prior(tmp_path):
    out = tmp_path / "P"
    r = CliRunner().invoke(build_prior, ["--method", "import-spd", "--spd-file", str(SPD_MEAN_POINTS), "--categories",
                                         "mug", "--mug-frame", "spd", "--grid", "0.008", "--out", str(out)])
    assert r.exit_code == 0, r.output
    pts = store.load_prior_points(out, "mug")
    np.testing.assert_allclose(pts, np.load(SPD_MEAN_POINTS)[cv.CATEGORIES.index("mug")], atol=1e-6)
    assert np.abs((pts.max(0) + pts.min(0)) / 2).max() > 0.01         # not re-centred to the NOCS bbox frame
    _watertight(out, "mug")
