"""NOCS results pkl reading/writing/validation (ivfc_tools.train.results)."""
import pickle

import numpy as np
import pytest

from ivfc_tools.train import results as R


def sample(n_gt=2, n_pred=3, seed=0) -> dict:
    rng = np.random.default_rng(seed)

    def poses(n):
        RT = np.tile(np.eye(4), (n, 1, 1))
        RT[:, :3, :3] *= rng.uniform(0.1, 0.3, (n, 1, 1))
        RT[:, :3, 3] = rng.uniform(-0.2, 0.2, (n, 3)) + [0, 0, 1]
        return RT

    ext = rng.uniform(0.3, 1, (n_gt + n_pred, 3))
    ext /= np.linalg.norm(ext, axis=1, keepdims=True)
    return {
        "image_path": "Real/test/scene_1/0000",
        "gt_class_ids": rng.integers(1, 7, n_gt), "gt_bboxes": rng.integers(0, 400, (n_gt, 4)),
        "gt_RTs": poses(n_gt), "gt_scales": ext[:n_gt], "gt_handle_visibility": np.ones(n_gt, int),
        "pred_class_ids": rng.integers(1, 7, n_pred), "pred_bboxes": rng.integers(0, 400, (n_pred, 4)),
        "pred_scores": rng.uniform(0, 1, n_pred), "pred_RTs": poses(n_pred), "pred_scales": ext[n_gt:],
    }


def test_write_then_load_dir_round_trip(tmp_path):
    a, b = sample(seed=1), sample(1, 0, seed=2)
    b["pred_RTs"] = []  # empty predictions as some evaluators store them
    b["pred_scales"] = np.zeros(0)
    R.write_result(tmp_path / "scene_2" / "results_real_test_scene_2_0001.pkl", b)
    R.write_result(tmp_path / "scene_1" / "results_real_test_scene_1_0000.pkl", a)
    (tmp_path / "notes.txt").write_text("not a pkl")
    loaded = R.load_results_dir(tmp_path)
    assert len(loaded) == 2
    for key in R.REQUIRED_FIELDS[1:]:
        np.testing.assert_allclose(loaded[0][key], a[key])
    assert loaded[1]["pred_RTs"].shape == (0, 4, 4) and loaded[1]["pred_scales"].shape == (0, 3)
    assert loaded[1]["gt_RTs"].shape == (1, 4, 4)
    assert not list(tmp_path.rglob("*.tmp"))


def test_extra_fields_are_kept_and_lists_accepted(tmp_path):
    d = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in sample().items()}
    d["pred_masks"] = "kept"
    out = R.validate_result(d, "x.pkl")
    assert out["pred_masks"] == "kept" and out["gt_RTs"].shape == (2, 4, 4) and out["gt_class_ids"].dtype == np.int64


def test_corrupt_pkl_names_the_file(tmp_path):
    R.write_result(tmp_path / "good.pkl", sample())
    bad = tmp_path / "sub" / "bad.pkl"
    bad.parent.mkdir()
    bad.write_bytes(pickle.dumps(sample())[:40])  # truncated
    with pytest.raises(R.ResultsError, match=r"bad\.pkl: not a readable pickle"):
        R.load_results_dir(tmp_path)
    bad.write_bytes(b"garbage bytes")
    with pytest.raises(R.ResultsError, match=r"bad\.pkl"):
        R.read_result(bad)


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.pop("gt_scales"), r"missing field\(s\) gt_scales"),
    (lambda d: d.__setitem__("pred_RTs", d["pred_RTs"][:, :3]),
     r"'pred_RTs' has shape \(3, 3, 4\), expected \(3, 4, 4\)"),
    (lambda d: d.__setitem__("pred_scores", d["pred_scores"][:2]), r"'pred_scores' has shape \(2,\), expected \(3,\)"),
    (lambda d: d["gt_RTs"].__setitem__((0, 0, 3), np.nan), r"'gt_RTs' has non-finite"),
    (lambda d: d["gt_class_ids"].__setitem__(0, 9), r"class ids outside 0..6"),
    (lambda d: d["pred_RTs"].__setitem__((1, 0, 0), -5.0), r"pred_RTs has det\(sR\) <= 0"),
    (lambda d: d["gt_RTs"].__setitem__((0, 3, 0), 1.0), r"gt_RTs last row"),
    (lambda d: d.__setitem__("gt_bboxes", "abc"), r"'gt_bboxes' is not numeric"),
])
def test_validate_rejects_malformed_fields(tmp_path, mutate, message):
    d = sample()
    mutate(d)
    path = tmp_path / "r.pkl"
    path.write_bytes(pickle.dumps(d))
    with pytest.raises(R.ResultsError, match=r"r\.pkl: .*" + message):
        R.read_result(path)
    with pytest.raises(R.ResultsError):  # nothing half-written when writing a bad result
        R.write_result(tmp_path / "out.pkl", d)
    assert not (tmp_path / "out.pkl").exists() and not list(tmp_path.glob("*.tmp"))


def test_missing_or_empty_dir(tmp_path):
    with pytest.raises(R.ResultsError, match="no \\*.pkl"):
        R.load_results_dir(tmp_path)
    with pytest.raises(R.ResultsError, match="not a directory"):
        R.load_results_dir(tmp_path / "nope")
    with pytest.raises(R.ResultsError, match="nope.pkl: cannot read"):
        R.read_result(tmp_path / "nope.pkl")
