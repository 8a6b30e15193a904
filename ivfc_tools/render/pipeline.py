"""``ivfc render`` as a function: frames -> ordered items -> shards -> manifest.

Order and partition
-------------------
Items (one per annotated instance) are sorted by sample key; item i belongs to shard i // shard_size, so shard
contents never depend on skips, workers or partitions. ``num_shards K, shard_index I`` renders the shards j with
j % K == I. Workers (processes of workers.OrderedWorkers, see :func:`_start_workers`, each with one backend and
a mesh cache) render + encode whole frames (images decoded once per frame); the main process receives results
in item order and streams them into the shard, so the bytes are identical for any number of workers.

State on disk (OUT)
-------------------
``<dataset>-<split>-%06d.tar`` complete shards (written as ``.tmp``, then renamed); ``.ivfc-render/params.json``
the run-invariant parameters (a --resume with other parameters is refused); ``.ivfc-render/<shard>.json`` per
finished shard (samples, sha256, skipped items) written after the rename; ``manifest.json`` written last,
atomically, once every shard of the split is finished (a partition run that is not the last writes
``manifest.part-I-of-K.json`` instead).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import IvfcError
from .. import conventions as cv
from .backends import BACKENDS, make_backend
from ..datasets.base import Frame, Instance
from .maps import MapParams, render_instance
from ..shards.tars import TMP_SUFFIX, ShardError, ShardWriter, encode_sample, sha256_file
from ..procpool import WorkerError

STATE_DIR = ".ivfc-render"
STAGES = ("read", "mesh", "render", "encode", "write")
"""mesh: loading meshes into a worker's cache (once per mesh and worker); the rest per instance."""


class RenderError(IvfcError, RuntimeError):
    """A problem that stops the whole run; ``str(e)`` is one line naming the file or option."""


@dataclass
class RenderConfig:
    """Everything ``ivfc render`` takes besides the frames."""

    dataset: str
    split: str
    root: str
    priors: Path
    out: Path
    backend: str = "raycast"
    workers: int = 1
    params: MapParams = field(default_factory=MapParams)
    shard_size: int = 1000
    num_shards: int = 1
    shard_index: int = 0
    resume: bool = False
    progress: bool = True
    reader_skipped: list = field(default_factory=list)
    """(path, reason[, kind]) dropped by the dataset reader before rendering; reported in the manifest."""

    def invariant(self, n_items: int, priors_hash: str) -> dict:
        """The parameters that determine the output bytes (not workers, partition or resume)."""
        return {"dataset": self.dataset, "split": self.split, "root": str(self.root), "priors": str(self.priors),
                "priors_hash": priors_hash, "backend": self.backend, "shard_size": self.shard_size,
                "items": n_items, **self.params.as_dict()}


# --------------------------------------------------------------------------------------------- priors
def consensus_path(priors: Path, category: str) -> Path:
    return Path(priors) / category / "consensus.obj"


def load_consensus(priors: Path, category: str):
    """Consensus mesh (trimesh, NOCS frame) of a category; RenderError naming the file if missing/unusable."""
    from ..prior.store import PriorStoreError
    from ..prior.store import load_consensus as store_load

    try:
        mesh = store_load(priors, category)
    except (PriorStoreError, OSError, ValueError) as e:
        raise RenderError(str(e)) from None
    if len(mesh.faces) == 0 or not np.isfinite(mesh.vertices).all():
        raise RenderError(f"{consensus_path(priors, category)}: consensus mesh has no faces or non-finite vertices")
    return mesh


def _mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces)


def priors_hash(priors: Path, categories) -> str:
    """prior.store.manifest_hash (sha256 of PRIORS/manifest.json); for a priors folder without a manifest
    (hand-made), 'consensus-sha256:' + sha256 over the consensus meshes used."""
    from ..prior.store import PriorStoreError, manifest_hash

    try:
        return manifest_hash(priors)
    except PriorStoreError:
        h = hashlib.sha256()
        for c in sorted(categories):
            h.update(c.encode())
            h.update(consensus_path(priors, c).read_bytes())
        return "consensus-sha256:" + h.hexdigest()


