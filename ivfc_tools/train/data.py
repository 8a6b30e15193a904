"""Training data from ``ivfc render`` shards, as a pipeline of small generator stages (webdataset style).

``shards -> (split over ranks and DataLoader workers) -> raw samples (tar members grouped by key) -> shuffle ->
decode (EXR / PNG / JSON) -> crop (DZI at train time) + resize -> colour augmentation -> targets -> collate``.

Crops. A shard sample stores a square crop around the bbox centre of side 2.0 x max(bbox w, h) (``crop.box_xyxy``)
with the maps at ``crop.map_size`` through ``crop.K_map`` and the RGB at ``crop.rgb_size`` through ``crop.K_rgb``.
From it we cut the network's square input crop (centre c, side L in source pixels):

* train: GIVEPose/GDR-Net dynamic zoom-in (DZI, uniform): L = 1.5 max(w, h) (1 + U(-0.25, 0.25)),
  c = bbox centre + (w, h) * U(-0.25, 0.25)^2. Parts of the DZI crop that fall outside the stored crop (possible
  when shift and scale are both large) read as zero (RGB black, maps and masks 0), since they were not stored.
* eval: c = bbox centre, L = 1.5 max(w, h) (no augmentation).

The RGB is resampled bilinearly to ``input_size`` and the maps/masks by nearest neighbour to ``map_size`` x
``map_size`` (the model config's; 64 as in the paper by default), each in one ``grid_sample`` through the exact affine
map source px -> stored px (``K_rgb K^-1``, ``K_map K^-1``).

Cache. ``ShardDataset(cache=True)`` decodes every sample once (in the process that first iterates it, normally the
main process before DataLoader workers fork) and keeps the decoded arrays in memory (~0.2 MB per 64 px sample);
later epochs skip tar reading and EXR/PNG decoding. Order, augmentation and outputs are identical to cache=False.

Randomness. Every random draw of a sample (DZI, colour, model points) comes from a generator seeded by
(seed, epoch, crc32(sample key)), so a sample's content does not depend on worker count, rank or order.

Category mean size. ``category_mean_sizes(shards)`` is the per-class mean of the stored unit-norm NOCS extents
over the training shards (a class absent from them gets the cube's (1, 1, 1)/sqrt(3)); the trainer stores it in
the checkpoint so evaluation uses the training set's table.

2D coordinates. ``coord2d`` = the full source image pixel grid normalized to [-1, 1] (x' = 2 x / W - 1 with
continuous pixel coordinates, pixel centres at +0.5), sampled at the map_size x map_size crop pixel centres. W, H come from
the JSON ``image_size`` if present, else the dataset's frame size (640 x 480; Wild6D 480 x 640).
"""
from __future__ import annotations

import glob
import os
import random
import zlib
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import IterableDataset, get_worker_info

from ..errors import IvfcError
from .. import conventions as cv
from ..shards import ShardError
from ..shards.reader import count_samples as _count_samples
from ..shards.reader import decode_members, iter_shard
from ..shards.sample import SampleMeta
from .geometry import ego_to_allo

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
MAP_SIZE = 64                     # default map side (the paper's); the model config's map_size overrides it
BBOX_PAD = 1.5
DZI_SCALE = 0.25
DZI_SHIFT = 0.25
COLOR_AUG_P = 0.8
N_POINTS = 1024
IMAGE_SIZES = {"real275": cv.NOCS_IMAGE_SIZE, "camera25": cv.NOCS_IMAGE_SIZE, "wild6d": cv.WILD6D_IMAGE_SIZE}
"""(width, height) of source frames per dataset (for the 2D coordinate channels)."""


class DataError(IvfcError, ValueError):
    """Unreadable or inconsistent shard data; ``str(e)`` names the shard (and sample) and the problem."""


# ----------------------------------------------------------------------------------------- shard lists
def list_shards(spec: str | os.PathLike | Iterable[str | os.PathLike]) -> list[str]:
    """Shard paths from a directory (its ``*.tar``), a glob, a file, a comma-separated string, or a list. Sorted."""
    if isinstance(spec, (str, os.PathLike)):
        items = [s for s in str(spec).split(",") if s]
    else:
        items = [str(s) for s in spec]
    out: list[str] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = sorted(str(q) for q in p.glob("*.tar"))
            if not found:
                raise DataError(f"{p}: no *.tar shards in this directory")
            out += found
        elif p.is_file():
            out.append(str(p))
        else:
            found = sorted(glob.glob(item))
            if not found:
                raise DataError(f"{item}: no such shard file or directory")
            out += found
    if not out:
        raise DataError(f"{spec}: no shards given")
    return out


