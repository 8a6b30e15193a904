"""GIVEPose training loop: presets, RAdam + Lookahead ("Ranger"), flat-then-cosine schedule, checkpoints, resume.

A run directory ``RUN`` holds
* ``config.json``   : the training options, the model config and the category mean sizes (written once);
* ``checkpoint.pt`` : model, optimizer (with Lookahead's slow weights), scheduler, iteration / epoch / batch in
  epoch, RNG states, config; rewritten atomically (temp name + rename) every ``ckpt_every`` iterations and at the end;
* ``log.jsonl``     : one JSON line per logged step: iter, epoch, lr, seconds, and the mean of every loss term
  over the iterations since the previous line.
``resume=True`` continues from ``checkpoint.pt`` exactly (same data stream, same RNG states) provided the batch
size and worker count are unchanged (the shard split across workers depends on the worker count).
"""
from __future__ import annotations

import json
import math
import pickle
import random
import re
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from ..errors import IvfcError, one_line
from ..fsutil import atomic_path, write_text
from ..safeload import UnsafePickleError
from .data import ShardDataset, category_mean_sizes, collate, list_shards
from .losses import compute_losses
from .model import GIVEPose, ModelConfig

CHECKPOINT = "checkpoint.pt"
CONFIG = "config.json"
LOG = "log.jsonl"

PRESETS: dict[str, dict] = {
    # the paper's setting (REFERENCE §4): 300 epochs of 16k images, batch 48, Ranger lr 1e-3 wd 0.01
    "paper": dict(model="paper", batch_size=48, lr=1e-3, weight_decay=0.01, epochs=300, iters=None,
                  epoch_samples=16000, warmup=100, anneal_from=0.72, clip=5.0, workers=8, threads=None, cache=False,
                  dzi=(0.25, 0.25)),
    # ~4 minutes on 2 CPU cores (tiny ResNet, 96 px input, 24 px maps): data in the main process + one torch thread
    # (robust when other jobs load the machine), decoded samples cached in memory; a short run needs a large lr and
    # a weak DZI (the paper's +-0.25 crop jitter teaches translation too slowly for ~12 epochs)
    "cpu-small": dict(model="cpu-small", batch_size=16, lr=5e-3, weight_decay=0.01, epochs=None, iters=900,
                      epoch_samples=None, warmup=50, anneal_from=0.6, clip=5.0, workers=0, threads=1, cache=True,
                      dzi=(0.05, 0.05)),
}


class TrainError(IvfcError, ValueError):
    """Unusable training options or run directory; the message is one line."""


@dataclass
class TrainConfig:
    """Everything a run depends on. None fields take the preset's value (see PRESETS)."""
    shards: list
    out: str
    preset: str = "cpu-small"
    variant: str = "givepose"
    oracle: str | None = None
    epochs: int | None = None
    iters: int | None = None
    batch_size: int | None = None
    lr: float | None = None
    weight_decay: float | None = None
    workers: int | None = None
    seed: int = 0
    pretrained: str | None = None
    epoch_samples: int | None = None
    warmup: int | None = None
    anneal_from: float | None = None
    clip: float | None = None
    threads: int | None = None            # torch intra-op threads (None in the preset: leave torch's default)
    cache: bool | None = None             # keep decoded training samples in memory (ShardDataset cache)
    dzi: tuple | None = None              # train-time DZI (scale range, shift range); GIVEPose (0.25, 0.25)
    log_every: int = 10
    ckpt_every: int = 200
    device: str | None = None
    model_overrides: dict = field(default_factory=dict)

    def resolved(self) -> "TrainConfig":
        if self.preset not in PRESETS:
            raise TrainError(f"unknown preset {self.preset!r}; choose from {sorted(PRESETS)}")
        p = PRESETS[self.preset]
        d = asdict(self)
        for k in ("batch_size", "lr", "weight_decay", "workers", "epoch_samples", "warmup", "anneal_from", "clip",
                  "threads", "cache", "dzi"):
            if d[k] is None:
                d[k] = p[k]
        if d["epochs"] is None and d["iters"] is None:
            d["epochs"], d["iters"] = p["epochs"], p["iters"]
        d["shards"] = list_shards(self.shards)
        return TrainConfig(**d)

    def model_config(self) -> ModelConfig:
        return ModelConfig.preset(PRESETS[self.preset]["model"], variant=self.variant, oracle=self.oracle,
                                  **self.model_overrides)