# --------------------------------------------------------------------------------------------- frames
def read_frame_images(frame: Frame):
    """What rendering needs of a frame, decoded once: (colour (H, W, 3) uint8 RGB, mask ids (H, W) int32).

    Read with the dataset readers' own functions (datasets.io; DatasetError naming the file). Depth is not read.
    """
    from ..datasets.io import DatasetError, read_color, read_mask

    color = read_color(frame.color_path)
    ids = read_mask(frame.mask_path, getattr(frame, "mask_kind", "ids"))
    if ids.shape != color.shape[:2]:
        raise DatasetError(frame.mask_path, f"mask {ids.shape} and colour {color.shape[:2]} differ in size")
    return color, ids


# --------------------------------------------------------------------------------------------- worker
class _Clock:
    """Per-stage wall (perf_counter) and CPU (process_time, includes GL driver threads) seconds."""

    def __init__(self):
        self.wall = dict.fromkeys(STAGES, 0.0)
        self.cpu = dict.fromkeys(STAGES, 0.0)
        self._stage = None

    def start(self, stage: str) -> None:
        self._stage, self._w, self._c = stage, time.perf_counter(), time.process_time()

    def stop(self) -> None:
        self.wall[self._stage] += time.perf_counter() - self._w
        self.cpu[self._stage] += time.process_time() - self._c

    def move(self, src: str, dst: str, wall: float, cpu: float) -> None:
        """Book time measured inside stage ``src`` (running or not) to ``dst`` instead."""
        self.wall[src] -= wall
        self.wall[dst] += wall
        self.cpu[src] -= cpu
        self.cpu[dst] += cpu

    def totals(self) -> dict:
        return {"wall": dict(self.wall), "cpu": dict(self.cpu)}

    def add(self, other: dict) -> None:
        for k in STAGES:
            self.wall[k] += other["wall"][k]
            self.cpu[k] += other["cpu"][k]


