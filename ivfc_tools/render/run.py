"""``ivfc render`` as a function: frames -> ordered items (plan.py) -> worker results (worker.py) -> shards
(shards.splitting) -> manifest.

Workers (each with one backend and a mesh cache) render + encode whole frames; the main process receives the
results in item order and streams them into the shards, so the bytes are identical for any number of workers.

Files in OUT: ``<dataset>-<split>-%06d.tar`` complete shards (written under a temporary name, then renamed), the
resume state under ``.ivfc-render/`` (plan.py), and ``manifest.json`` written last, atomically, once every shard
of the split is finished (a partition run that is not the last writes ``manifest.part-I-of-K.json`` instead),
and ``.lock`` while a run holds OUT (outlock). The manifest's ``failed`` says why a run fails for its skips
(render.skips), else null.
"""
from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import conventions as cv
from ..fsutil import package_versions
from ..outlock import LockError, hold
from ..prior.store import PriorStoreError, load_consensus, priors_hash
from ..prior.verify import verify_consensus
from ..procpool import WorkerError
from ..shards.splitting import SplittingWriter
from ..shards import ShardError
from .config import RenderConfig, RenderError
from .skips import verdict
from .plan import (ShardPlan, check_params, finished, new_state, plan_items, plan_shards, save_json, save_state,
                   shard_items, shard_name, tasks_for)
from .timing import NO_CLOCK
from .worker import Worker, prestart, start_workers

VERSIONED = ("ivfc", "numpy", "OpenEXR", "pyrender", "PyOpenGL", "open3d", "trimesh", "Pillow", "webdataset")
"""Packages whose versions the manifest records (with the deflate implementation)."""


@dataclass
class RenderResult:
    manifest_path: Path | None
    shards_rendered: list[str]
    shards_kept: list[str]
    samples: int
    skipped: list[dict]
    seconds: float
    """wall seconds from the start of rendering (after planning and loading the priors) to the last shard's close"""
    manifest: dict | None = None
    """what was written to ``manifest_path``; its ``failed`` says why the run fails (skips.verdict), else None"""

    @property
    def rate(self) -> float:
        return self.samples / self.seconds if self.seconds > 0 else 0.0


def run_render(frames, cfg: RenderConfig, clock=NO_CLOCK) -> RenderResult:
    """Render a split (see module doc). RenderError for anything that stops the run (nothing complete lost).

    clock: a timing.StageClock to book the stages on (bench/render_bench.py); by default nothing is timed.
    OUT is locked for the run (outlock: a partition shares it with the other partitions)."""
    clock.begin()
    cfg.check()
    try:
        with hold(cfg.out, shared=cfg.num_shards > 1):
            return _run_render(frames, cfg, clock)
    except LockError as e:
        raise RenderError(str(e)) from None
    except MemoryError:  # e.g. a huge --map-size: the buffers do not fit
        raise RenderError(f"{cfg.out}: out of memory with --map-size {cfg.params.map_size} --rgb-size "
                          f"{cfg.params.rgb_size} (nothing complete lost)") from None


def _run_render(frames, cfg: RenderConfig, clock) -> RenderResult:
    prestart(cfg.backend, cfg.workers)
    items = plan_items(frames)
    consensus, phash = _load_priors(cfg.priors, sorted({inst.category for _, inst in items}))
    out = Path(cfg.out)
    inv = cfg.invariant(len(items), phash)
    check_params(out, cfg, inv)
    plan = plan_shards(out, cfg, len(items))
    t_start = time.perf_counter()
    try:
        rendered, n_samples = _render_shards(out, cfg, items, plan, consensus, clock)
    except (ShardError, WorkerError) as e:
        raise RenderError(str(e)) from None
    seconds = time.perf_counter() - t_start
    known = {**plan.kept, **{s["shard"]: s for s in rendered}}
    manifest_path, manifest = _write_manifest(out, cfg, inv, plan, known)
    return RenderResult(manifest_path, [s["name"] for s in rendered], [shard_name(cfg, j) for j in plan.kept],
                        n_samples, [sk for s in rendered for sk in s["skipped"]], seconds, manifest)


def _load_priors(priors: Path, categories: list[str]) -> tuple[dict, str]:
    """(category -> consensus (vertices (n, 3) float64, faces (m, 3)), priors hash), loaded once here and handed
    to every worker; fails early and clearly (nothing renders without a prior)."""
    try:
        meshes = {c: load_consensus(priors, c) for c in categories}
        verify_consensus(priors, categories)
        phash = priors_hash(priors, categories)
    except (PriorStoreError, OSError, ValueError) as e:
        raise RenderError(str(e)) from None
    return {c: (np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces)) for c, m in meshes.items()}, phash


