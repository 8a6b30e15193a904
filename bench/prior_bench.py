"""chamfer-mean at ShapeNet scale: time and quality of the prior on N synthetic meshes of one category.

    .venv/bin/python bench/prior_bench.py [--n 500] [--category mug] [--points 1024] [--iters 300] [--batch 16]

Writes N ``ivfc synth`` shapes (``ivfc_tools.synth.shapes.make_shape``, random metric size) as OBJs in the
flat layout in a temp dir, loads them as build-prior does (``loading.load_category``: NOCS normalization, area
samples, farthest-point sampling; timed as "sampling", with ``cache_dir`` filled, then again read from that
cache), then times ``chamfer_mean_prior`` on the N clouds and
prints the mean Chamfer distance from the prior to all N shapes next to two baselines: a randomly chosen
instance (mean over 20 instances of its mean Chamfer to the others) and the full-batch optimisation on the
first --full shapes (evaluated on all N).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ivfc_tools.prior.chamfer import chamfer_mean_prior, mean_chamfer  # noqa: E402
from ivfc_tools.prior.loading import discover, load_category  # noqa: E402
from ivfc_tools.synth.shapes import make_shape  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=500)
    ap.add_argument("--category", default="mug")
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--iters", type=int, default=300)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--full", type=int, default=16, help="shapes of the full-batch baseline")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    import torch

    print(f"torch threads {torch.get_num_threads()}")
    rng = np.random.default_rng(a.seed)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / a.category).mkdir()
        t0 = time.perf_counter()
        for i in range(a.n):
            m = make_shape(a.category, rng).mesh.copy()
            m.apply_scale(float(rng.uniform(0.08, 0.3)))
            m.export(root / a.category / f"{i:04d}.obj")
        t1 = time.perf_counter()
        found = discover(root, "flat", (a.category,))[1]
        cc = load_category(a.category, found[a.category], root, seed=a.seed, n_points=a.points,
                           cache_dir=root / "cache")
        t2 = time.perf_counter()
        again = load_category(a.category, found[a.category], root, seed=a.seed, n_points=a.points,
                              cache_dir=root / "cache")
        tc = time.perf_counter()
        assert np.array_equal(again.points, cc.points)
    clouds = cc.points
    print(f"{a.n} {a.category} meshes: write {t1 - t0:.1f} s, load + sampling {t2 - t1:.1f} s "
          f"({(t2 - t1) / a.n * 1000:.0f} ms/mesh), from the cache {tc - t2:.1f} s; {len(cc.used)} used, "
          f"{len(cc.skipped)} skipped")
    t3 = time.perf_counter()
    prior = chamfer_mean_prior(clouds, n_points=a.points, iters=a.iters, seed=a.seed, batch=a.batch)
    t4 = time.perf_counter()
    full = chamfer_mean_prior(clouds[:a.full], n_points=a.points, iters=a.iters, seed=a.seed, batch=a.full)
    t5 = time.perf_counter()
    pick = np.random.default_rng(1).choice(len(clouds), 20, replace=False)
    singles = [mean_chamfer(clouds[i], np.delete(clouds, i, axis=0)) for i in pick]
    print(f"chamfer-mean ({a.iters} steps, batch {a.batch}) on {len(clouds)} shapes: {t4 - t3:.1f} s")
    print(f"  mean Chamfer to the {len(clouds)} shapes: prior {mean_chamfer(prior, clouds):.4f}, full batch on the "
          f"first {a.full} ({t5 - t4:.1f} s) {mean_chamfer(full, clouds):.4f}, random instance "
          f"{np.mean(singles):.4f}")


if __name__ == "__main__":
    main()
