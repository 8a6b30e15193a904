"""Pose derivation (Umeyama + RANSAC of _coord.png to depth): exactness, robustness, and accuracy on rendered
frames whose label pkls were removed; the label cache and `ivfc datasets labels`."""
import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from ivfc_tools import conventions as cv
from ivfc_tools.datasets import open_dataset
from ivfc_tools.datasets.cli import datasets as datasets_cli
from ivfc_tools.datasets.derive import align_similarity, umeyama
from ivfc_tools.datasets.labels import read_label

from helpers import datasets_fixtures as F


def _sim(seed):
    R = Rotation.random(random_state=seed).as_matrix()
    return 0.18, R, np.array([0.05, -0.02, 0.7])


def test_umeyama_exact_and_proper():
    rng = np.random.default_rng(0)
    p = rng.uniform(-0.5, 0.5, (50, 3))
    s, R, t = _sim(1)
    fs, fR, ft = umeyama(p, cv.to_camera(p, s, R, t))
    assert abs(fs - s) < 1e-12 and np.allclose(fR, R) and np.allclose(ft, t)
    # mirrored data: still a proper rotation (det +1), never a reflection
    _, fR, _ = umeyama(p, cv.to_camera(p * [1, 1, -1], s, R, t))
    assert np.isclose(np.linalg.det(fR), 1.0)


def test_ransac_rejects_outliers():
    rng = np.random.default_rng(1)
    p = rng.uniform(-0.5, 0.5, (400, 3))
    s, R, t = _sim(2)
    X = cv.to_camera(p, s, R, t) + rng.normal(0, 0.0005, (400, 3))
    bad = rng.random(400) < 0.3  # 30% gross outliers (an occluder's depth)
    X[bad] += rng.uniform(-0.1, 0.1, (bad.sum(), 3))
    plain = umeyama(p, X)
    al = align_similarity(p, X)
    ang = lambda A: np.degrees(np.arccos(np.clip((np.trace(A.T @ R) - 1) / 2, -1, 1)))  # noqa: E731
    assert ang(plain[1]) > 1.0  # least squares alone is pulled away
    assert ang(al.R) < 0.3 and np.linalg.norm(al.t - t) < 0.001 and abs(al.s / s - 1) < 0.005
    assert (al.inliers[~bad]).mean() > 0.97 and (al.inliers[bad]).mean() < 0.05


def _errors(inst, s, R, t):
    rot = np.degrees(np.arccos(np.clip((np.trace(inst.R.T @ R) - 1) / 2, -1, 1)))
    return rot, 1000 * np.linalg.norm(inst.t - t), abs(inst.s / s - 1)


@pytest.fixture(scope="module")
def unlabelled(tmp_path_factory):
    root = F.copy_root(tmp_path_factory.mktemp("derive") / "data")
    for p in root.rglob("*_label.pkl"):
        p.unlink()
    return root


@pytest.mark.slow
def test_derived_poses_match_ground_truth(unlabelled, tmp_path):
    _, truth = F.build()
    before = sorted(p.relative_to(unlabelled) for p in unlabelled.rglob("*"))
    errs = []
    cache = tmp_path / "cache"
    for name, split in (("real275", "train"), ("camera25", "train")):
        ds = open_dataset(name, unlabelled, split, derive=True, cache_dir=cache)
        frames = list(ds.frames())
        assert frames and all(f.label_source == "derived" for f in frames)
        for fr in frames:
            for inst in fr.instances:
                errs.append(_errors(inst, *truth[(name, split, fr.frame)][inst.instance_id]))
        # the tiny can (14 px) and the oversized frame are still filtered, and reported
        assert all(s.kind == "filter" for s in ds.skipped)
    errs = np.array(errs)
    q = np.percentile(errs, [50, 90, 100], axis=0)
    print(f"\nderived vs truth over {len(errs)} instances (median/p90/max): rotation {q[:, 0].round(3)} deg, "
          f"translation {q[:, 1].round(3)} mm, scale {(100 * q[:, 2]).round(3)} %")
    assert len(errs) >= 20
    assert q[0, 0] < 1.0 and q[0, 1] < 3.0 and q[0, 2] < 0.01
    assert q[2, 0] < 3.0 and q[2, 1] < 10.0 and q[2, 2] < 0.03
    # the dataset dir is untouched; the cache mirrors the dataset tree in SPD format and is read back
    assert sorted(p.relative_to(unlabelled) for p in unlabelled.rglob("*")) == before
    lab = read_label(cache / "Real" / "train" / "scene_1" / "0000_label.pkl")
    assert lab["label_source"] == "derived" and lab["mug_meta_applied"] is False
    assert lab["poses"].shape == (3, 4, 4) and list(lab["instance_ids"]) == [1, 2, 3]
    assert (lab["derive_rms_m"] < 0.002).all()
    ds = open_dataset("real275", unlabelled, "train", cache_dir=cache)
    frames = list(ds.frames())
    assert {f.label_source for f in frames} == {"cache"}
    assert any("< 64" in s.reason for s in ds.skipped)  # skips recorded in the cache are re-reported


def test_without_derive_frames_are_reported_unlabelled(unlabelled):
    ds = open_dataset("camera25", unlabelled, "train")
    assert list(ds.frames()) == []
    assert len(ds.skipped) == 3 and all(s.kind == "unlabelled" for s in ds.skipped)