def _render_shards(out: Path, cfg: RenderConfig, items: list, plan: ShardPlan, consensus: dict,
                   clock) -> tuple[list[dict], int]:
    """Render the items of ``plan.todo`` into their shards -> (states of the shards written, samples written)."""
    ids = [i for j in plan.todo for i in shard_items(cfg, j, len(items))]
    tasks = tasks_for(items, ids)
    states: dict[int, dict] = {}
    n_samples = 0
    with contextlib.ExitStack() as stack:  # closed in reverse: progress bar, open shard, workers
        results = _results(stack, cfg, tasks, consensus, clock)
        shards = stack.enter_context(SplittingWriter(lambda j: out / shard_name(cfg, j),
                                                     post=lambda j, sha: save_state(out, {**states[j], "sha256": sha})))
        bar = stack.enter_context(_progress(cfg, len(ids)))
        for res in results:
            clock.frame_done(len(res))
            for i, key, members, reason in res:
                j = i // cfg.shard_size
                if j not in states:
                    states[j] = new_state(cfg, j, len(items))
                    shards.next(j)
                clock.start("write")
                if members is None:
                    f, inst = items[i]
                    states[j]["skipped"].append({"key": key, "frame": f.frame, "index": int(inst.index),
                                                 "reason": reason})
                else:
                    shards.add(key, members)
                    states[j]["samples"] += 1
                    n_samples += 1
                clock.stop()
                bar.update(1)
        return shards.close(), n_samples


def _results(stack: contextlib.ExitStack, cfg: RenderConfig, tasks: list, consensus: dict, clock):
    """Iterator of the tasks' per-frame results in task order, from worker processes (``cfg.workers`` > 1) or this
    process; the workers are stopped when ``stack`` closes."""
    if cfg.workers > 1 and len(tasks) > 1:
        pool = start_workers(min(cfg.workers, len(tasks)), cfg.backend, cfg.params, cfg.priors, consensus,
                             timed=clock.enabled)
        stack.callback(pool.terminate)
        return _booked(pool.imap(tasks), clock)
    if not tasks:
        return iter(())
    worker = Worker(cfg.backend, cfg.params, cfg.priors, consensus, threads=0)
    stack.callback(worker.close)
    return (worker.process(f, its, clock) for f, its in tasks)


def _booked(results, clock):
    """Worker results (frame results, stage totals | None) -> frame results, the totals added to ``clock``."""
    for res, totals in results:
        clock.add(totals)
        yield res


def _progress(cfg: RenderConfig, total: int):
    from tqdm import tqdm

    return tqdm(total=total, unit="inst", desc=f"render {cfg.dataset}/{cfg.split}", disable=not cfg.progress,
                dynamic_ncols=True)


def _versions() -> dict:
    from ..shards.deflate import implementation

    return {**package_versions(VERSIONED), "deflate": implementation()}  # the shard bytes depend on deflate


def _write_manifest(out: Path, cfg: RenderConfig, inv: dict, plan: ShardPlan,
                    known: dict[int, dict]) -> tuple[Path, dict]:
    """known: the states of the shards this run verified or wrote (others, e.g. of other partitions, are
    read and their sha256 checked here)."""
    states = [known[j] if j in known else finished(out, shard_name(cfg, j)) for j in range(plan.n_shards)]
    complete = all(s is not None for s in states)
    sel = [states[j] for j in (range(plan.n_shards) if complete else plan.mine) if states[j] is not None]
    shards = [{k: s[k] for k in ("name", "samples", "sha256", "items")} for s in sel]
    skipped = [sk for s in sel for sk in s["skipped"]]
    reader_skipped = [{"path": str(sk[0]), "reason": str(sk[1]), "kind": getattr(sk, "kind", "error")}
                      for sk in cfg.reader_skipped]
    planned = sum(s["items"][1] - s["items"][0] for s in sel)
    failed = (verdict(planned, sum(s["samples"] for s in sel), skipped, reader_skipped, cfg.max_skip_fraction)
              if sel or complete else None)  # (a partition without shards renders nothing, rightly)
    manifest = {
        "format": "ivfc-render/1",
        "dataset": cfg.dataset, "split": cfg.split, "root": str(cfg.root),
        "priors": str(cfg.priors), "priors_hash": inv["priors_hash"], "backend": cfg.backend,
        "parameters": {k: inv[k] for k in ("map_size", "rgb_size", "pad", "ball_radius", "half", "shard_size")},
        "channels": {"coords": {m: list(c) for m, c in cv.COORD_CHANNELS.items()}, "masks": list(cv.MASK_CHANNELS),
                     "depth": cv.DEPTH_CHANNEL, "exr_meta_attribute": cv.EXR_META_ATTR},
        "members": [cv.MEMBER_JSON, cv.MEMBER_MAPS, cv.MEMBER_RGB],
        "versions": _versions(),
        "shards": shards,
        "totals": {"instances": inv["items"], "shards": plan.n_shards, "samples": sum(s["samples"] for s in shards),
                   "skipped": len(skipped)},
        "skipped": skipped,
        "reader_skipped": reader_skipped,
        "max_skip_fraction": cfg.max_skip_fraction,
        "failed": failed,
        "complete": complete,
    }
    if complete:
        path = out / "manifest.json"
    else:
        manifest["partition"] = {"num_shards": cfg.num_shards, "shard_index": cfg.shard_index}
        path = out / f"manifest.part-{cfg.shard_index}-of-{cfg.num_shards}.json"
    save_json(path, manifest)
    return path, manifest
