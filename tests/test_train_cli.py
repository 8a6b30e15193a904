"""``ivfc eval`` usage errors and ``ivfc experiment oracle`` as a command line."""
import json

import pytest
from click.testing import CliRunner
from test_train_data_shards import write_shards

from ivfc_tools.cli import main


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    return (write_shards(root / "train", 8, per_shard=8, seed=21, split="train", per_frame=1),
            write_shards(root / "test", 6, per_shard=6, seed=22, split="test"))


@pytest.mark.parametrize("args,message", [
    ([], "exactly one of --checkpoint"),
    (["--checkpoint", "{ckpt}", "--results", "{res}"], "exactly one of --checkpoint"),
    (["--checkpoint", "{ckpt}"], "--checkpoint needs either --shards"),
])
def test_eval_usage_errors(tmp_path, args, message):
    (tmp_path / "ck").mkdir()
    (tmp_path / "res").mkdir()
    args = [a.format(ckpt=tmp_path / "ck", res=tmp_path / "res") for a in args]
    r = CliRunner().invoke(main, ["eval", *args, "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and message in r.output and "Traceback" not in r.output
    assert not (tmp_path / "o").exists()


def test_eval_results_dir_without_pkls_is_a_one_line_error(tmp_path):
    (tmp_path / "res").mkdir()
    r = CliRunner().invoke(main, ["eval", "--results", str(tmp_path / "res"), "--out", str(tmp_path / "o")])
    assert r.exit_code == 1 and "res" in r.output and "Traceback" not in r.output


def test_experiment_oracle_cli(shards, tmp_path):
    train, test = shards
    out = tmp_path / "o"
    r = CliRunner().invoke(main, ["experiment", "oracle", "--shards", ",".join(train), "--test", test[0], "--out",
                                  str(out), "--maps", "ball,nocs", "--iters", "1", "--batch-size", "4", "--quiet"])
    assert r.exit_code == 0, r.output
    assert "oracle.md" in r.output
    doc = json.loads((out / "oracle.json").read_text())
    assert set(doc) == {"nocs", "ball"}
    assert all(0.0 <= v <= 100.0 for m in doc.values() for v in m["scale_agnostic"].values() if v is not None)
    assert (out / "oracle.png").read_bytes()[:4] == b"\x89PNG"
    r = CliRunner().invoke(main, ["experiment", "oracle", "--shards", train[0], "--test", test[0], "--out",
                                  str(tmp_path / "p"), "--maps", "ivfc,foo"])
    assert r.exit_code != 0 and "foo" in r.output and "Traceback" not in r.output and not (tmp_path / "p").exists()