def _shard_samples(shard: str, first: int = 0, stride: int = 1, suffixes=None):
    """:func:`ivfc_tools.shards.reader.iter_shard` with its errors as :class:`DataError`."""
    try:
        yield from iter_shard(shard, first, stride, suffixes)
    except ShardError as e:
        raise DataError(str(e)) from None


def count_samples(shard: str) -> int:
    """Number of samples of a shard tar, from its member headers only."""
    try:
        return _count_samples(shard)
    except ShardError as e:
        raise DataError(str(e)) from None


# ----------------------------------------------------------------------------------------- splitting
def unit_info() -> tuple[int, int]:
    """(unit, units): this process's index among all data-reading processes (ranks x DataLoader workers)."""
    rank, world = 0, 1
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        rank, world = torch.distributed.get_rank(), torch.distributed.get_world_size()
    wi = get_worker_info()
    wid, nw = (wi.id, wi.num_workers) if wi is not None else (0, 1)
    return rank * nw + wid, world * nw


def plan(counts: list[int], unit: int, units: int) -> list[tuple[int, int, int]]:
    """Which samples a unit reads: list of (shard index, first sample, stride) over shards with ``counts`` samples.

    With at least as many shards as units, whole shards are dealt out (shard i to unit i % units). With fewer
    shards, every unit reads every shard and keeps the samples whose running index i has i % units == unit.
    """
    if len(counts) >= units:
        return [(i, 0, 1) for i in range(unit, len(counts), units)]
    out, base = [], 0
    for i, n in enumerate(counts):
        first = (unit - base) % units
        if first < n:
            out.append((i, first, units))
        base += n
    return out


def planned_count(counts: list[int], unit: int, units: int) -> int:
    """Number of samples unit reads under :func:`plan`."""
    return sum(len(range(first, counts[i], stride)) for i, first, stride in plan(counts, unit, units))


def batch_order(per_unit_batches: list[int]) -> list[int]:
    """Unit that yields each batch when a DataLoader round-robins over workers with these batch counts."""
    order = []
    for r in range(max(per_unit_batches, default=0)):
        order += [u for u, n in enumerate(per_unit_batches) if r < n]
    return order


# ----------------------------------------------------------------------------------------- stages
def iter_raw(shard: str, first: int = 0, stride: int = 1) -> Iterator[dict]:
    """Samples of one shard as dicts {'__key__', '__shard__', member suffix -> bytes}, every ``stride``-th from
    ``first``; members of a sample are consecutive in the tar (webdataset convention)."""
    for key, members in _shard_samples(shard, first, stride):
        yield {"__key__": key, "__shard__": shard, **members}


def shuffle(samples: Iterable[dict], bufsize: int, rng: random.Random) -> Iterator[dict]:
    """Shuffle-buffer stage (webdataset's): keeps ``bufsize`` samples, yields a random one per new sample."""
    buf: list[dict] = []
    for s in samples:
        if len(buf) < bufsize:
            buf.append(s)
            continue
        i = rng.randrange(len(buf))
        buf[i], s = s, buf[i]
        yield s
    rng.shuffle(buf)
    yield from buf


MAP_CHANNELS = tuple(c for m in cv.COORD_MAPS for c in cv.COORD_CHANNELS[m]) + tuple(cv.MASK_CHANNELS)
"""Channels of the resampled map stack: 9 coordinates (nocs, ivfc, ball) then the 4 masks."""