class Worker:
    """One process's renderer: a backend sized (map, map), a mesh cache, and the per-frame render loop."""

    def __init__(self, backend: str, params: MapParams, priors: Path, consensus: dict | None = None,
                 threads: int = 1):
        """consensus: category -> (vertices (n, 3) float64, faces (m, 3)) already loaded by the caller (else
        each worker reads PRIORS/<category>/consensus.obj itself); threads: the backend's (0 = all cores, for
        a single in-process worker)."""
        self.params = params
        self.priors = Path(priors)
        self.consensus = consensus or {}
        self.backend = make_backend(backend, params.map_size, params.map_size, threads)
        self.bad: dict[str, str] = {}
        self.mesh_time = [0.0, 0.0]  # wall, CPU seconds spent loading meshes (moved to the "mesh" stage)

    def _mesh(self, key: str, load) -> str | None:
        """Cache key if the mesh is (now) cached; None if it cannot be loaded (reason in self.bad)."""
        if self.backend.has(key):
            return key
        if key in self.bad:
            return None
        w, c = time.perf_counter(), time.process_time()
        try:
            self.backend.add_mesh(key, load())
        except (ValueError, OSError, RenderError) as e:
            self.bad[key] = str(e)
            return None
        finally:
            self.mesh_time[0] += time.perf_counter() - w
            self.mesh_time[1] += time.process_time() - c
        return key

    def model_key(self, inst: Instance) -> tuple[str | None, str | None]:
        """(cache key, skip reason) of an instance model; (None, None) when it has no model (Wild6D)."""
        if inst.model_path is None or inst.model_kind == "none":
            return None, None
        from ..meshio import load_nocs_mesh

        shift = None if inst.mug_shift is None else np.asarray(inst.mug_shift, np.float64).reshape(3)
        key = f"model:{inst.model_kind}:{inst.model_path}"
        if shift is not None:
            key += f":mug{shift.tolist()}x{float(inst.mug_scale)!r}"

        def load():
            m = load_nocs_mesh(inst.model_path, inst.model_kind)
            if shift is not None:  # mug_meta: new model = scale * (old + shift), as the reader's pose expects
                m.vertices = float(inst.mug_scale) * (m.vertices + shift)
            return m

        got = self._mesh(key, load)
        return got, (None if got else self.bad[key])

    def consensus_key(self, category: str) -> tuple[str | None, str | None]:
        key = f"consensus:{category}"

        def load():
            if category not in self.consensus:
                return load_consensus(self.priors, category)
            import trimesh

            return trimesh.Trimesh(*self.consensus[category], process=False)

        got = self._mesh(key, load)
        return got, (None if got else self.bad[key])

    def process(self, frame: Frame, items: list[tuple[int, Instance]]):
        """Render the given (item id, instance) of one frame -> ([(item, key, members | None, reason | None)],
        timings {stage: seconds})."""
        from ..datasets.io import DatasetError

        tm = _Clock()
        tm.start("read")
        out = []
        try:
            color, ids = read_frame_images(frame)
        except (DatasetError, OSError, ValueError) as e:
            tm.stop()
            skips = [(i, cv.sample_key(frame.frame, inst.index), None, f"corrupt frame: {e}") for i, inst in items]
            return skips, tm.totals()
        tm.stop()
        for i, inst in items:
            key = cv.sample_key(frame.frame, inst.index)
            tm.start("render")
            before = list(self.mesh_time)
            mkey, reason = self.model_key(inst)
            ckey, creason = self.consensus_key(inst.category)
            tm.move("render", "mesh", self.mesh_time[0] - before[0], self.mesh_time[1] - before[1])
            reason = reason or creason
            if reason is None:
                try:
                    sample = render_instance(self.backend, frame, inst, color, ids, self.params, mkey, ckey)
                except ValueError as e:  # e.g. an empty bbox
                    reason = f"{frame.frame} #{inst.index}: {e}"
            tm.stop()
            if reason is not None:
                out.append((i, key, None, reason))
                continue
            tm.start("encode")
            out.append((i, key, encode_sample(sample, self.params.half), None))
            tm.stop()
        return out, tm.totals()

    def close(self) -> None:
        self.backend.close()


_WORKER: Worker | None = None


_WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
               "LP_NUM_THREADS": "1"}  # llvmpipe: one render thread per worker, no oversubscription


def _init_worker(backend: str, params: MapParams, priors: str, consensus: dict) -> None:
    global _WORKER
    from .crop import single_threaded

    for k, v in _WORKER_ENV.items():
        os.environ.setdefault(k, v)
    single_threaded()
    _WORKER = Worker(backend, params, Path(priors), consensus)


def _run_task(task):
    frame, items = task
    return _WORKER.process(frame, items)


_FORKSERVER_PRELOAD = ["ivfc_tools.render.pipeline", "ivfc_tools.render.raycast", "ivfc_tools.meshio", "open3d",
                       "cv2", "pyspng", "zlib_ng.zlib_ng"]
"""What the raycast workers' fork server imports once (~1.8 s), so that each worker forks from it ready."""


class _WorkerEnv:
    """One thread per worker for BLAS/OpenMP/llvmpipe: set in the environment the worker processes (or their
    fork server) start with (numpy reads it at import, before an initializer could), restored afterwards."""

    def __enter__(self):
        self.saved = {k: os.environ.get(k) for k in _WORKER_ENV}
        for k, v in _WORKER_ENV.items():
            os.environ.setdefault(k, v)

    def __exit__(self, *exc):
        for k, v in self.saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def prestart(backend: str, workers: int) -> None:
    """Start the raycast workers' fork server now, so that its imports overlap what this process does
    meanwhile (reading the dataset, planning, loading the priors); a no-op for GL backends and single-process
    runs."""
    if backend != "raycast" or workers < 2:
        return
    import multiprocessing as mp
    from multiprocessing import forkserver

    with _WorkerEnv():
        mp.get_context("forkserver").set_forkserver_preload(_FORKSERVER_PRELOAD)
        forkserver.ensure_running()


