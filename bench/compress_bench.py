"""PNG member compressors: speed and size of each candidate wheel on the RGB crops of a rendered shard.

    .venv/bin/python bench/compress_bench.py OUT/real275-train-000000.tar [--n 200] [--repeat 5]

Decodes the shard's ``rgb.png`` members back to their 'Up'-filtered rows (what shards.writer.encode_png_rgb
compresses) and compresses them with each candidate at level 1 (isal also at 0): Python's zlib, libdeflate (the
``deflate`` wheel), ISA-L (``isal``), zlib-ng (``zlib-ng``; also with the RLE strategy, what the writer uses).
Prints ms per crop and kB per crop. Candidates whose wheel is missing are left out.
"""
from __future__ import annotations

import argparse
import sys
import time
import zlib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def candidates() -> dict:
    out = {"zlib 1": lambda d: zlib.compress(d, 1)}
    try:
        import deflate

        out["deflate (libdeflate) 1"] = lambda d: deflate.zlib_compress(d, 1)
    except ImportError:
        pass
    try:
        from isal import isal_zlib

        out["isal 1"] = lambda d: isal_zlib.compress(d, 1)
        out["isal 0"] = lambda d: isal_zlib.compress(d, 0)
    except ImportError:
        pass
    try:
        from zlib_ng import zlib_ng

        out["zlib-ng 1"] = lambda d: zlib_ng.compress(d, 1)

        def rle(d):
            c = zlib_ng.compressobj(1, zlib_ng.DEFLATED, 15, 8, zlib_ng.Z_RLE)
            return c.compress(d) + c.flush()

        out["zlib-ng 1 rle (used)"] = rle
    except ImportError:
        pass
    return out


def up_rows(img: np.ndarray) -> bytes:
    h, w, _ = img.shape
    a = img.reshape(h, w * 3)
    r = np.empty((h, w * 3 + 1), np.uint8)
    r[:, 0] = 2
    r[0, 1:] = a[0]
    np.subtract(a[1:], a[:-1], out=r[1:, 1:])
    return r.tobytes()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("shard")
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    import io

    from PIL import Image

    from ivfc_tools import conventions as cv
    from ivfc_tools.shards.reader import iter_shard

    data = []
    for _, members in iter_shard(args.shard):
        data.append(up_rows(np.asarray(Image.open(io.BytesIO(members[cv.MEMBER_RGB])).convert("RGB"))))
        if len(data) >= args.n:
            break
    print(f"{len(data)} RGB crops of {args.shard}, {len(data[0]) / 1e3:.0f} kB of rows each")
    for name, f in candidates().items():
        for d in data[:10]:
            f(d)
        t, size = time.process_time(), 0
        for _ in range(args.repeat):
            for d in data:
                size += len(f(d))
        k = args.repeat * len(data)
        print(f"{name:24s} {1e3 * (time.process_time() - t) / k:6.2f} ms CPU/crop {size / k / 1e3:7.1f} kB/crop")


if __name__ == "__main__":
    main()