def decode(raw: dict) -> dict:
    """Raw members -> {'meta': SampleMeta, 'maps': channel -> (h, w) float32, 'rgb': (h, w, 3) uint8,
    'stack': (13, h, w) float32 of MAP_CHANNELS (the 'maps' arrays are views of it), 'rgb_chw': (3, h, w) uint8}."""
    where = f"{raw['__shard__']}: sample {raw['__key__']}"
    try:
        smp = decode_members(raw, where)
    except ShardError as e:
        raise DataError(str(e)) from None
    meta, maps, rgb = smp.meta, smp.channels, smp.rgb
    lacking = [c for c in MAP_CHANNELS if c not in maps]
    if lacking:
        raise DataError(f"{where}: EXR lacks channel(s) {', '.join(lacking)}")
    stack = torch.from_numpy(np.stack([maps[c] for c in MAP_CHANNELS]).astype(np.float32))
    maps = {c: stack[i].numpy() for i, c in enumerate(MAP_CHANNELS)}            # views into the stack
    rgb_chw = torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1)))
    return {"meta": meta, "maps": maps, "rgb": rgb, "key": raw["__key__"], "stack": stack, "rgb_chw": rgb_chw}


def sample_rng(seed: int, epoch: int, key: str) -> np.random.Generator:
    """The generator of all random draws of one sample: seeded by (seed, epoch, crc32(key))."""
    return np.random.default_rng([int(seed), int(epoch), zlib.crc32(key.encode())])


def bbox_center_size(bbox_xyxy) -> tuple[np.ndarray, float, float]:
    """(centre (2,) px, w, h) of a source bbox (x1, y1, x2, y2) (x2/y2 exclusive, continuous pixel coordinates)."""
    x1, y1, x2, y2 = (float(v) for v in bbox_xyxy)
    return np.array([(x1 + x2) / 2, (y1 + y2) / 2]), x2 - x1, y2 - y1


def dzi_crop(bbox_xyxy, rng: np.random.Generator | None, scale_range: float = DZI_SCALE,
             shift_range: float = DZI_SHIFT) -> tuple[np.ndarray, float]:
    """Square input crop (centre (2,) px, side px) in source pixels around the source bbox (x1, y1, x2, y2):
    GIVEPose's DZI with rng (scale 1 +- scale_range, shift +- shift_range x (w, h)), the eval crop if rng is None."""
    c, w, h = bbox_center_size(bbox_xyxy)
    side = BBOX_PAD * max(w, h)
    if rng is not None:
        scale = 1.0 + scale_range * rng.uniform(-1.0, 1.0)
        shift = shift_range * rng.uniform(-1.0, 1.0, size=2)
        c = c + np.array([w, h]) * shift
        side = side * scale
    return c, float(side)


def _crop_grid(center: np.ndarray, side: float, n: int) -> np.ndarray:
    """Source-pixel coordinates (n, n, 2) (x, y) of the pixel centres of an n x n crop (centre, side)."""
    g = (np.arange(n) + 0.5) / n * side - side / 2
    xx, yy = np.meshgrid(center[0] + g, center[1] + g)
    return np.stack([xx, yy], -1)


def _resample(img: torch.Tensor, src_xy: np.ndarray, A: np.ndarray, mode: str) -> torch.Tensor:
    """Sample img (C, h, w) at source pixel coordinates src_xy (n, n, 2) through the affine A (stored = A src)."""
    _, h, w = img.shape
    xy = src_xy @ A[:2, :2].T + A[:2, 2]
    grid = np.stack([2 * xy[..., 0] / w - 1, 2 * xy[..., 1] / h - 1], -1)
    grid = torch.from_numpy(grid.astype(np.float32))[None]
    return F.grid_sample(img[None], grid, mode=mode, padding_mode="zeros", align_corners=False)[0]


def _affine(K_crop, K) -> np.ndarray:
    """(3, 3) affine taking source continuous pixel coordinates to those of a crop camera K_crop."""
    return np.asarray(K_crop, dtype=np.float64) @ np.linalg.inv(np.asarray(K, dtype=np.float64))