def _start_workers(cfg: RenderConfig, n: int, consensus: dict):
    """n worker processes (workers.OrderedWorkers), each with the consensus meshes loaded here.

    raycast: forked from a fork server (a clean process that imported open3d & co once, :func:`prestart`):
    ready at once, and safe whatever threads this process has started (forking this process itself deadlocks
    once OpenCV or open3d ran thread pools in it). GL backends: fresh spawned interpreters (a GL driver must
    never be forked, and each chooses its GL platform before importing OpenGL)."""
    from ..procpool import OrderedWorkers

    args = (cfg.backend, cfg.params, str(cfg.priors), consensus)
    with _WorkerEnv():
        if cfg.backend == "raycast":
            prestart(cfg.backend, cfg.workers)
            return OrderedWorkers(n, "forkserver", _init_worker, args, _run_task)
        return OrderedWorkers(n, "spawn", _init_worker, args, _run_task)


# --------------------------------------------------------------------------------------------- planning
def plan_items(frames) -> list[tuple[Frame, Instance]]:
    """All (frame, instance) of a split sorted by sample key; RenderError on duplicate keys."""
    items = [(f, inst) for f in frames for inst in f.instances]
    items.sort(key=lambda fi: cv.sample_key(fi[0].frame, fi[1].index))
    keys = [cv.sample_key(f.frame, i.index) for f, i in items]
    for a, b in zip(keys, keys[1:]):
        if a == b:
            raise RenderError(f"duplicate sample key {a!r} (two frames or labels map to the same key)")
    return items


def tasks_for(items: list[tuple[Frame, Instance]], ids: list[int]) -> list[tuple[Frame, list[tuple[int, Instance]]]]:
    """Consecutive item ids of the same frame -> one task (frame decoded once)."""
    tasks: list = []
    for i in ids:
        f, inst = items[i]
        if tasks and tasks[-1][0] is f:
            tasks[-1][1].append((i, inst))
        else:
            tasks.append((f, [(i, inst)]))
    return tasks


def shard_name(cfg: RenderConfig, j: int) -> str:
    return cv.SHARD_PATTERN.format(dataset=cfg.dataset, split=cfg.split, index=j)


def _write_json_atomic(path: Path, obj) -> None:
    tmp = path.with_name(path.name + TMP_SUFFIX)
    try:
        tmp.write_text(json.dumps(obj, indent=1, sort_keys=True) + "\n")
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise RenderError(f"{path}: cannot write ({e.strerror or e})") from None


def _versions() -> dict:
    import importlib.metadata as md

    out = {}
    for p in ("ivfc", "numpy", "OpenEXR", "pyrender", "pyrender2", "PyOpenGL", "open3d", "open3d-cpu", "trimesh",
              "Pillow", "webdataset"):
        try:
            out[p] = md.version(p)
        except md.PackageNotFoundError:
            pass
    from ..shards.deflate import implementation

    out["deflate"] = implementation()  # the compressed bytes (shard sha256) depend on it
    return out


def _finished(out: Path, name: str) -> dict | None:
    """The state of a finished shard (tar present, sha256 matches its state file), else None."""
    st, tar = out / STATE_DIR / f"{name}.json", out / name
    if not (st.is_file() and tar.is_file()):
        return None
    try:
        state = json.loads(st.read_text())
    except ValueError:
        return None
    return state if state.get("sha256") == sha256_file(tar) else None


