"""ivfc build-prior: priors beat baselines, consensus meshes are watertight/manifold/deterministic, bad inputs."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh
from click.testing import CliRunner

from ivfc_tools.meshio import nocs_points
from ivfc_tools.prior import store
from ivfc_tools.prior.build import build_priors
from ivfc_tools.prior.chamfer import mean_chamfer
from ivfc_tools.prior.cli import build_prior
from ivfc_tools.prior.consensus import is_manifold

torch.set_num_threads(1)
SPD = "/work/shared/data/spd_mean_points_emb.npy"
CATS = ("bottle", "mug")


@pytest.fixture(scope="module")
def flat_meshes(tmp_path_factory):
    """Procedural synth shapes written as metric OBJs in the flat layout (<category>/*.obj)."""
    from ivfc_tools.synth.shapes import make_shape

    root = tmp_path_factory.mktemp("meshes")
    rng = np.random.default_rng(0)
    for c in CATS:
        (root / c).mkdir()
        for i in range(6):
            m = make_shape(c, rng).mesh.copy()
            m.apply_scale(0.1 + 0.05 * i)
            m.apply_translation([0.3, -0.2, 1.0])
            m.export(root / c / f"{c}_{i}.obj")
    return root


def _baselines(clouds):
    sphere = nocs_points(trimesh.creation.icosphere(4, radius=0.3), np.random.default_rng(1))
    singles = [mean_chamfer(clouds[i], clouds) for i in range(len(clouds))]
    return mean_chamfer(sphere, clouds), min(singles)


def _check_beats_baselines(out, c):
    from ivfc_tools.prior.loading import discover, load_category

    rep = json.loads((out / c / "report.json").read_text())
    assert len(rep["instances_used"]) == 6
    ours = rep["mean_chamfer_to_instances"]
    return ours, rep


@pytest.mark.parametrize("method,kw", [("chamfer-mean", {"epochs": 100}),
                                       ("spd-ae", {"epochs": 150, "ae_n_in": 256, "ae_lr": 1e-3, "ae_batch": 12})])
def test_priors_beat_sphere_and_every_single_instance(flat_meshes, tmp_path, method, kw):
    from ivfc_tools.prior.loading import discover, load_category

    out = tmp_path / "P"
    build_priors(out, method=method, meshes=flat_meshes, layout="auto", categories=CATS, progress=False, **kw)
    _, found = discover(flat_meshes, "flat", CATS)
    for c in CATS:
        clouds = load_category(c, found[c], flat_meshes).points
        prior = np.load(out / c / "prior_points.npy")
        assert prior.shape == (1024, 3) and prior.dtype == np.float32
        ours = mean_chamfer(prior, clouds)
        sphere, best_single = _baselines(clouds)
        rep = json.loads((out / c / "report.json").read_text())
        assert rep["mean_chamfer_to_instances"] == pytest.approx(ours, rel=1e-5)
        assert ours < sphere and ours < best_single, (method, c, ours, sphere, best_single)
        assert rep["watertight"] and rep["manifold"]
    if method == "spd-ae":
        ck = torch.load(out / "spd_ae.pt")
        assert ck["categories"] == list(CATS) and ck["losses"][-1] < ck["losses"][0]


def test_import_spd_six_watertight_manifold_close_and_bit_identical(tmp_path):
    a, b = tmp_path / "A", tmp_path / "B"
    res = CliRunner().invoke(build_prior, ["--method", "import-spd", "--spd-file", SPD, "--out", str(a)])
    assert res.exit_code == 0, res.output
    man = store.load_manifest(a)
    assert sorted(man["categories"]) == sorted(["bottle", "bowl", "camera", "can", "laptop", "mug"])
    spd = np.load(SPD)
    for i, c in enumerate(["bottle", "bowl", "camera", "can", "laptop", "mug"]):
        mesh = store.load_consensus(a, c)
        assert mesh.is_watertight and is_manifold(mesh) and mesh.volume > 0
        pts = store.load_prior_points(a, c).astype(np.float64)
        d = trimesh.proximity.closest_point(mesh, pts)[1]
        assert d.mean() <= 0.01, (c, d.mean())
        if c == "mug":  # default --mug-frame nocs: bbox centre 0, diagonal 1
            np.testing.assert_allclose((pts.max(0) + pts.min(0)) / 2, 0, atol=1e-6)
            assert np.linalg.norm(np.ptp(pts, 0)) == pytest.approx(1.0, abs=1e-6)
        else:
            np.testing.assert_allclose(pts, spd[i], atol=1e-6)
        ply = trimesh.load(a / c / "consensus.ply", process=False)
        cols = np.asarray(ply.visual.vertex_colors)[:, :3].astype(float)
        assert np.abs(cols / 255 - 0.5 - np.asarray(ply.vertices)).max() < 0.6 / 255 + 1e-6
    # second run (two categories keep it fast): identical bytes
    res = CliRunner().invoke(build_prior, ["--method", "import-spd", "--spd-file", SPD, "--out", str(b),
                                           "--categories", "camera,mug"])
    assert res.exit_code == 0, res.output
    for c in ("camera", "mug"):
        for f in ("prior_points.npy", "consensus.ply", "consensus.obj", "report.json", "preview.png"):
            assert (a / c / f).read_bytes() == (b / c / f).read_bytes(), (c, f)
    # --mug-frame spd keeps SPD's frame
    res = CliRunner().invoke(build_prior, ["--method", "import-spd", "--spd-file", SPD, "--out", str(b),
                                           "--categories", "mug", "--mug-frame", "spd"])
    assert res.exit_code == 0, res.output
    np.testing.assert_allclose(store.load_prior_points(b, "mug"), spd[5], atol=1e-6)
    assert store.manifest_hash(a) != store.manifest_hash(b)


def test_bad_inputs_one_line_errors_and_skips(tmp_path):
    run = CliRunner().invoke
    # nothing usable: all broken meshes -> exit != 0, message names a file
    bad = tmp_path / "bad"
    (bad / "bottle").mkdir(parents=True)
    (bad / "bottle" / "empty.obj").write_text("")
    (bad / "bottle" / "nan.obj").write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    res = run(build_prior, ["--meshes", str(bad), "--layout", "flat", "--categories", "bottle",
                            "--method", "chamfer-mean", "--out", str(tmp_path / "o1")])
    err = [ln for ln in res.output.replace("\r", "\n").splitlines() if ln.startswith("Error")]
    assert res.exit_code != 0 and len(err) == 1 and "empty.obj: empty file" in err[0]
    assert not (tmp_path / "o1" / "manifest.json").exists()
    # broken spd file
    f = tmp_path / "x.npy"
    np.save(f, np.zeros((5, 1024, 3)))
    res = run(build_prior, ["--method", "import-spd", "--spd-file", str(f), "--out", str(tmp_path / "o2")])
    assert res.exit_code != 0 and str(f) in res.output and "(6, n, 3)" in res.output
    res = run(build_prior, ["--method", "import-spd", "--spd-file", str(tmp_path / "none.npy"), "--out",
                            str(tmp_path / "o2")])
    assert res.exit_code != 0 and "none.npy: no such file" in res.output
    res = run(build_prior, ["--method", "chamfer-mean", "--out", str(tmp_path / "o3")])
    assert res.exit_code != 0 and "--meshes" in res.output
    # a usable mesh beside broken ones: built, broken ones listed with reasons
    good = trimesh.creation.cylinder(radius=0.05, height=0.2, sections=32)
    for i in range(2):
        good.export(bad / "bottle" / f"good{i}.obj")
    res = run(build_prior, ["--meshes", str(bad), "--layout", "flat", "--categories", "bottle",
                            "--method", "chamfer-mean", "--epochs", "20", "--out", str(tmp_path / "o4")])
    assert res.exit_code == 0, res.output
    rep = json.loads((tmp_path / "o4" / "bottle" / "report.json").read_text())
    assert len(rep["instances_used"]) == 2
    reasons = {s["path"].rsplit("/", 1)[1]: s["reason"] for s in rep["instances_skipped"]}
    assert reasons == {"empty.obj": "empty file", "nan.obj": "1 vertices with NaN/inf coordinates"}
    # store errors name the missing file
    with pytest.raises(FileNotFoundError, match="o9/manifest.json"):
        store.load_manifest(tmp_path / "o9")
    with pytest.raises(FileNotFoundError, match="consensus.obj"):
        store.load_consensus(tmp_path / "o4", "mug")