def color_augment(rgb: torch.Tensor, rng: np.random.Generator, p: float = COLOR_AUG_P) -> torch.Tensor:
    """With probability p: brightness, contrast, saturation, hue rotation and noise on rgb (3, S, S) in [0, 1]."""
    u, b, c, s, hue, noise = rng.uniform(size=6)
    if u >= p:
        return rgb
    x = rgb * (0.75 + 0.5 * b)                                                       # brightness x[0.75, 1.25]
    x = (x - x.mean()) * (0.75 + 0.5 * c) + x.mean()                                 # contrast x[0.75, 1.25]
    gray = (0.299 * x[0] + 0.587 * x[1] + 0.114 * x[2])[None]
    x = gray + (x - gray) * (0.7 + 0.6 * s)                                          # saturation x[0.7, 1.3]
    a = (hue - 0.5) * 0.2 * np.pi                                                    # hue: +-18 deg about grey
    k = np.ones(3) / np.sqrt(3)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    Rh = torch.from_numpy((np.eye(3) + np.sin(a) * kx + (1 - np.cos(a)) * kx @ kx).astype(np.float32))
    x = torch.einsum("ij,jhw->ihw", Rh, x)
    g = torch.Generator().manual_seed(int(rng.integers(2**31)))
    x = x + torch.randn(x.shape, generator=g) * (0.02 * noise)                       # noise sigma <= 0.02
    return x.clamp(0.0, 1.0)


def is_symmetric(meta: SampleMeta) -> bool:
    """y-symmetric for the loss and metrics: bottle/bowl/can, and a mug whose handle is not visible."""
    return cv.is_symmetric(meta.category, meta.handle_visible)


def model_points(maps: dict, meta: SampleMeta, rng: np.random.Generator, n: int = N_POINTS) -> np.ndarray:
    """(n, 3) float32 NOCS points drawn from the stored amodal NOCS map's covered pixels (the IVFC map's where
    ``has_nocs`` is false or the NOCS map is empty), with replacement only if fewer than n pixels are covered."""
    order = ("nocs", "ivfc", "ball") if meta.has_nocs else ("ivfc", "ball")
    for m in order:
        mask = maps[f"mask.{m}"] > 0.5
        if mask.any():
            pts = np.stack([maps[c][mask] for c in cv.COORD_CHANNELS[m]], -1)
            idx = rng.choice(len(pts), size=n, replace=len(pts) < n)
            return pts[idx].astype(np.float32)
    raise DataError(f"sample {meta.key}: no covered pixel in any coordinate map")


_MEAN = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
_STD = torch.tensor(IMAGENET_STD).view(3, 1, 1)


def make_sample(dec: dict, input_size: int, train: bool, seed: int, epoch: int,
                mean_sizes: dict[int, np.ndarray], map_size: int = MAP_SIZE,
                dzi: tuple[float, float] = (DZI_SCALE, DZI_SHIFT)) -> dict:
    """Decoded sample -> the network's sample dict (one row of the batch contract; see :func:`collate`);
    RGB at input_size, maps / masks / coord2d at map_size; dzi = (scale range, shift range) at train time."""
    meta, maps = dec["meta"], dec["maps"]
    key = dec["key"]
    rng = sample_rng(seed, epoch, key)
    center, side = dzi_crop(meta.bbox_xyxy, rng if train else None, *dzi)
    K = meta.K
    crop = meta.crop
    # RGB: bilinear, to input_size
    rgb = _resample(dec["rgb_chw"].float() / 255.0, _crop_grid(center, side, input_size), _affine(crop.K_rgb, K), "bilinear")
    if train:
        rgb = color_augment(rgb, rng)
    rgb = (rgb - _MEAN) / _STD
    # maps and masks: nearest, to map_size x map_size
    grid_map = _crop_grid(center, side, int(map_size))
    out_maps = _resample(dec["stack"], grid_map, _affine(crop.K_map, K), "nearest")
    W, H = meta.image_size or IMAGE_SIZES.get(meta.dataset, cv.NOCS_IMAGE_SIZE)
    coord2d = np.stack([2 * grid_map[..., 0] / W - 1, 2 * grid_map[..., 1] / H - 1]).astype(np.float32)
    # targets
    R = torch.tensor(meta.R, dtype=torch.float32)
    t = torch.tensor(meta.t, dtype=torch.float32)
    s = meta.s
    cid = meta.class_id
    sample = {
        "rgb": rgb,
        "coord2d": torch.from_numpy(coord2d),
        "class_id": torch.tensor(cid, dtype=torch.long),
        "sym": torch.tensor(is_symmetric(meta)),
        "R": R,
        "R_allo": ego_to_allo(R[None].double(), t[None].double())[0].float(),
        "t": t,
        "s": torch.tensor(s, dtype=torch.float32),
        "t_over_s": t / s,
        "size": torch.tensor(meta.size, dtype=torch.float32),
        "mean_size": torch.as_tensor(np.asarray(mean_sizes[cid]), dtype=torch.float32),
        "points": torch.from_numpy(model_points(maps, meta, rng)),
        "K": torch.from_numpy(K.astype(np.float32)),
        "crop_center": torch.from_numpy(center.astype(np.float32)),
        "crop_size": torch.tensor(side, dtype=torch.float32),
        "key": key, "frame": meta.frame, "dataset": meta.dataset, "index": meta.index,
        "meta": meta,
    }
    for i, m in enumerate(cv.COORD_MAPS):
        sample[m] = out_maps[3 * i:3 * i + 3]
    for j, c in enumerate(cv.MASK_CHANNELS):
        sample["mask_" + c.split(".", 1)[1]] = (out_maps[9 + j:10 + j] > 0.5).float()
    return sample