# --------------------------------------------------------------------------------------------- run
@dataclass
class RenderResult:
    manifest_path: Path | None
    shards_rendered: list[str]
    shards_kept: list[str]
    samples: int
    skipped: list[dict]
    seconds: float
    timings: dict
    """stage -> wall seconds (read/render/encode summed over workers; write in the main process)"""
    cpu: dict
    """stage -> CPU seconds (process_time of the process doing it, GL driver threads included)"""
    startup: float = 0.0
    """seconds from the call to the first rendered frame (planning, priors, worker start-up)"""
    steady: float = 0.0
    """instances/s from the first rendered frame to the last (start-up and the final shard's close excluded)"""

    @property
    def rate(self) -> float:
        return self.samples / self.seconds if self.seconds > 0 else 0.0


def run_render(frames, cfg: RenderConfig) -> RenderResult:
    """Render a split (see module doc). RenderError for anything that stops the run (nothing complete lost)."""
    t_call = time.perf_counter()
    if cfg.backend not in BACKENDS:
        raise RenderError(f"--backend {cfg.backend!r}: expected one of {', '.join(BACKENDS)}")
    prestart(cfg.backend, cfg.workers)
    if cfg.shard_size < 1 or cfg.workers < 1 or cfg.num_shards < 1 or not 0 <= cfg.shard_index < cfg.num_shards:
        raise RenderError("need --shard-size >= 1, --workers >= 1, 0 <= --shard-index < --num-shards")
    items = plan_items(frames)
    cats = sorted({inst.category for _, inst in items})
    # loaded once here, handed to every worker; fails early and clearly (nothing renders without a prior)
    consensus = {c: _mesh_arrays(load_consensus(cfg.priors, c)) for c in cats}
    phash = priors_hash(cfg.priors, cats)
    out = Path(cfg.out)
    (out / STATE_DIR).mkdir(parents=True, exist_ok=True)
    inv = cfg.invariant(len(items), phash)
    pfile = out / STATE_DIR / "params.json"
    if pfile.is_file():
        old = json.loads(pfile.read_text())
        if old != inv:
            diff = sorted(k for k in set(old) | set(inv) if old.get(k) != inv.get(k))
            raise RenderError(f"{out}: holds a render with other parameters ({', '.join(diff)}); use another --out")
        existing = sorted(p.name for p in out.glob(f"{cfg.dataset}-{cfg.split}-*.tar"))
        if existing and not cfg.resume and cfg.num_shards == 1:
            raise RenderError(f"{out}: already has {len(existing)} shards; pass --resume to finish it "
                              "or use another --out")
    else:
        _write_json_atomic(pfile, inv)

    n_shards = math.ceil(len(items) / cfg.shard_size)
    mine = [j for j in range(n_shards) if j % cfg.num_shards == cfg.shard_index]
    todo, kept = [], []
    known: dict[int, dict] = {}  # shard -> its verified state (kept ones now, rendered ones as they finish)
    for j in mine:
        st = _finished(out, shard_name(cfg, j)) if cfg.resume else None
        if st is not None:
            known[j] = st
        (kept if st is not None else todo).append(j)
    ids = [i for j in todo for i in range(j * cfg.shard_size, min((j + 1) * cfg.shard_size, len(items)))]
    tasks = tasks_for(items, ids)

    clock = _Clock()
    rendered, skipped_now, n_samples = [], [], 0
    t_start = time.perf_counter()
    pool = None
    closer, closing = ThreadPoolExecutor(max_workers=1), []
    try:
        if cfg.workers > 1 and len(tasks) > 1:
            pool = _start_workers(cfg, min(cfg.workers, len(tasks)), consensus)
            results = pool.imap(tasks)
            worker = None
        else:
            worker = Worker(cfg.backend, cfg.params, cfg.priors, consensus, threads=0) if tasks else None
            results = (worker.process(f, its) for f, its in tasks)
        from tqdm import tqdm

        bar = tqdm(total=len(ids), unit="inst", desc=f"render {cfg.dataset}/{cfg.split}",
                   disable=not cfg.progress, dynamic_ncols=True)
        writer, cur, state = None, None, None
        t_first = t_last = None
        n_first = 0
        for res, tm in results:
            t_last = time.perf_counter()
            if t_first is None:
                t_first, n_first = t_last, len(res)
            clock.add(tm)
            for i, key, members, reason in res:
                j = i // cfg.shard_size
                if j != cur:
                    if writer is not None:  # finished: fsync + rename + state file in the background
                        closing.append(closer.submit(_close_shard, out, writer, state))
                    cur = j
                    name = shard_name(cfg, j)
                    writer = ShardWriter(out / name)
                    last = min((j + 1) * cfg.shard_size, len(items))
                    state = {"name": name, "shard": j, "items": [j * cfg.shard_size, last], "samples": 0,
                             "skipped": []}
                clock.start("write")
                if members is None:
                    f, inst = items[i]
                    state["skipped"].append({"key": key, "frame": f.frame, "index": int(inst.index),
                                             "reason": reason})
                else:
                    writer.add(key, members)
                    state["samples"] += 1
                    n_samples += 1
                clock.stop()
                bar.update(1)
        if writer is not None:
            closing.append(closer.submit(_close_shard, out, writer, state))
        rendered = [c.result() for c in closing]
    except (ShardError, WorkerError) as e:
        raise RenderError(str(e)) from None
    finally:
        if "bar" in locals():
            bar.close()  # before any error message: the message is the last line
        if pool is not None:
            pool.terminate()
        closer.shutdown(wait=True)  # shards already complete are finished even when the run stops
        if "writer" in locals() and writer is not None and not writer.closed:
            writer.abort()
        if "worker" in locals() and worker is not None:
            worker.close()
    seconds = time.perf_counter() - t_start
    for r in rendered:
        skipped_now += r["skipped"]
    known.update((r["shard"], r) for r in rendered)
    manifest_path = _write_manifest(out, cfg, inv, n_shards, mine, known)
    startup = (t_first or time.perf_counter()) - t_call
    steady = (len(ids) - n_first) / (t_last - t_first) if t_first is not None and t_last > t_first else 0.0
    return RenderResult(manifest_path, [r["name"] for r in rendered], [shard_name(cfg, j) for j in kept],
                        n_samples, skipped_now, seconds, clock.wall, clock.cpu, startup, steady)


