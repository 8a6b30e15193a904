"""Ray executor overhead: ``ivfc render --executor ray`` against the local run on the same data, per shard.

    .venv/bin/python bench/render_ray_bench.py --root DATA --priors PRIORS [--dataset real275] [--split train]
                                               [--shard-size 100] [--cpus 2]

Starts a local Ray with --cpus CPUs (timed apart: ``ray start`` s), renders the split with the local executor
at ``--workers`` = --cpus and with the Ray executor (one task per shard), checks that the shards are
byte-identical, and prints both wall times and (ray - local) / shards: what a shard costs extra on Ray
(task scheduling, shipping the shard's frames, a Worker and its mesh cache per Ray worker process).
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", required=True)
    ap.add_argument("--priors", required=True)
    ap.add_argument("--dataset", default="real275", choices=("real275", "camera25"))
    ap.add_argument("--split", default="train")
    ap.add_argument("--shard-size", type=int, default=100)
    ap.add_argument("--cpus", type=int, default=2)
    args = ap.parse_args()

    import ray

    from ivfc_tools.datasets import open_dataset
    from ivfc_tools.fsutil import file_sha256
    from ivfc_tools.render.config import RenderConfig
    from ivfc_tools.render.ray_executor import RayExecutor
    from ivfc_tools.render.run import run_render

    frames = list(open_dataset(args.dataset, args.root, args.split, verify_depth=False).frames(workers=args.cpus))
    tmp = Path(tempfile.mkdtemp(prefix="ivfc_ray_bench_"))
    t = time.perf_counter()
    ray.init(num_cpus=args.cpus, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}})
    t_ray = time.perf_counter() - t
    walls, tars = {}, {}
    for name, executor, workers in (("local", None, args.cpus), ("ray", RayExecutor(), 1)):
        cfg = RenderConfig(dataset=args.dataset, split=args.split, root=args.root, priors=Path(args.priors),
                           out=tmp / name, workers=workers, shard_size=args.shard_size, progress=False)
        t = time.perf_counter()
        res = run_render(frames, cfg, executor=executor)
        walls[name] = time.perf_counter() - t
        tars[name] = {p.name: file_sha256(p) for p in sorted((tmp / name).glob("*.tar"))}
        n_shards, n = len(tars[name]), res.samples
    ray.shutdown()
    print(f"{n} samples in {n_shards} shards of {args.shard_size}; ray start {t_ray:.1f} s; load average "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    print(f"local --workers {args.cpus}: {walls['local']:.1f} s ({n / walls['local']:.1f} inst/s); ray {args.cpus} "
          f"CPUs: {walls['ray']:.1f} s ({n / walls['ray']:.1f} inst/s); overhead "
          f"{(walls['ray'] - walls['local']) / n_shards:+.2f} s per shard; "
          f"shards identical: {tars['ray'] == tars['local']}")


if __name__ == "__main__":
    main()