def collate(samples: list[dict]) -> dict:
    """List of sample dicts -> batch: tensor values stacked on a new dim 0, the others (key, frame, dataset, index,
    meta: SampleMeta) as lists."""
    return {k: torch.stack([s[k] for s in samples]) if torch.is_tensor(v) else [s[k] for s in samples]
            for k, v in samples[0].items()}


# ----------------------------------------------------------------------------------------- mean sizes
UNIT_CUBE_SIZE = np.ones(3) / np.sqrt(3)


def category_mean_sizes(shards: list[str]) -> dict[int, list[float]]:
    """Class id (1..6) -> mean stored unit-norm NOCS extents (3,) over the shards' samples (JSON members only);
    classes without samples get (1, 1, 1)/sqrt(3)."""
    sums = {cid: np.zeros(3) for cid in cv.CATEGORY_OF_ID}
    counts = dict.fromkeys(cv.CATEGORY_OF_ID, 0)
    for shard in shards:
        for key, members in _shard_samples(shard, suffixes=(cv.MEMBER_JSON,)):
            where = f"{shard}: sample {key}"
            if cv.MEMBER_JSON not in members:
                raise DataError(f"{where}: missing member(s) {cv.MEMBER_JSON}")
            try:
                meta = SampleMeta.from_json(members[cv.MEMBER_JSON], where)
            except ShardError as e:
                raise DataError(str(e)) from None
            sums[meta.class_id] += meta.size
            counts[meta.class_id] += 1
    return {cid: (sums[cid] / counts[cid] if counts[cid] else UNIT_CUBE_SIZE).tolist() for cid in sums}


