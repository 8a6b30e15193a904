"""Dataset readers on really rendered fixture frames: poses agree with the pixels, label sources, filters,
mug_meta, Wild6D specifics, and broken input reported file by file."""
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from ivfc_tools import conventions as cv
from ivfc_tools.datasets import DatasetError, open_dataset
from ivfc_tools.datasets import io as dio
from ivfc_tools.datasets.cli import datasets as datasets_cli

from helpers import datasets_fixtures as F


@pytest.fixture(scope="module")
def fixture():
    return F.build()


def _frames(root, name, split, **kw):
    ds = open_dataset(name, root, split, **kw)
    return ds, {f.frame: f for f in ds.frames()}


def _pixel_residuals_mm(fr, inst):
    """|s R p + t - X| (mm) over the instance's pixels: p from _coord.png, X back-projected from depth."""
    ids = dio.read_mask(fr.mask_path, fr.mask_kind)
    depth = dio.read_depth(fr.depth_path)
    coord = dio.read_coord(fr.coord_path)
    sel = (ids == inst.instance_id) & (depth > 0)
    X = cv.backproject(depth * fr.depth_scale, fr.K)[sel]
    p = coord[sel].astype(np.float64)
    if inst.mug_shift is not None:
        p = inst.mug_scale * (p + inst.mug_shift)
    return 1000 * np.linalg.norm(cv.to_camera(p, inst.s, inst.R, inst.t) - X, axis=1)


@pytest.mark.parametrize("name,split", [("real275", "train"), ("real275", "test"), ("camera25", "train"),
                                        ("camera25", "val")])
def test_poses_explain_the_pixels_and_match_truth(fixture, name, split):
    root, truth = fixture
    ds, frames = _frames(root, name, split)
    assert len(ds) == len(ds.list_frames()) >= 2
    n = 0
    for fr in frames.values():
        assert (fr.width, fr.height) == (640, 480)
        assert np.allclose(fr.K, cv.CAMERA25_K if name == "camera25" else cv.REAL275_K)
        for inst in fr.instances:
            s, R, t = truth[(name, split, fr.frame)][inst.instance_id]
            assert abs(inst.s - s) < 1e-9 and np.allclose(inst.R, R) and np.allclose(inst.t, t)
            r = _pixel_residuals_mm(fr, inst)
            assert np.median(r) < 2.0, (fr.frame, inst.instance_id, np.median(r))
            assert inst.model_path.is_file() and inst.model_kind == ("camera" if name == "camera25" else "real")
            assert abs(np.linalg.norm(inst.size) - 1) < 1e-9
            assert inst.visible_pixels >= 64
            x1, y1, x2, y2 = inst.bbox_xyxy
            ids = dio.read_mask(fr.mask_path)
            assert ids[y1:y2, x1:x2][ids[y1:y2, x1:x2] == inst.instance_id].size == (ids == inst.instance_id).sum()
            n += 1
    assert n >= 5


def test_size_from_model_files(fixture):
    root, _ = fixture
    meshes = F.category_meshes()
    for name, split in (("real275", "train"), ("camera25", "train")):
        _, frames = _frames(root, name, split)
        for fr in frames.values():
            for inst in fr.instances:
                assert np.allclose(inst.size, cv.nocs_extents(meshes[inst.category].vertices), atol=1e-6)


def test_gts_matched_to_mask_instances_with_handle_visibility(fixture):
    root, truth = fixture
    ds, frames = _frames(root, "real275", "test")
    fr = frames["scene_1/0000"]  # no label pkl: poses from gts stored in reversed order
    assert fr.label_source == "gts"
    assert [i.instance_id for i in fr.instances] == [1, 2, 3]
    assert [i.index for i in fr.instances] == [0, 1, 2]
    hv = {i.instance_id: i.handle_visible for i in fr.instances}
    assert hv == {1: False, 2: True, 3: True}
    assert frames["scene_1/0001"].label_source == "label"


def test_filters_are_reported_never_silent(fixture):
    root, _ = fixture
    ds, frames = _frames(root, "real275", "train")
    assert "scene_2/0000" not in frames
    assert [i.instance_id for i in frames["scene_2/0001"].instances] == [1, 2]
    reasons = {Path(s.path).name: (s.kind, s.reason) for s in ds.skipped}
    assert reasons["0000_color.png"][0] == "filter" and "exceeds 600x440" in reasons["0000_color.png"][1]
    assert reasons["0001_mask.png#3"][0] == "filter" and "< 64" in reasons["0001_mask.png#3"][1]


def test_camera_distractors_ignored(fixture):
    root, _ = fixture
    _, frames = _frames(root, "camera25", "train")
    for fr in frames.values():
        ids = dio.read_mask(fr.mask_path)
        assert (ids == 7).sum() > 0  # the distractor is in the mask ...
        assert 7 not in [i.instance_id for i in fr.instances]  # ... but not an annotated instance