# ------------------------------------------------------------------------------------------- optimizer
class Lookahead:
    """Lookahead (Zhang et al. 2019) around an optimizer: every k steps, slow += alpha (fast - slow), fast = slow."""

    def __init__(self, base: torch.optim.Optimizer, k: int = 6, alpha: float = 0.5):
        self.base, self.k, self.alpha, self.steps = base, int(k), float(alpha), 0
        self.slow = [[p.detach().clone() for p in g["params"]] for g in base.param_groups]

    @property
    def param_groups(self):
        return self.base.param_groups

    def zero_grad(self, set_to_none: bool = True) -> None:
        self.base.zero_grad(set_to_none=set_to_none)

    @torch.no_grad()
    def step(self) -> None:
        self.base.step()
        self.steps += 1
        if self.steps % self.k == 0:
            for g, slow in zip(self.base.param_groups, self.slow):
                for p, q in zip(g["params"], slow):
                    q.add_(p - q, alpha=self.alpha)
                    p.copy_(q)

    def state_dict(self) -> dict:
        return {"base": self.base.state_dict(), "steps": self.steps, "slow": self.slow, "k": self.k,
                "alpha": self.alpha}

    def load_state_dict(self, sd: dict) -> None:
        self.base.load_state_dict(sd["base"])
        self.steps, self.k, self.alpha = sd["steps"], sd["k"], sd["alpha"]
        with torch.no_grad():
            for slow, saved in zip(self.slow, sd["slow"]):
                for q, s in zip(slow, saved):
                    q.copy_(s)


class FlatCosine:
    """LR factor at iteration i: linear warm-up from 0.001 over ``warmup`` its, flat, cosine to 0 from
    ``anneal_from`` x total (GDR-Net's 'flat_and_anneal')."""

    def __init__(self, total: int, warmup: int, anneal_from: float):
        self.total, self.warmup, self.anneal_from = int(total), int(warmup), float(anneal_from)

    def __call__(self, i: int) -> float:
        f = 1.0
        if i < self.warmup:
            a = i / self.warmup
            f = 0.001 * (1 - a) + a
        start = self.anneal_from * self.total
        if i >= start and self.total > start:
            f *= 0.5 * (1 + math.cos(math.pi * (i - start) / (self.total - start)))
        return f


def build_optimizer(model: torch.nn.Module, cfg: TrainConfig, total: int):
    """(Lookahead(RAdam, decoupled weight decay), LambdaLR(FlatCosine)) for the model's trainable parameters."""
    params = [p for p in model.parameters() if p.requires_grad]
    base = torch.optim.RAdam(params, lr=cfg.lr, weight_decay=cfg.weight_decay, decoupled_weight_decay=True)
    sched = torch.optim.lr_scheduler.LambdaLR(base, FlatCosine(total, cfg.warmup, cfg.anneal_from))
    return Lookahead(base), sched


# ------------------------------------------------------------------------------------------- helpers
def build_model(mcfg: ModelConfig, seed: int, pretrained: str | None = None) -> GIVEPose:
    """The network at initialization: seeded, optionally with a local pretrained backbone state dict."""
    torch.manual_seed(seed)
    model = GIVEPose(mcfg)
    if pretrained and mcfg.oracle is None:
        from .backbones import load_pretrained
        try:
            load_pretrained(model, pretrained)
        except Exception as e:  # missing, garbage, refused by weights_only, shapes that disagree
            raise TrainError(f"{pretrained}: cannot load pretrained weights ({type(e).__name__}: "
                             f"{_weights_only_reason(e) if isinstance(e, pickle.UnpicklingError) else one_line(e)})"
                             ) from None
    return model


