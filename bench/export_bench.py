"""ivfc export --format givepose throughput: instances/s for each --workers value (full-frame PNGs of every map).

    PYTHONPATH=. .venv/bin/python bench/export_bench.py [--data DIR] [--priors DIR] [--split test]
                                                        [--maps ivfc,nocs,ball] [--workers 1,2] [--repeat 2]
                                                        [--instances N]

--data: an ``ivfc synth`` output with the REAL275 layout (``--scale tiny --layouts real275`` into a temp dir if
omitted); --priors: an ``ivfc build-prior`` output (else consensus meshes built from the SPD priors in
ivfc_tools/data, as bench/render_bench.py makes them); --instances: replicate the split's scene folders
(bench/render_bench.py's symlink tree) until it holds N instances (default: the split as it is, which for
synth tiny is 2 frames, so the workers' start-up weighs). The split is read once; each row times what the export
command does after that: start the workers (or the in-process renderer), check the models, render, encode and
write every PNG (``export_workers`` + ``export_givepose``), best of --repeat runs. The trees of all runs are
compared: the line ``identical`` says whether every worker count wrote the same bytes.
"""
from __future__ import annotations

import argparse
import hashlib
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))


def tree_hash(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*.png")):
        h.update(p.relative_to(folder).as_posix().encode() + b"\0" + p.read_bytes())
    return h.hexdigest()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path)
    ap.add_argument("--priors", type=Path)
    ap.add_argument("--split", default="test")
    ap.add_argument("--maps", default="ivfc,nocs,ball")
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--backend", default="raycast")
    ap.add_argument("--instances", type=int, default=0)
    args = ap.parse_args()

    import numpy as np

    from ivfc_tools.datasets import open_dataset
    from ivfc_tools.prior.store import load_consensus
    from ivfc_tools.render.export import export_givepose, export_workers
    from ivfc_tools.render.worker import prestart

    counts = [int(w) for w in args.workers.split(",")]
    prestart(args.backend, max(counts))  # the fork server starts while the split is read, as in the command
    tmp = Path(tempfile.mkdtemp(prefix="ivfc-export-bench-"))
    data = args.data
    if data is None:
        data = tmp / "synth"
        subprocess.run([sys.executable, "-m", "ivfc_tools", "synth", "--out", str(data), "--scale", "tiny",
                        "--layouts", "real275", "--quiet"], check=True, cwd=REPO)
    priors = args.priors
    if priors is None:
        from render_bench import make_priors

        priors = make_priors(tmp / "PRIORS")
    if args.instances:
        from render_bench import replicate

        data = replicate(data, tmp / "replicated", "real275", args.split, args.instances)[0]
    maps = tuple(args.maps.split(","))
    frames = list(open_dataset("real275", data, args.split).frames())
    n_inst = sum(len(f.instances) for f in frames)
    consensus = {}
    for c in sorted({i.category for f in frames for i in f.instances}):
        m = load_consensus(priors, c)
        consensus[c] = (np.asarray(m.vertices, np.float64), np.asarray(m.faces))
    print(f"REAL275 {args.split}: {len(frames)} frames, {n_inst} instances, {frames[0].width}x{frames[0].height}, "
          f"maps {','.join(maps)}, backend {args.backend}")
    print(f"{'workers':>7} {'inst/s':>8} {'s':>7}")
    hashes = set()
    for n in counts:
        best = None
        for r in range(args.repeat):
            out = tmp / f"out-{n}-{r}"
            t0 = time.perf_counter()
            with export_workers(min(n, len(frames)), args.backend, priors, consensus) as w:
                export_givepose(frames, data, w, out, maps, progress=False)
            dt = time.perf_counter() - t0
            best = dt if best is None else min(best, dt)
            hashes.add(tree_hash(out))
        print(f"{n:>7} {n_inst / best:>8.1f} {best:>7.2f}")
    print(f"identical: {len(hashes) == 1}")
    shutil.rmtree(tmp)


if __name__ == "__main__":
    main()