def test_mug_meta_option(fixture, tmp_path):
    root, truth = fixture
    shift, scale = np.array([-0.07, 0.0, 0.0]), 1.12
    mm = tmp_path / "mug_meta.pkl"
    with open(mm, "wb") as f:
        pickle.dump({m: [shift, scale] for m in ("mug_blue", "mug_white", "mug01abc")}, f)
    ds, frames = _frames(root, "real275", "train", mug_meta=mm)
    mugs = [(fr, i) for fr in frames.values() for i in fr.instances if i.category == "mug"]
    assert len(mugs) >= 2
    for fr, inst in mugs:
        s, R, t = truth[("real275", "train", fr.frame)][inst.instance_id]
        assert np.allclose(inst.mug_shift, shift) and inst.mug_scale == scale
        assert np.isclose(inst.s, s / scale) and np.allclose(inst.t, t - s * R @ shift)
        assert np.median(_pixel_residuals_mm(fr, inst)) < 2.0  # new model frame, same camera points
    others = [i for fr in frames.values() for i in fr.instances if i.category != "mug"]
    assert all(i.mug_shift is None for i in others)
    # a label pkl declaring mug_meta-frame poses cannot be read without mug_meta
    ds2 = open_dataset("real275", root, "train", labels_in_mug_frame=True)
    list(ds2.frames())
    assert any("mug_meta frame" in s.reason for s in ds2.skipped)


def test_wild6d_portrait_per_video_K_and_det_fix(fixture):
    root, truth = fixture
    ds, frames = _frames(root, "wild6d", "test")
    assert len(frames) == 5 and ds.dropped == []
    for fr in frames.values():
        assert (fr.width, fr.height) == (480, 640) and np.allclose(fr.K, F.WILD_K)
        (inst,) = fr.instances
        s, R, t = truth[("wild6d", "test", fr.frame)][1]
        assert np.linalg.det(inst.R) > 0 and np.allclose(inst.R, R) and np.allclose(inst.t, t)
        assert np.isclose(inst.s, s) and inst.model_path is None and inst.handle_visible
        assert inst.category != "can"
        ids = dio.read_mask(fr.mask_path, fr.mask_kind)
        assert set(np.unique(ids)) == {1, 255}
        # the annotated pose puts the object where the mask is
        depth = dio.read_depth(fr.depth_path)
        c = cv.project(inst.t[None], fr.K)[0]
        assert ids[int(c[1]), int(c[0])] == 1 and depth[int(c[1]), int(c[0])] > 0
    assert [Path(s.path).name for s in ds.fixed] == ["mug-0001-1.pkl"]
    assert "frame 1" in ds.fixed[0].reason


def test_check_cli_on_good_data(fixture):
    root, _ = fixture
    res = CliRunner().invoke(datasets_cli, ["check", "--dataset", "camera25", "--root", str(root)])
    assert res.exit_code == 0, res.output
    assert "camera25 train: 3 of 3 frames usable; instances 9" in res.output
    assert "camera25 val: 2 of 2 frames usable; instances 6" in res.output


def _skips_of(ds):
    list(ds.frames(verify_color=True))
    return ds.skipped