def to_device(batch: dict, device) -> dict:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


def pick_device(name: str | None) -> torch.device:
    return torch.device(name or ("cuda" if torch.cuda.is_available() else "cpu"))


def _rng_state() -> dict:
    """The global RNG states as tensors, ints, floats, strs, lists and dicts (what ``weights_only`` loads)."""
    name, keys, pos, has_gauss, gauss = np.random.get_state()
    version, words, py_gauss = random.getstate()
    st = {"torch": torch.get_rng_state(),
          "numpy": {"name": name, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                    "has_gauss": int(has_gauss), "gauss": float(gauss)},
          "python": {"version": version, "words": list(words), "gauss": py_gauss}}
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def _set_rng_state(st: dict) -> None:
    torch.set_rng_state(st["torch"])
    n = st["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    p = st["python"]
    random.setstate((p["version"], tuple(p["words"]), p["gauss"]))
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


def save_atomic(obj, path: Path) -> None:
    """``torch.save`` through a unique temporary file (removed on failure: a full disk leaves no ``.tmp``);
    TrainError naming ``path`` if it cannot be written."""
    try:
        with atomic_path(path) as tmp:
            torch.save(obj, tmp)
    except OSError as e:
        raise TrainError(f"{path}: cannot write ({e.strerror or one_line(e)})") from None
    except RuntimeError as e:  # torch's zip writer reports a full disk as RuntimeError
        raise TrainError(f"{path}: cannot write ({one_line(e)})") from None


def _trim_log(path: Path, last_iter: int) -> None:
    """Drop log lines past the checkpoint (written after it by a run that then died)."""
    if not path.exists():
        return
    keep = []
    for ln in path.read_text().splitlines():
        try:
            if ln.strip() and json.loads(ln)["iter"] <= last_iter:
                keep.append(ln)
        except (ValueError, KeyError, TypeError):  # a line cut by a kill is past the checkpoint: dropped
            pass
    _write(path, "".join(ln + "\n" for ln in keep))


def _write(path: Path, text: str) -> None:
    """fsutil.write_text; TrainError naming ``path`` if it cannot be written."""
    try:
        write_text(path, text)
    except OSError as e:
        raise TrainError(f"{path}: cannot write ({e.strerror or one_line(e)})") from None


def _batches(loader, run: Path):
    """The loader's batches; a data-loading worker that died (killed, out of memory) is a one-line TrainError."""
    it = iter(loader)
    while True:
        try:
            batch = next(it)
        except StopIteration:
            return
        except RuntimeError as e:
            if "DataLoader worker" not in str(e):
                raise
            raise TrainError(f"{run}: a data-loading worker died ({one_line(e)}); --resume continues from the "
                             "last checkpoint") from None
        yield batch


def _check_saved_config(path: Path, saved: dict) -> None:
    """On --resume: ``config.json`` must describe the checkpoint's model and data (its ``model`` and
    ``mean_sizes`` equal the checkpoint's); TrainError if it is unreadable or differs."""
    try:
        on_disk = json.loads(path.read_text())
    except FileNotFoundError:
        raise TrainError(f"{path}: missing (the run's config); cannot resume") from None
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise TrainError(f"{path}: unreadable run config ({type(e).__name__}: {one_line(e)}); cannot resume") from None
    want = json.loads(json.dumps(saved))
    if not isinstance(on_disk, dict) or any(on_disk.get(k) != want.get(k) for k in ("model", "mean_sizes")):
        raise TrainError(f"{path}: differs from the config in {path.with_name(CHECKPOINT)} (edited or corrupt); "
                         "cannot resume")


def _unsafe_globals(path) -> list[str]:
    """Globals of a torch zip checkpoint outside what ``weights_only`` admits (read, never called); [] if unknown."""
    try:
        return list(torch.serialization.get_unsafe_globals_in_checkpoint(path))
    except Exception:  # not a zip checkpoint (a plain pickle): torch cannot list them, its error message names one
        return []


def _weights_only_reason(e: Exception) -> str:
    """The specific line of torch's multi-line weights_only error (its next-to-last), else the whole, on one line."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    why = lines[-2] if len(lines) > 2 and lines[0].startswith("Weights only load failed") else one_line(e)
    return f"refused by torch.load(weights_only=True): {why}"


def load_checkpoint(path) -> dict:
    """A run's checkpoint dict (CPU tensors), loaded with ``weights_only=True`` (tensors, numbers, strings and
    containers only, never code); UnsafePickleError / TrainError naming the file if refused or unreadable."""
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT
    try:
        with warnings.catch_warnings():  # torch warns (several lines) about pickle protocols it did not write
            warnings.simplefilter("ignore", UserWarning)
            ck = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:  # weights_only refused it: name the global
        refused = _unsafe_globals(path) or re.findall(r"GLOBAL ([\w.]+)", str(e))
        if refused:
            raise UnsafePickleError(path, refused[0]) from None
        raise TrainError(f"{path}: not a readable checkpoint ({_weights_only_reason(e)})") from None
    except Exception as e:  # missing, truncated, not a torch file
        raise TrainError(f"{path}: not a readable checkpoint ({type(e).__name__}: {one_line(e)})") from None
    if not isinstance(ck, dict) or not {"model", "config"} <= set(ck):
        raise TrainError(f"{path}: not an ivfc training checkpoint (no model/config entries)")
    return ck


# ------------------------------------------------------------------------------------------- training
def train(cfg: TrainConfig | None = None, progress: bool = True, resume: bool = False, stop_at: int | None = None,
          **options) -> Path:
    """Train GIVEPose (or an oracle pose head) on shards; returns the run directory.

    Pass a TrainConfig or its fields as keywords (``train(shards=..., out=..., preset='cpu-small', iters=200)``).
    ``resume=True`` continues ``out/checkpoint.pt``; without it an existing checkpoint in ``out`` is an error.
    ``stop_at`` ends this call after that iteration (checkpointed), as if interrupted; resume to go on.
    """
    cfg = (cfg or TrainConfig(**options)).resolved()
    mcfg = cfg.model_config()
    run = Path(cfg.out)
    ckpt_path = run / CHECKPOINT
    if ckpt_path.exists() and not resume:
        raise TrainError(f"{run}: already holds a checkpoint; pass --resume to continue it or choose another --out")
    try:
        run.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise TrainError(f"{run}: cannot create ({e.strerror or one_line(e)})") from None
    for tmp in run.glob(f".{CHECKPOINT}.*.tmp"):  # a checkpoint write cut by a kill (fsutil.atomic_path's name)
        tmp.unlink(missing_ok=True)
    device = pick_device(cfg.device)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    ckpt = None
    if resume and ckpt_path.exists():
        ckpt = load_checkpoint(ckpt_path)
        saved = ckpt["config"]
        _check_saved_config(run / CONFIG, saved)
        for k in ("batch_size", "workers", "seed", "preset", "variant", "oracle"):
            if saved["train"][k] != getattr(cfg, k):
                raise TrainError(f"{ckpt_path}: was trained with {k}={saved['train'][k]!r}, not {getattr(cfg, k)!r}")
        mean_sizes = {int(k): v for k, v in saved["mean_sizes"].items()}
    else:
        mean_sizes = category_mean_sizes(cfg.shards)

    ds = ShardDataset(cfg.shards, input_size=mcfg.input_size, train=True, seed=cfg.seed, mean_sizes=mean_sizes,
                      map_size=mcfg.map_size, cache=bool(cfg.cache), dzi=tuple(cfg.dzi))
    if cfg.cache:   # cached raw samples are tiny: shuffle the whole epoch (no shard-by-shard drift in a batch)
        ds.shuffle_buffer = len(ds)
    ipe = ds.batches_per_epoch(cfg.batch_size, cfg.workers)
    if cfg.epoch_samples:
        ipe = min(ipe, cfg.epoch_samples // cfg.batch_size)
    if ipe < 1:
        raise TrainError(f"{cfg.shards[0]}: {len(ds)} samples give no full batch of {cfg.batch_size} "
                         f"with {cfg.workers} workers; lower --batch-size")
    total = int(cfg.iters) if cfg.iters else int(cfg.epochs) * ipe

    model = build_model(mcfg, cfg.seed, cfg.pretrained).to(device)
    opt, sched = build_optimizer(model, cfg, total)
    config = {"train": asdict(cfg), "model": mcfg.to_dict(), "mean_sizes": {str(k): list(map(float, v))
              for k, v in mean_sizes.items()}, "iters_per_epoch": ipe, "total_iters": total,
              "samples": len(ds)}
    it = epoch = in_epoch = 0
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        it, epoch, in_epoch = ckpt["iteration"], ckpt["epoch"], ckpt["iter_in_epoch"]
        _set_rng_state(ckpt["rng"])
        _trim_log(run / LOG, it)
    else:
        (run / LOG).unlink(missing_ok=True)
        _write(run / CONFIG, json.dumps(config, indent=1) + "\n")

    def checkpoint():
        save_atomic({"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                     "iteration": it, "epoch": epoch, "iter_in_epoch": in_epoch, "rng": _rng_state(),
                     "config": config, "done": it >= total}, ckpt_path)

    ds.fill_cache(progress=progress)      # decode once in this process; forked workers share it
    model.train()
    bar = tqdm(total=total, initial=it, desc=f"train {cfg.preset}/{cfg.oracle or cfg.variant}", unit="it",
               disable=not progress, dynamic_ncols=True)
    sums: dict[str, float] = {}
    n_sum, t0 = 0, time.time()
    with open(run / LOG, "a") as log:
        while it < total and it != stop_at:
            ds.set_epoch(epoch, skip_batches=in_epoch, batch_size=cfg.batch_size)
            loader = DataLoader(ds, batch_size=cfg.batch_size, num_workers=cfg.workers, collate_fn=collate,
                                drop_last=True, pin_memory=device.type == "cuda")
            for batch in _batches(loader, run):
                batch = to_device(batch, device)
                out = model(batch)
                losses = compute_losses(out, batch, mcfg)
                if not torch.isfinite(losses["total"]):
                    raise TrainError(f"{cfg.shards[0]}: loss {float(losses['total'])} at iteration {it + 1} "
                                     f"(epoch {epoch}, batch {in_epoch}); the last checkpoint is kept")
                opt.zero_grad()
                losses["total"].backward()
                if cfg.clip:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip)
                opt.step()
                sched.step()
                it += 1
                in_epoch += 1
                for k, v in losses.items():
                    sums[k] = sums.get(k, 0.0) + float(v.detach())
                n_sum += 1
                if in_epoch >= ipe:
                    epoch, in_epoch = epoch + 1, 0
                if it % cfg.log_every == 0 or it == total:
                    rec = {"iter": it, "epoch": epoch, "lr": sched.get_last_lr()[0], "time": round(time.time() - t0, 3),
                           **{k: v / n_sum for k, v in sums.items()}}
                    log.write(json.dumps(rec) + "\n")
                    log.flush()
                    bar.set_postfix(loss=f"{rec['total']:.4f}")
                    sums, n_sum = {}, 0
                bar.update(1)
                if it % cfg.ckpt_every == 0 or it == total or it == stop_at:
                    checkpoint()
                if it >= total or in_epoch == 0 or it == stop_at:
                    break
            else:
                epoch, in_epoch = epoch + 1, 0   # loader ran dry early (cannot happen with exact counts)
            del loader
    bar.close()
    if ckpt is not None and it == ckpt["iteration"]:
        checkpoint()
    return run


def read_log(run) -> list[dict]:
    """The run's log.jsonl as a list of dicts."""
    p = Path(run) / LOG
    return [json.loads(ln) for ln in p.read_text().splitlines() if ln.strip()]
