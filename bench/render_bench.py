"""ivfc render throughput: instances/s with a per-stage breakdown (read, render, encode, write), side by side for
each --workers value, on ivfc synth data at the render defaults (map 128, rgb 256, pad 2, float32, ZIP).

    .venv/bin/python bench/render_bench.py [--data DIR] [--priors DIR] [--instances 600] [--workers 1,2]

--data: an ``ivfc synth`` output (made with ``--scale tiny --layouts real275`` into a temp dir if omitted);
its frames are repeated (each copy re-reads and re-decodes its images) until --instances instances.
--priors: an ``ivfc build-prior`` output; if omitted, consensus meshes are built from the SPD priors in
ivfc_tools/data (SPD's priors) with ivfc_tools.prior.consensus (Poisson depth 8, like build-prior).
``inst/s`` is the end-to-end wall rate (process start-up included). Per-stage numbers are per instance, summed
over workers (read/render/encode in the workers, write in the main process), as CPU ms (process_time, GL driver
threads included) and wall ms. ``cpu-bound inst/s``: the rate the measured CPU work reaches when this run has
the machine's cores to itself: min(workers / worker CPU per instance, cores / all CPU per instance, writer
included); on a shared machine the wall rate is lower by the contention. ``mesh``: loading meshes into each
worker's cache (once per mesh and worker, so it shrinks per instance on larger splits).
"""
from __future__ import annotations

import argparse
import copy
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from ivfc_tools.data import SPD_MEAN_POINTS as SPD  # noqa: E402


def make_priors(out: Path) -> Path:
    import numpy as np

    from ivfc_tools import conventions as cv
    from ivfc_tools.prior.consensus import build_consensus

    pts = np.load(SPD)
    for i, cat in enumerate(cv.CATEGORIES):
        (out / cat).mkdir(parents=True, exist_ok=True)
        mesh, _ = build_consensus(pts[i])
        mesh.export(out / cat / "consensus.obj")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data")
    ap.add_argument("--priors")
    ap.add_argument("--split", default="test")
    ap.add_argument("--instances", type=int, default=600)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--backend", default="raycast")
    ap.add_argument("--half", action="store_true")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    from ivfc_tools.render.datasets import open_dataset
    from ivfc_tools.render.maps import MapParams
    from ivfc_tools.render.pipeline import RenderConfig, run_render

    tmp = Path(tempfile.mkdtemp(prefix="ivfc_render_bench_"))
    data = Path(args.data) if args.data else tmp / "synth"
    if not args.data:
        subprocess.run([sys.executable, "-m", "ivfc_tools.cli", "synth", "--out", str(data), "--scale", "tiny",
                        "--layouts", "real275"], check=True, cwd=REPO)
    priors = Path(args.priors) if args.priors else make_priors(tmp / "PRIORS")
    base = list(open_dataset("real275", data, args.split).frames())
    per = sum(len(f.instances) for f in base)
    frames, r = [], 0
    while sum(len(f.instances) for f in frames) < args.instances:
        for f in base:
            g = copy.copy(f)
            g.frame = f"rep{r:04d}/{f.frame}"
            frames.append(g)
        r += 1
    n = sum(len(f.instances) for f in frames)
    print(f"data {data} ({len(base)} frames, {per} instances) x{r} = {n} instances; priors {priors}")
    print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    print(f"{'workers':>7} {'inst/s':>8} {'wall s':>7} {'cpu-bound inst/s':>17} | CPU ms/inst: "
          f"{'read':>5} {'mesh':>5} {'render':>6} {'encode':>6} {'write':>5} | wall ms/inst: "
          f"{'read':>5} {'mesh':>5} {'render':>6} {'encode':>6} {'write':>5}")
    for w in [int(x) for x in args.workers.split(",")]:
        cfg = RenderConfig(dataset="real275", split=args.split, root=str(data), priors=priors,
                           out=tmp / f"out_w{w}", backend=args.backend, workers=w,
                           params=MapParams(half=args.half), shard_size=1000, progress=False)
        t0 = time.perf_counter()
        res = run_render(frames, cfg)
        wall = time.perf_counter() - t0
        k = max(res.samples, 1)
        tw = {s: 1e3 * v / k for s, v in res.timings.items()}
        tc = {s: 1e3 * v / k for s, v in res.cpu.items()}
        worker_cpu = tc["read"] + tc["mesh"] + tc["render"] + tc["encode"]
        # all processes share the machine's cores: workers and the writing main process together
        bound = 1e3 / max((worker_cpu + tc["write"]) / min(w + 1, os.cpu_count()), worker_cpu / w, 1e-9)
        print(f"{w:>7} {res.samples / wall:>8.1f} {wall:>7.2f} {bound:>17.1f} | {'':12s}"
              f"{tc['read']:>5.2f} {tc['mesh']:>5.2f} {tc['render']:>6.2f} {tc['encode']:>6.2f} {tc['write']:>5.2f}"
              f" | {'':13s}{tw['read']:>5.2f} {tw['mesh']:>5.2f} {tw['render']:>6.2f} {tw['encode']:>6.2f}"
              f" {tw['write']:>5.2f}")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    print(f"outputs in {tmp}")


if __name__ == "__main__":
    main()
