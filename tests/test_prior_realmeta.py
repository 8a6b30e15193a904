"""REAL275 model categories from the frames' _meta.txt class ids (--dataset-root), with a hand-written tree."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from ivfc_tools.prior import loading
from ivfc_tools.prior.cli import build_prior

# frame meta lines "inst_id cls_id model_name" (NOCS class ids: 1 bottle, 2 bowl, 3 camera, 4 can, 5 laptop, 6 mug)
METAS = {
    "Real/train/scene_1/0000_meta.txt": "1 1 red_thermos_norm\n2 6 mug2_scene3_norm\n3 1 blue_jar_norm\n",
    "Real/train/scene_1/0001_meta.txt": "1 1 red_thermos_norm\n2 6 mug2_scene3_norm\n4 0 table_norm\n",
    "Real/train/scene_2/0000_meta.txt": "1 4 blue_jar_norm\n2 2 bowl_white_small_norm\n3 9 lamp_norm\n",
}
MODELS = ("red_thermos_norm", "mug2_scene3_norm", "blue_jar_norm", "bowl_white_small_norm", "lamp_norm",
          "teapot_norm")


def _tree(root):
    for rel, text in METAS.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    real = root / "obj_models" / "real_train"
    real.mkdir(parents=True)
    cyl = trimesh.creation.cylinder(radius=0.04, height=0.2, sections=48)  # metric, axis z
    cyl.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))  # axis y, NOCS up
    for n in MODELS:
        cyl.export(real / f"{n}.obj")
        np.savetxt(real / f"{n}.txt", cyl.extents[None])
    return root


def test_meta_category_map_reads_class_ids_and_reports_conflicts(tmp_path):
    root = _tree(tmp_path)
    cats, conflicts, n = loading.meta_category_map(root)
    assert n == 3
    assert cats == {"red_thermos_norm": "bottle", "mug2_scene3_norm": "mug", "bowl_white_small_norm": "bowl"}
    why = {c["model"]: c["reason"] for c in conflicts}
    assert sorted(why) == ["blue_jar_norm", "lamp_norm"]
    assert why["blue_jar_norm"].startswith("the frames' _meta.txt give class ids 1 (") and "scene_2/0000" in \
        why["blue_jar_norm"]
    assert why["lamp_norm"].startswith("unknown class id 9 in ") and why["lamp_norm"].endswith("0000_meta.txt")
    with pytest.raises(ValueError, match="no Real/"):
        loading.meta_category_map(tmp_path / "Real")
    (root / "Real/train/scene_2/0001_meta.txt").write_text("1 x broken\n")
    with pytest.raises(ValueError, match="0001_meta.txt: line 1"):
        loading.meta_category_map(root)


def test_every_model_used_or_unassigned_with_a_reason(tmp_path):
    root = _tree(tmp_path)
    cats, conflicts, _ = loading.meta_category_map(root)
    un: list = []
    found = loading.discover(root, "nocs-real", ("bottle", "bowl", "can", "mug"), cats, un,
                             {c["model"]: c["reason"] for c in conflicts})[1]
    assert {c: [p.stem for p, _ in v] for c, v in found.items()} == {
        "bottle": ["red_thermos_norm"], "bowl": ["bowl_white_small_norm"], "can": [], "mug": ["mug2_scene3_norm"]}
    why = {u["path"].rsplit("/", 1)[1]: u["reason"] for u in un}
    assert sorted(why) == ["blue_jar_norm.obj", "lamp_norm.obj", "teapot_norm.obj"]
    assert "class ids 1" in why["blue_jar_norm.obj"] and "unknown class id 9" in why["lamp_norm.obj"]
    assert "--category-map" in why["teapot_norm.obj"]


@pytest.mark.slow
def test_cli_dataset_root_and_category_map_precedence(tmp_path):
    root = _tree(tmp_path / "NOCS")
    cmap = tmp_path / "map.json"
    cmap.write_text(json.dumps({"blue_jar_norm": "bottle"}))  # settles the meta files' disagreement
    args = ["--meshes", str(root / "obj_models"), "--layout", "nocs-real", "--dataset-root", str(root),
            "--method", "chamfer-mean", "--epochs", "5", "--categories", "bottle", "--allow-topology"]
    res = CliRunner().invoke(build_prior, args + ["--category-map", str(cmap), "--out", str(tmp_path / "P")])
    assert res.exit_code == 0, res.output
    rep = json.loads((tmp_path / "P" / "bottle" / "report.json").read_text())
    assert [p.rsplit("/", 1)[1] for p in rep["instances_used"]] == ["blue_jar_norm.obj", "red_thermos_norm.obj"]
    man = json.loads((tmp_path / "P" / "manifest.json").read_text())
    dr = man["inputs"]["meshes"]["dataset_root"]
    assert dr["meta_files"] == 3 and dr["models"] == 3 and len(dr["conflicts"]) == 2
    assert {u["path"].rsplit("/", 1)[1] for u in man["inputs"]["meshes"]["unassigned"]} == {
        "mug2_scene3_norm.obj", "bowl_white_small_norm.obj", "lamp_norm.obj", "teapot_norm.obj"}
    res = CliRunner().invoke(build_prior, ["--meshes", str(root), "--layout", "flat", "--dataset-root", str(root),
                                           "--method", "chamfer-mean", "--out", str(tmp_path / "Q")])
    assert res.exit_code == 1 and "--dataset-root applies to --layout nocs-real (not flat)" in res.output