def _close_shard(out: Path, writer: ShardWriter, state: dict) -> dict:
    """Finish a complete shard (fsync, rename) and write its state file; runs in the closer thread while the
    main thread goes on with the next shard (fsync of a 240 MB shard takes ~0.4 s)."""
    state["sha256"] = writer.close()
    _write_json_atomic(out / STATE_DIR / f"{state['name']}.json", state)
    return state


def _write_manifest(out: Path, cfg: RenderConfig, inv: dict, n_shards: int, mine: list[int],
                    known: dict[int, dict]) -> Path:
    """known: the states of the shards this run verified or wrote (others, e.g. of other partitions, are
    read and their sha256 checked here)."""
    states = [known[j] if j in known else _finished(out, shard_name(cfg, j)) for j in range(n_shards)]
    complete = all(s is not None for s in states)
    sel = range(n_shards) if complete else mine
    shards = [{"name": states[j]["name"], "samples": states[j]["samples"], "sha256": states[j]["sha256"],
               "items": states[j]["items"]} for j in sel if states[j] is not None]
    skipped = [sk for j in sel if states[j] is not None for sk in states[j]["skipped"]]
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
        "totals": {"instances": inv["items"], "shards": n_shards, "samples": sum(s["samples"] for s in shards),
                   "skipped": len(skipped)},
        "skipped": skipped,
        "reader_skipped": [{"path": str(sk[0]), "reason": str(sk[1]), "kind": getattr(sk, "kind", "error")}
                           for sk in cfg.reader_skipped],
        "complete": complete,
    }
    if complete:
        path = out / "manifest.json"
    else:
        manifest["partition"] = {"num_shards": cfg.num_shards, "shard_index": cfg.shard_index}
        path = out / f"manifest.part-{cfg.shard_index}-of-{cfg.num_shards}.json"
    _write_json_atomic(path, manifest)
    return path