def _truncate(p: Path):
    b = p.read_bytes()
    p.write_bytes(b[: len(b) // 2])


def test_broken_input_reported_file_by_file(tmp_path, monkeypatch):
    root = F.copy_root(tmp_path / "data")
    tr = root / "Real" / "train" / "scene_1"
    _truncate(tr / "0001_color.png")
    (tr / "0002_label.pkl").write_bytes(b"\x80\x04garbage")
    meta = (tr / "0003_meta.txt").read_text().splitlines()
    (tr / "0003_meta.txt").write_text("\n".join(meta[1:]) + "\n")  # mask id 1 no longer in the meta
    (tr / "0000_depth.png").unlink()
    cam = root / "CAMERA" / "train"
    lines = (cam / "00001" / "0000_meta.txt").read_text().splitlines()
    first = lines[0].split()
    lines[0] = " ".join([first[0], first[1], "99999999", first[3]])  # unknown category synset
    (cam / "00001" / "0000_meta.txt").write_text("\n".join(lines) + "\n")
    _truncate(cam / "00002" / "0000_mask.png")
    shutil.rmtree(root / "CAMERA" / "val")

    ds = open_dataset("real275", root, "train")
    fast = [f.frame for f in ds.frames()]  # the colour is only sized by its header: its damage shows later
    assert fast == ["scene_1/0001", "scene_2/0001"]
    good = [f.frame for f in ds.frames(verify_color=True)]  # as `ivfc datasets check` reads
    assert good == ["scene_2/0001"]
    errs = {Path(s.path).name: s.reason for s in ds.skipped if s.kind == "error"}
    assert "truncated" in errs["0001_color.png"] or "unreadable" in errs["0001_color.png"]
    assert "corrupt pickle" in errs["0002_label.pkl"]
    assert "mask ids [1] absent from 0003_meta.txt" == errs["0003_mask.png"]
    assert errs["0000_depth.png"] == "missing file"
    # loading in worker processes: the same frames, the same skips, the same order
    from ivfc_tools.datasets import base

    monkeypatch.setattr(base, "_FRAME_CHUNK", 2)  # several tasks even on this small split
    for method in ("fork", "spawn"):
        par = [f.frame for f in ds.frames(verify_color=True, workers=2, method=method)]
        assert par == good and sorted(map(tuple, ds.skipped)) == sorted(
            map(tuple, _skips_of(open_dataset("real275", root, "train"))))

    runner = CliRunner()
    res = runner.invoke(datasets_cli, ["check", "--dataset", "real275", "--root", str(root), "--split", "train"])
    assert res.exit_code != 0
    for name in ("0001_color.png", "0002_label.pkl", "0003_mask.png", "0000_depth.png"):
        assert f"scene_1/{name}:" in res.output
    res = runner.invoke(datasets_cli, ["check", "--dataset", "camera25", "--root", str(root)])
    assert res.exit_code != 0
    assert "00001/0000_meta.txt: instance" in res.output and "unknown category synset 99999999" in res.output
    assert "00002/0000_mask.png: unreadable image" in res.output
    assert "CAMERA/val: missing folder" in res.output
    for line in res.output.splitlines():  # every error a single line naming a file
        if "ERROR" in line:
            assert str(root) in line


def test_unknown_dataset_split_and_missing_gts(fixture, tmp_path):
    root, _ = fixture
    with pytest.raises(DatasetError, match="unknown dataset"):
        open_dataset("nocs", root, "train")
    with pytest.raises(DatasetError, match="unknown real275 split 'val'"):
        open_dataset("real275", root, "val")
    root2 = F.copy_root(tmp_path / "d")
    (root2 / "gts" / "real_test" / "results_real_test_scene_1_0000.pkl").unlink()
    ds = open_dataset("real275", root2, "test")
    assert [f.frame for f in ds.frames()] == ["scene_1/0001"]
    assert "missing gts file" in ds.skipped[0].reason and ds.skipped[0].path.endswith("scene_1_0000.pkl")


def test_models_load_in_the_nocs_frame(fixture):
    """The model a reader points at, loaded by meshio for its kind, lies on the rendered surface."""
    meshio = pytest.importorskip("ivfc_tools.meshio")
    root, _ = fixture
    for name, split in (("real275", "train"), ("camera25", "train")):
        _, frames = _frames(root, name, split)
        fr = next(iter(frames.values()))
        for inst in fr.instances:
            mesh = meshio.load_nocs_mesh(inst.model_path, inst.model_kind)
            coord = dio.read_coord(fr.coord_path)[dio.read_mask(fr.mask_path) == inst.instance_id]
            import trimesh

            _, d, _ = trimesh.proximity.closest_point(mesh, coord[::7].astype(np.float64))
            assert np.median(d) < 0.006, (name, inst.model, np.median(d))  # 8-bit coords: 1/255 quantization


def test_meta_instance_absent_from_mask_is_reported(tmp_path):
    root = F.copy_root(tmp_path / "data")
    meta = root / "Real" / "train" / "scene_1" / "0000_meta.txt"
    meta.write_text(meta.read_text() + "9 1 bottle_red\n")
    ds = open_dataset("real275", root, "train")
    fr = next(f for f in ds.frames() if f.frame == "scene_1/0000")
    assert [i.instance_id for i in fr.instances] == [1, 2, 3]
    (s,) = [s for s in ds.skipped if s.path.endswith("0000_mask.png#9")]
    assert s.kind == "filter" and "not visible in the mask" in s.reason


def test_mask_stats_and_header_size(tmp_path):
    """base.mask_stats: boxes, pixel and valid-depth counts as the direct definitions; image_size from headers."""
    from PIL import Image

    from ivfc_tools.datasets.base import mask_stats

    rng = np.random.default_rng(4)
    ids = np.full((60, 80), 255, np.int32)
    ids[5:20, 10:31] = 3
    ids[30:55, 40:44] = 7
    ids[rng.random(ids.shape) < 0.02] = 255  # holes
    valid = rng.random(ids.shape) < 0.7
    stats, covered = mask_stats(ids, [3, 7, 9], valid)
    assert covered and set(stats) == {3, 7}
    for i, st in stats.items():
        assert st.box == cv.mask_bbox_xyxy(ids == i)
        assert st.pixels == int((ids == i).sum()) and st.valid == int(((ids == i) & valid).sum())
    ids[0, 0] = 5  # an id no candidate covers
    assert mask_stats(ids, [3, 7], valid)[1] is False
    Image.fromarray(np.zeros((37, 53, 3), np.uint8)).save(tmp_path / "a.png")
    Image.fromarray(np.zeros((37, 53, 3), np.uint8)).save(tmp_path / "a.jpg")
    assert dio.image_size(tmp_path / "a.png") == dio.image_size(tmp_path / "a.jpg") == (53, 37)
    with pytest.raises(DatasetError, match="missing file"):
        dio.image_size(tmp_path / "none.png")
