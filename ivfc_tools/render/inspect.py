"""``ivfc inspect``: what is in a sample EXR, a tar shard or a render output folder.

``inspect_path(path) -> dict`` (JSON-able) and ``format_report(dict) -> str`` for people.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .. import conventions as cv
from ..fsutil import file_sha256
from ..shards import ShardError
from ..shards.exr import ExrError, read_exr, read_exr_meta
from ..shards.reader import count_samples, iter_shard
from ..shards.sample import SampleMeta


def channel_stats(channels: dict[str, np.ndarray]) -> dict:
    """name -> {dtype, min, max, coverage}: coverage = fraction of pixels > 0.5 for masks, != 0 otherwise."""
    out = {}
    for name in sorted(channels):
        a = channels[name]
        f = a.astype(np.float32)
        cov = (f > 0.5).mean() if name.startswith("mask.") else (f != 0).mean()
        out[name] = {"dtype": str(a.dtype), "shape": list(a.shape), "min": float(f.min()), "max": float(f.max()),
                     "coverage": float(cov)}
    return out


def inspect_exr_bytes(data: bytes, label: str) -> dict:
    """A sample EXR's compression, channel stats, missing channels and its header JSON ('meta', checked against
    :class:`SampleMeta`; ``{}`` when the EXR carries none)."""
    header, _ = read_exr_meta(data, label=label)
    channels, meta = read_exr(data, stored_dtype=True, label=label)
    if meta:
        SampleMeta.from_dict(meta, label)  # ShardError naming the EXR if it is not a sample's JSON
    missing = [c for m in cv.COORD_MAPS for c in cv.COORD_CHANNELS[m]] + list(cv.MASK_CHANNELS) + [cv.DEPTH_CHANNEL]
    missing = [c for c in missing if c not in channels]
    return {"kind": "exr", "path": label, "bytes": len(data),
            "compression": str(header.get("compression")).split(".")[-1].replace(">", ""),
            "channels": channel_stats(channels), "missing_channels": missing, "meta": meta}


def inspect_shard(path: Path, samples: bool = True) -> dict:
    per = []
    cats: dict[str, int] = {}
    for key, members in iter_shard(path):
        rec = {"key": key, "members": sorted(members)}
        if samples and cv.MEMBER_MAPS in members:
            e = inspect_exr_bytes(members[cv.MEMBER_MAPS], f"{path}:{key}.{cv.MEMBER_MAPS}")
            category = SampleMeta.from_dict(e["meta"], e["path"]).category if e["meta"] else None
            rec.update(category=category, coverage={k: v["coverage"] for k, v in e["channels"].items()
                                                    if k.startswith("mask.")})
            cats[category] = cats.get(category, 0) + 1
        per.append(rec)
    return {"kind": "shard", "path": str(path), "samples": len(per), "sha256": file_sha256(path),
            "categories": cats, "sample_list": per}


def inspect_dir(path: Path) -> dict:
    man = path / "manifest.json"
    manifest = json.loads(man.read_text()) if man.is_file() else None
    shards = []
    for tar in sorted(path.glob("*.tar")):
        n = count_samples(tar)
        sha = file_sha256(tar)
        listed = {s["name"]: s for s in (manifest or {}).get("shards", [])}.get(tar.name)
        shards.append({"name": tar.name, "samples": n, "sha256": sha,
                       "matches_manifest": None if listed is None else (listed["sha256"] == sha
                                                                        and listed["samples"] == n)})
    tmp = sorted(p.name for p in path.glob("*.tmp"))
    return {"kind": "dir", "path": str(path), "manifest": manifest, "shards": shards,
            "samples": sum(s["samples"] for s in shards), "incomplete_temp_files": tmp}


def inspect_path(path) -> dict:
    """Dispatch on what ``path`` is; ValueError (one line naming it) for anything else or unreadable."""
    path = Path(path)
    try:
        if path.is_dir():
            return inspect_dir(path)
        if not path.is_file():
            raise ValueError(f"{path}: no such file or folder")
        if path.suffix == ".tar":
            return inspect_shard(path)
        return inspect_exr_bytes(path.read_bytes(), str(path))
    except (ExrError, ShardError) as e:
        raise ValueError(str(e)) from None


def format_report(r: dict) -> str:
    lines = [f"{r['kind']}: {r['path']}"]
    if r["kind"] == "exr":
        lines.append(f"  {r['bytes']} bytes, compression {r['compression']}")
        for name, st in r["channels"].items():
            lines.append(f"  {name:13s} {st['dtype']:8s} {st['shape'][0]}x{st['shape'][1]}  "
                         f"[{st['min']:+.5f}, {st['max']:+.5f}]  coverage {st['coverage']:.3f}")
        if r["missing_channels"]:
            lines.append(f"  MISSING channels: {', '.join(r['missing_channels'])}")
        if r["meta"]:
            m = SampleMeta.from_dict(r["meta"], r["path"])
            lines.append(f"  sample {m.key}  {m.category}  frame {m.frame}  model {m.model}"
                         f"  s={m.s}  visib_fract={m.visib_fract}  has_nocs={m.has_nocs}")
    elif r["kind"] == "shard":
        lines.append(f"  {r['samples']} samples  sha256 {r['sha256'][:16]}…  categories {r['categories']}")
        for s in r["sample_list"][:10]:
            cov = " ".join(f"{k[5:]}={v:.2f}" for k, v in s.get("coverage", {}).items())
            lines.append(f"  {s['key']:32s} {s.get('category') or '':8s} {cov}")
        if r["samples"] > 10:
            lines.append(f"  … {r['samples'] - 10} more")
    else:
        m = r["manifest"]
        if m:
            t = m["totals"]
            lines.append(f"  manifest: {m['dataset']}/{m['split']} backend {m['backend']} complete={m['complete']}  "
                         f"instances {t['instances']} samples {t['samples']} skipped {t['skipped']}")
            lines.append(f"  parameters {m['parameters']}")
        else:
            lines.append("  no manifest.json (render not finished)")
        for s in r["shards"]:
            ok = {None: "", True: "ok", False: "MISMATCH vs manifest"}[s["matches_manifest"]]
            lines.append(f"  {s['name']}  {s['samples']:6d} samples  {ok}")
        lines.append(f"  total {r['samples']} samples in {len(r['shards'])} shards")
        if r["incomplete_temp_files"]:
            lines.append(f"  incomplete (temp) files: {', '.join(r['incomplete_temp_files'])}")
    return "\n".join(lines)
