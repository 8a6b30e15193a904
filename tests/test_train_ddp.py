"""DistributedDataParallel: ranks x workers split the global batch stream; 2 gloo processes (``ivfc train --ddp
2``) train as one process with the same global batch; shard specs (brace patterns, pipe:, fsspec URLs)."""
import os
import subprocess
import sys

import fsspec
import pytest
import torch
from test_train_data_shards import write_shards

from ivfc_tools.train import data as D
from ivfc_tools.train import sampling as S
from ivfc_tools.train import shardspec as SS
from ivfc_tools.train import trainer as T

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return write_shards(tmp_path_factory.mktemp("ddp") / "train", 16, per_shard=4, seed=31, split="train",
                        per_frame=2, size_jitter=0.3)


@pytest.mark.parametrize("world,workers", [(1, 2), (2, 1), (2, 3), (4, 2)])
def test_ranks_and_workers_deal_the_one_process_batches(world, workers):
    """Each rank's DataLoader (its workers taken in turn) yields its slice of every global batch, in order: the
    ranks' slices of step k concatenate to the one process's batch k (here from batch skip on)."""
    n, B, skip = 45, 8, 1
    one = S.unit_positions(n, B, 0, 1, skip)
    per_rank = []
    for r in range(world):
        per_worker = [S.unit_positions(n, B, w, workers, skip, rank=r, world=world) for w in range(workers)]
        b = B // world
        chunks = [[p[i:i + b] for i in range(0, len(p), b)] for p in per_worker]
        per_rank.append([c[k] for k in range(max(map(len, chunks))) for c in chunks if k < len(c)])
    steps = [sum((per_rank[r][k] for r in range(world)), []) for k in range(len(per_rank[0]))]
    assert [x for s in steps for x in s] == one and all(len(s) == B for s in steps)
    with pytest.raises(S.SamplingError, match="multiple of the 3 ranks"):
        S.unit_positions(n, B, 0, 1, rank=0, world=3)


def test_dataset_draws_per_rank(shards):
    ds = D.ShardDataset(shards, input_size=32, map_size=8, train=True, seed=3)
    ds.set_epoch(2, skip_batches=1, batch_size=4)
    one = [e.key for _, e in ds.draws()]
    r0 = [e.key for _, e in ds.draws(0, 1, 0, 2)]
    r1 = [e.key for _, e in ds.draws(0, 1, 1, 2)]
    assert sum(([*r0[i:i + 2], *r1[i:i + 2]] for i in range(0, len(r0), 2)), []) == one


@pytest.mark.slow
def test_ddp_two_gloo_processes_match_one_process(shards, tmp_path):
    """``ivfc train --ddp 2`` (torchrun --standalone, gloo, global batch 8 = 2 x 4) logs the same loss per
    iteration and ends with the same weights as one process with batch 8 (the oracle pose head: GroupNorm and
    per-sample mean losses, so the split is exact up to float summation order). Rank 0 alone writes the run."""
    args = ["--shards", ",".join(shards), "--oracle", "ivfc", "--iters", "6", "--batch-size", "8",
            "--log-every", "1", "--lr", "5e-3", "--quiet"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(T.Path(T.__file__).parents[2]),
                                                        os.environ.get("PYTHONPATH", "")])}
    r = subprocess.run([sys.executable, "-m", "ivfc_tools.train", *args, "--out", str(tmp_path / "ddp"), "--ddp", "2"],
                       env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    ref = T.train(T.TrainConfig(shards=list(shards), out=str(tmp_path / "one"), preset="cpu-small", oracle="ivfc",
                                iters=6, batch_size=8, log_every=1, lr=5e-3), progress=False)
    la, lb = T.read_log(ref), T.read_log(tmp_path / "ddp")
    assert [x["iter"] for x in lb] == list(range(1, 7))
    for a, b in zip(la, lb):
        for k in ("total", "rot", "pm", "trans"):
            assert b[k] == pytest.approx(a[k], rel=1e-5, abs=1e-7), (a["iter"], k)
    assert la[-1]["total"] != la[0]["total"]
    a, b = T.load_checkpoint(ref), T.load_checkpoint(tmp_path / "ddp")
    assert b["config"]["world_size"] == 2 and len(b["rng_ranks"]) == 2
    for k in a["model"]:
        torch.testing.assert_close(b["model"][k], a["model"][k], rtol=1e-4, atol=1e-5)
    assert sorted(p.name for p in (tmp_path / "ddp").iterdir()) == ["checkpoint.pt", "config.json", "log.jsonl"]


def test_shard_specs_braces_pipe_and_fsspec_urls(shards, tmp_path, monkeypatch):
    monkeypatch.setenv("IVFC_SHARD_CACHE", str(tmp_path / "cache"))
    assert SS.split_items("a{0,1}.tar,b,,{x,y}/c") == ["a{0,1}.tar", "b", "{x,y}/c"]
    assert SS.expand_braces("s-{000008..000010}.tar") == ["s-000008.tar", "s-000009.tar", "s-000010.tar"]
    assert SS.expand_braces("{a,b}-{1..2}{,x}") == ["a-1", "a-1x", "a-2", "a-2x", "b-1", "b-1x", "b-2", "b-2x"]
    assert SS.expand_braces("keep{this}") == ["keep{this}"]
    with pytest.raises(SS.ShardSpecError, match="unbalanced"):
        SS.expand_braces("s-{0..2.tar")
    # a brace pattern over the local shards (they are named ...-000000.tar ... -000003.tar)
    pattern = shards[0].replace("000000", "{000000..000003}")
    assert D.list_shards(pattern) == shards
    assert D.list_shards(f"{pattern},{shards[0]}") == shards + shards[:1]
    assert S.parse_sources(f"camera={pattern},real={shards[0]}") == {"camera": [pattern], "real": [shards[0]]}
    # pipe: commands and an fsspec URL (its in-memory filesystem) give byte-identical cached copies
    piped = D.list_shards(f"pipe:cat {pattern}")
    assert len(piped) == 4 and all(p.startswith(str(tmp_path / "cache")) for p in piped)
    assert [open(p, "rb").read() for p in piped] == [open(p, "rb").read() for p in shards]
    fs = fsspec.filesystem("memory")
    for i, p in enumerate(shards):
        fs.pipe(f"/bucket/s-{i:02d}.tar", open(p, "rb").read())
    remote = D.list_shards("memory://bucket/s-{00..03}.tar")
    assert [open(p, "rb").read() for p in remote] == [open(p, "rb").read() for p in shards]
    a = D.ShardDataset(remote, input_size=32, map_size=8, seed=1)
    b = D.ShardDataset(shards, input_size=32, map_size=8, seed=1)
    assert [e.key for _, e in a.draws()] == [e.key for _, e in b.draws()]
    assert D.list_shards("memory://bucket/s-00.tar") == remote[:1]          # cached: not fetched again
    with pytest.raises(D.DataError, match=r"pipe:exit 3: command exited with status 3"):
        D.list_shards("pipe:exit 3")
    with pytest.raises(D.DataError, match="memory://bucket/none.tar: cannot fetch"):
        D.list_shards("memory://bucket/none.tar")
    monkeypatch.setitem(sys.modules, "fsspec", None)
    with pytest.raises(D.DataError, match="need fsspec"):
        D.list_shards("s3://bucket/x.tar")
    assert not list((tmp_path / "cache").glob(".*.tmp"))                     # no temporary leftovers