# ----------------------------------------------------------------------------------------- dataset
class ShardDataset(IterableDataset):
    """Samples of ivfc shards for GIVEPose training (``train=True``: shuffled, DZI, colour aug) or evaluation
    (``train=False``: shard order, eval crop, no augmentation). One pass per iteration (an epoch).

    shards      : anything :func:`list_shards` accepts; input_size : RGB side S (px); seed : base seed
    mean_sizes  : class id -> (3,) category mean size (default: :func:`category_mean_sizes` of these shards)
    shuffle_buffer : samples held by each worker's shuffle buffer (train only)
    map_size    : side of the output maps / masks / coord2d (the model's map_size)
    cache       : keep decoded samples in memory after their first decode (see the module docstring)
    dzi         : (scale range, shift range) of the train-time DZI (GIVEPose: 0.25, 0.25)
    Use :meth:`set_epoch` before each epoch; ``skip_batches`` resumes mid-epoch exactly (same batch size and
    worker count) without decoding the skipped samples.
    """

    def __init__(self, shards, input_size: int = 256, train: bool = True, seed: int = 0,
                 mean_sizes: dict | None = None, shuffle_buffer: int = 256, map_size: int = MAP_SIZE,
                 cache: bool = False, dzi: tuple[float, float] = (DZI_SCALE, DZI_SHIFT)):
        super().__init__()
        self.shards = list_shards(shards)
        self.counts = [count_samples(s) for s in self.shards]
        self.input_size = int(input_size)
        self.train = bool(train)
        self.seed = int(seed)
        ms = mean_sizes if mean_sizes is not None else category_mean_sizes(self.shards)
        self.mean_sizes = {int(k): np.asarray(v, dtype=np.float32) for k, v in ms.items()}
        self.shuffle_buffer = int(shuffle_buffer)
        self.map_size = int(map_size)
        self.cache = bool(cache)
        self.dzi = (float(dzi[0]), float(dzi[1]))
        self._decoded: dict[tuple[str, str], dict] = {}
        self.epoch = 0
        self.skip_batches = 0
        self.batch_size = 1

    def __len__(self) -> int:
        return sum(self.counts)

    def set_epoch(self, epoch: int, skip_batches: int = 0, batch_size: int = 1) -> None:
        """Epoch number (shard order, shuffle and augmentation seeds) and batches already consumed in it."""
        self.epoch, self.skip_batches, self.batch_size = int(epoch), int(skip_batches), int(batch_size)

    def _shard_order(self) -> list[int]:
        order = list(range(len(self.shards)))
        if self.train:
            random.Random(self.seed * 1_000_003 + self.epoch).shuffle(order)
        return order

    def unit_counts(self, units: int) -> list[int]:
        """Samples each of ``units`` readers gets this epoch."""
        order = self._shard_order()
        counts = [self.counts[i] for i in order]
        return [planned_count(counts, u, units) for u in range(units)]

    def batches_per_epoch(self, batch_size: int, workers: int, drop_last: bool = True) -> int:
        """Batches a DataLoader(batch_size, num_workers=workers) yields per epoch over this dataset."""
        per = self.unit_counts(max(1, workers))
        return sum(n // batch_size if drop_last else -(-n // batch_size) for n in per)

    def _skip_samples(self, unit: int, units: int) -> int:
        if not self.skip_batches:
            return 0
        per = [n // self.batch_size for n in self.unit_counts(units)]
        done = batch_order(per)[: self.skip_batches]
        return done.count(unit) * self.batch_size

    def raw_samples(self, unit: int = 0, units: int = 1) -> Iterator[dict]:
        """Raw samples of one unit for this epoch (shard split, shuffle, skip), before decoding."""
        order = self._shard_order()
        shards = [self.shards[i] for i in order]
        counts = [self.counts[i] for i in order]

        def gen():
            for i, first, stride in plan(counts, unit, units):
                if self.cache and shards[i] in self._cached_shards:
                    keys = self._cached_shards[shards[i]][first::stride]
                    yield from ({"__key__": k, "__shard__": shards[i], "__cached__": True} for k in keys)
                else:
                    yield from iter_raw(shards[i], first, stride)

        it = gen()
        if self.train:
            it = shuffle(it, self.shuffle_buffer, random.Random(f"{self.seed}/{self.epoch}/{unit}"))
        skip = self._skip_samples(unit, units)
        for j, raw in enumerate(it):
            if j >= skip:
                yield raw

    @property
    def _cached_shards(self) -> dict[str, list[str]]:
        if not hasattr(self, "_shard_keys"):
            self._shard_keys: dict[str, list[str]] = {}
        return self._shard_keys

    def fill_cache(self, progress: bool = False) -> None:
        """Decode every sample of every shard into the in-memory cache now (no-op without ``cache``). Call it in
        the main process before a DataLoader starts workers so that they share the decoded samples."""
        if not self.cache:
            return
        from tqdm import tqdm
        bar = tqdm(total=len(self), desc="decode", unit="sample", disable=not progress, dynamic_ncols=True)
        for shard in self.shards:
            if shard in self._cached_shards:
                bar.update(len(self._cached_shards[shard]))
                continue
            keys = []
            for raw in iter_raw(shard):
                self._decoded[(shard, raw["__key__"])] = decode(raw)
                keys.append(raw["__key__"])
                bar.update(1)
            self._cached_shards[shard] = keys
        bar.close()

    def _decode(self, raw: dict) -> dict:
        if raw.get("__cached__"):
            return self._decoded[(raw["__shard__"], raw["__key__"])]
        return decode(raw)

    def __iter__(self) -> Iterator[dict]:
        self.fill_cache()
        unit, units = unit_info()
        for raw in self.raw_samples(unit, units):
            yield make_sample(self._decode(raw), self.input_size, self.train, self.seed, self.epoch,
                              self.mean_sizes, self.map_size, self.dzi)