def test_labels_cli_writes_and_resumes(unlabelled, tmp_path):
    _, truth = F.build()
    out = tmp_path / "cache"
    runner = CliRunner()
    args = ["labels", "--dataset", "camera25", "--root", str(unlabelled), "--split", "train", "--derive",
            "--out", str(out)]
    res = runner.invoke(datasets_cli, args)
    assert res.exit_code == 0, res.output
    assert "written 3" in res.output
    files = sorted(out.rglob("*_label.pkl"))
    assert [p.relative_to(out).as_posix() for p in files] == [f"CAMERA/train/{k:05d}/0000_label.pkl"
                                                              for k in range(3)]
    lab = read_label(files[0])
    for i, inst_id in enumerate(lab["instance_ids"]):
        s, R, t = truth[("camera25", "train", "00000/0000")][inst_id]
        assert np.linalg.norm(lab["translations"][i] - t) < 0.003
    files[1].unlink()
    import subprocess
    import sys

    from ivfc_tools.fsutil import _host_tag
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()  # a label write cut by a kill -9 (fsutil.atomic_path's temporary name, a dead writer)
    cut = files[1].parent / f".{files[1].name}.{gone.pid}-{_host_tag()}-x.tmp"
    cut.write_bytes(b"half a pickle")
    res = runner.invoke(datasets_cli, args + ["--workers", "2"])
    assert res.exit_code == 0 and "written 1" in res.output and "resumed 2" in res.output
    assert not cut.exists()
    # test split: labels from gts (matched), no derivation needed
    res = runner.invoke(datasets_cli, ["labels", "--dataset", "real275", "--root", str(unlabelled), "--split",
                                       "test", "--out", str(out)])
    assert res.exit_code == 0 and "written 2" in res.output, res.output
    lab = read_label(out / "Real" / "test" / "scene_1" / "0000_label.pkl")
    assert list(lab["handle_visibility"]) == [False, True, True]
    # never into the dataset directory
    res = runner.invoke(datasets_cli, args[:-1] + [str(unlabelled / "cache")])
    assert res.exit_code != 0 and "outside the dataset directory" in res.output


def test_derived_with_mug_meta_written_in_spd_mug_frame(unlabelled, tmp_path):
    import pickle

    _, truth = F.build()
    shift, scale = np.array([-0.06, 0.01, 0.0]), 1.1
    mm = tmp_path / "mug_meta.pkl"
    with open(mm, "wb") as f:
        pickle.dump({"mug_blue": [shift, scale]}, f)
    cache = tmp_path / "c"
    ds = open_dataset("real275", unlabelled, "train", derive=True, cache_dir=cache, mug_meta=mm)
    fr = next(f for f in ds.frames() if f.frame == "scene_1/0000")
    mug = next(i for i in fr.instances if i.category == "mug")
    s, R, t = truth[("real275", "train", "scene_1/0000")][mug.instance_id]
    assert abs(mug.s - s / scale) / (s / scale) < 0.01
    assert np.linalg.norm(mug.t - (t - s * R @ shift)) < 0.003
    lab = read_label(cache / "Real" / "train" / "scene_1" / "0000_label.pkl")
    assert lab["mug_meta_applied"] is True


def test_derivation_robust_to_depth_noise_and_outliers(tmp_path):
    """Sensor-like depth: 2 mm noise and 5% of the pixels replaced by far background (mask bleeding)."""
    from PIL import Image

    _, truth = F.build()
    root = F.copy_root(tmp_path / "data")
    rng = np.random.default_rng(3)
    scene = root / "Real" / "train" / "scene_1"
    for p in scene.glob("*_label.pkl"):
        p.unlink()
    for p in scene.glob("*_depth.png"):
        d = np.asarray(Image.open(p)).astype(np.float64)
        valid = d > 0
        d[valid] += rng.normal(0, 2.0, valid.sum())
        d[valid & (rng.random(d.shape) < 0.05)] = 1500.0
        Image.fromarray(np.clip(np.rint(d), 0, 65535).astype(np.uint16)).save(p)
    errs = []
    for fr in open_dataset("real275", root, "train", derive=True).frames():
        if fr.frame.startswith("scene_1/"):
            for inst in fr.instances:
                errs.append(_errors(inst, *truth[("real275", "train", fr.frame)][inst.instance_id]))
    errs = np.array(errs)
    med = np.median(errs, axis=0)
    print(f"\nnoisy depth, {len(errs)} instances: median rotation {med[0]:.3f} deg, translation {med[1]:.3f} mm")
    assert len(errs) == 12 and med[0] < 1.0 and med[1] < 3.0 and errs[:, 0].max() < 3.0


def test_cache_labels_same_files_whatever_the_worker_count(unlabelled, tmp_path):
    from ivfc_tools.datasets.nocs import cache_labels

    got = []
    for workers in (1, 2):
        ds = open_dataset("camera25", unlabelled, "train", cache_dir=tmp_path / f"w{workers}", derive=True)
        counts = cache_labels(ds, progress=False, workers=workers)
        files = {p.relative_to(ds.cache_dir).as_posix(): p.read_bytes()
                 for p in sorted(ds.cache_dir.rglob("*_label.pkl"))}
        got.append((counts, [(str(s.path), s.reason, s.kind) for s in ds.skipped], files))
    assert got[0][0]["written"] == 3 and len(got[0][2]) == 3
    assert got[0] == got[1]
