"""The real-data path of ``ivfc render``: an unlabelled train split fails loudly without labels, ``--derive``
derives them into ``--cache-dir`` while reading (and a later run reads them back), a wrong ``--priors`` is reported
before the split is read, ``--json`` summaries, and ``ivfc datasets check`` saying what a render still needs."""
import json
import re

import pytest
from click.testing import CliRunner

from ivfc_tools import conventions as cv
from ivfc_tools.cli import main
from ivfc_tools.datasets import open_dataset
from ivfc_tools.fsutil import file_sha256

from helpers import datasets_fixtures as F
from helpers.render_fixtures import write_priors

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def unlabelled(tmp_path_factory):
    base = tmp_path_factory.mktemp("realdata")
    root = F.copy_root(base / "data")
    for p in root.rglob("*_label.pkl"):
        p.unlink()
    return root, write_priors(base / "PRIORS", cv.CATEGORIES)


def _render(root, priors, out, *extra):
    return CliRunner().invoke(main, ["render", "--dataset", "real275", "--root", str(root), "--split", "train",
                                     "--priors", str(priors), "--out", str(out), "--map-size", "32",
                                     "--rgb-size", "32", "--workers", "1", *extra])


def test_unlabelled_split_fails_loudly(unlabelled, tmp_path):
    root, priors = unlabelled
    r = _render(root, priors, tmp_path / "o", "--cache-dir", str(tmp_path / "fresh-cache"))
    assert r.exit_code == 1
    msg = r.output.strip().splitlines()[-1]
    assert msg.startswith("Error: no instance to render: the reader dropped everything (")
    assert "unlabelled" in msg and "--derive" in msg
    assert not list((tmp_path / "o").glob("*.tar")) and not (tmp_path / "o" / "manifest.json").exists()


def test_derive_on_the_fly_then_from_the_cache(unlabelled, tmp_path):
    root, priors = unlabelled
    cache = tmp_path / "cache"
    r = _render(root, priors, tmp_path / "a", "--derive", "--cache-dir", str(cache), "--json")
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    n = sum(len(f.instances) for f in open_dataset("real275", root, "train", cache_dir=cache).frames())
    frames = open_dataset("real275", root, "train").list_frames()
    assert n > 0 and summary["samples"] == n and summary["skipped"] == 0
    assert sorted(p.relative_to(cache).as_posix() for p in cache.rglob("*_label.pkl")) == [
        f"Real/train/{f}_label.pkl" for f in frames]
    # the cache alone (no --derive) now labels the split: the same shards, byte for byte
    r = _render(root, priors, tmp_path / "b", "--cache-dir", str(cache), "--quiet")
    assert r.exit_code == 0, r.output
    shards = sorted(p.name for p in (tmp_path / "a").glob("*.tar"))
    assert shards and shards == sorted(p.name for p in (tmp_path / "b").glob("*.tar"))
    for s in shards:
        assert file_sha256(tmp_path / "a" / s) == file_sha256(tmp_path / "b" / s)
    # the cache must lie outside the dataset, like --out
    r = _render(root, priors, tmp_path / "c", "--derive", "--cache-dir", str(root / "cache"))
    assert r.exit_code == 1 and "outside the dataset directory" in r.output
    assert not (root / "cache").exists()


def test_wrong_priors_is_reported_before_reading(unlabelled, tmp_path, monkeypatch):
    from ivfc_tools.datasets.base import Dataset

    def no_reading(self, *a, **kw):
        raise AssertionError("the split was read")

    monkeypatch.setattr(Dataset, "frames", no_reading)
    root, _ = unlabelled
    r = _render(root, tmp_path / "nope", tmp_path / "o", "--derive")
    assert r.exit_code == 1 and r.output.strip().splitlines() == [
        f"Error: {tmp_path / 'nope'}: --priors is not a directory (the output folder of ivfc build-prior)"]
    (tmp_path / "empty").mkdir()
    r = _render(root, tmp_path / "empty", tmp_path / "o", "--derive")
    assert r.exit_code == 1 and "not an ivfc build-prior output" in r.output


def test_datasets_check_says_what_a_render_needs(unlabelled, tmp_path):
    root, _ = unlabelled
    r = CliRunner().invoke(main, ["datasets", "check", "--dataset", "real275", "--root", str(root), "--split",
                                  "train", "--json"])
    assert r.exit_code == 0, r.output
    (split,) = json.loads(r.stdout)["splits"]
    n = len(open_dataset("real275", root, "train").list_frames())
    assert split["skipped"]["unlabelled"] == n and split["frames"] == 0
    assert len(split["render_needs"]) == 1 and split["render_needs"][0].startswith(f"labels for {n} frame(s): ")
    r = CliRunner().invoke(main, ["datasets", "check", "--dataset", "real275", "--root", str(root), "--split",
                                  "train", "--derive"])
    assert r.exit_code == 0 and "  render: ready" in r.output, r.output
    # a missing model file is named
    model = next((root / "obj_models" / "real_train").glob("*.obj"))
    moved = tmp_path / model.name
    model.rename(moved)
    try:
        r = CliRunner().invoke(main, ["datasets", "check", "--dataset", "real275", "--root", str(root), "--split",
                                      "train", "--derive", "--json"])
        needs = json.loads(r.stdout)["splits"][0]["render_needs"]
    finally:
        moved.rename(model)
    assert len(needs) == 1 and re.match(r"[1-9]\d* broken or missing file\(s\) \(those frames or instances are "
                                        r"skipped\), first: ", needs[0]) and f"model file {model} missing" in needs[0]
