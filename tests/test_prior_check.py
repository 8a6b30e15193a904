"""build-prior's topology/fidelity check, exit codes, degenerate priors and REAL275 model names."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from ivfc_tools.data import SPD_MEAN_POINTS
from ivfc_tools.prior import loading, topology
from ivfc_tools.prior.cli import build_prior


def test_genus_components_and_boundary_loops_of_primitives():
    torus = trimesh.creation.torus(0.3, 0.1)
    assert topology.genus(torus) == {"euler": 0, "components": 1, "boundary_loops": 0, "genus": 1}
    two = trimesh.util.concatenate([torus, trimesh.creation.icosphere(2, 0.1).apply_translation([2, 0, 0])])
    assert topology.genus(two)["components"] == 2 and topology.genus(two)["genus"] == 1
    box = trimesh.creation.box()
    holey = trimesh.Trimesh(box.vertices, box.faces[box.face_normals[:, 0] > -0.5], process=False)  # -x side off
    g = topology.genus(holey)
    assert g["boundary_loops"] == 1 and g["genus"] == 0
    assert topology.boundary_loops(holey.faces, holey.vertices) == pytest.approx([4.0])


def test_check_and_fidelity_catch_missing_parts():
    """Prior points of a cup body plus a handle (torus) against the body mesh alone: genus 0 instead of 1 and
    a p95/max distance far above the tolerance. A genus-1 mesh against its own samples passes."""
    body = trimesh.creation.cylinder(radius=0.2, height=0.5, sections=64)
    handle = trimesh.creation.torus(0.12, 0.035, major_sections=48, minor_sections=16)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    handle.apply_translation([0.3, 0, 0])
    prior = np.concatenate([trimesh.sample.sample_surface_even(m, n, seed=0)[0]
                            for m, n in ((body, 2500), (handle, 500))])
    t0, f0 = topology.genus(body), topology.fidelity(body, prior)
    fails = topology.check("mug", t0, f0)
    assert "genus 0 (expected 1)" in fails and any(x.startswith("prior->mesh p95") for x in fails)
    assert f0["prior_to_mesh_max"] > 0.1
    own = trimesh.sample.sample_surface_even(handle, 2000, seed=0)[0]
    t, f = topology.genus(handle), topology.fidelity(handle, own)
    assert t["genus"] == 1 and topology.check("mug", t, f) == [] and f["prior_to_mesh_max"] < 1e-3


def test_uncovered_patch_reports_a_hole_of_the_prior():
    """Prior points of a sphere with a cap missing: the closed mesh has one uncovered patch of about the cap."""
    s = trimesh.creation.icosphere(4, 0.4)
    pts = trimesh.sample.sample_surface_even(s, 4000, seed=1)[0]
    holey = pts[pts[:, 1] < 0.3]
    f = topology.fidelity(s, holey)
    cap = 2 * np.pi * 0.4 * (0.4 - 0.3)  # spherical cap area above y = 0.3
    assert f["holes"]["count"] == 1 and 0.3 * cap < f["holes"]["areas"][0] < cap
    assert topology.fidelity(s, pts)["holes"]["count"] == 0


def test_identical_priors_are_rejected(tmp_path):
    arr = np.load(SPD_MEAN_POINTS)
    arr[4] = arr[0]  # laptop := bottle
    f = tmp_path / "same.npy"
    np.save(f, arr)
    res = CliRunner().invoke(build_prior, ["--method", "import-spd", "--spd-file", str(f), "--out",
                                           str(tmp_path / "P")])
    assert res.exit_code == 1 and "degenerate priors: bottle and laptop" in res.output
    assert not (tmp_path / "P" / "manifest.json").exists()


def test_real_model_names_and_category_map(tmp_path):
    real = tmp_path / "obj_models" / "real_train"
    real.mkdir(parents=True)
    for n in ("mug2_scene3_norm", "bottle3_scene5_norm", "can_arizona_tea_norm", "teapot_norm", "odd_model"):
        (real / f"{n}.obj").write_text("v 0 0 0\n")
    un: list = []
    lay, found = loading.discover(tmp_path, "auto", ("bottle", "can", "mug"), unassigned=un)
    assert lay == "nocs-real"
    assert {c: [p.stem for p, _ in v] for c, v in found.items()} == {
        "bottle": ["bottle3_scene5_norm"], "can": ["can_arizona_tea_norm"], "mug": ["mug2_scene3_norm"]}
    assert sorted(u["path"].rsplit("/", 1)[1] for u in un) == ["odd_model.obj", "teapot_norm.obj"]
    assert all("--category-map" in u["reason"] for u in un)
    cmap = tmp_path / "map.json"
    cmap.write_text(json.dumps({"odd_model": "bowl"}))
    un = []
    found = loading.discover(tmp_path, "nocs-real", ("bowl", "mug"), loading.load_category_map(cmap), un)[1]
    assert [p.stem for p, _ in found["bowl"]] == ["odd_model"]
    assert {u["path"].rsplit("/", 1)[1]: u["reason"] for u in un}["bottle3_scene5_norm.obj"] == \
        "category bottle not requested"
    cmap.write_text(json.dumps({"odd_model": "teapot"}))
    with pytest.raises(ValueError, match="odd_model: unknown category 'teapot'"):
        loading.load_category_map(cmap)


def _write(mesh, path):
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(path)


@pytest.mark.slow
def test_failed_check_and_missing_category_exit_1_other_categories_written(tmp_path):
    """A torus given as 'bottle' (genus 1, expected 0) fails the check: exit 1, but its files and the manifest
    are written; --allow-topology accepts it with a warning. A requested category without meshes exits 1."""
    m = tmp_path / "m"
    for i in range(2):
        _write(trimesh.creation.torus(0.3, 0.12, major_sections=48, minor_sections=24), m / "bottle" / f"t{i}.obj")
    args = ["--meshes", str(m), "--layout", "flat", "--method", "chamfer-mean", "--epochs", "30", "--grid", "0.008"]
    res = CliRunner().invoke(build_prior, args + ["--categories", "bottle", "--out", str(tmp_path / "A")])
    assert res.exit_code == 1, res.output
    assert "bottle: genus 1 (expected 0)" in res.output and "--allow-topology" in res.output
    rep = json.loads((tmp_path / "A" / "bottle" / "report.json").read_text())
    assert rep["topology"]["genus"] == 1 and rep["failures"] == ["genus 1 (expected 0)"]
    assert rep["fidelity"]["prior_to_mesh_mean"] < 0.01
    man = json.loads((tmp_path / "A" / "manifest.json").read_text())
    assert man["categories"]["bottle"]["failures"] == ["genus 1 (expected 0)"]
    res = CliRunner().invoke(build_prior, args + ["--categories", "bottle,can", "--allow-topology",
                                                  "--out", str(tmp_path / "B")])
    assert res.exit_code == 1 and "no usable meshes: can" in res.output, res.output
    assert "Warning: bottle: accepted by --allow-topology: genus 1 (expected 0)" in res.output
    assert (tmp_path / "B" / "bottle" / "consensus.obj").is_file()
    res = CliRunner().invoke(build_prior, args + ["--categories", "bottle", "--allow-topology",
                                                  "--out", str(tmp_path / "C")])
    assert res.exit_code == 0, res.output
