"""``ivfc synth``: write synthetic meshes and frames in the REAL275 / CAMERA25 / Wild6D layouts."""
from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

import click

from ..cliutil import (Command, OneOf, comma_list_option, emit_summary, output_options, progress_enabled, resolve_workers,
                       workers_option)
from .layouts import LAYOUTS, SCALES


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise click.ClickException(f"{out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise click.ClickException(f"{out}: directory is not empty (use --overwrite to replace it)")
    parent = out.parent if out.parent != Path("") else Path(".")
    if not parent.is_dir():
        raise click.ClickException(f"{out}: parent directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK) or (out.is_dir() and not os.access(out, os.W_OK)):
        raise click.ClickException(f"{out}: not writable")


@click.command("synth", cls=Command)
@click.option("--out", "out", required=True, type=click.Path(path_type=Path),
              help="Output root (created; must be empty unless --overwrite).")
@click.option("--scale", type=OneOf(SCALES, "scale"), default="small", show_default=True,
              help="tiny: a few frames per split (tests); small: demo; full: REAL275-sized.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed; the same seed gives identical files.")
@comma_list_option("--layouts", "layouts", choices=LAYOUTS, what="layout", default=LAYOUTS, canonical=True,
                   show_default=True, help="Comma list of layouts to write.")
@click.option("--overwrite", is_flag=True, help="Replace a non-empty --out.")
@workers_option("Render processes", auto="1 for tiny, else one per CPU core, at most 8")
@output_options
def synth(out: Path, scale: str, seed: int, layouts: tuple[str, ...], overwrite: bool, workers, quiet: bool,
          as_json: bool) -> None:
    """Synthetic NOCS-category meshes and RGB-D frames in the exact REAL275/CAMERA25/Wild6D layouts."""
    workers = resolve_workers(workers, 1 if scale == "tiny" else None)
    from tqdm import tqdm

    from . import layouts as lay

    out = Path(out).absolute()
    _check_out(out, overwrite)
    try:
        tmp = Path(tempfile.mkdtemp(prefix=out.name + ".tmp-", dir=out.parent))
    except OSError as e:
        raise click.ClickException(f"{out}: cannot create a directory beside it ({e.strerror})") from None
    t0 = time.time()
    try:
        total = lay.n_frames(SCALES[scale], layouts)
        with tqdm(total=total, desc="synth", unit="frame", disable=not progress_enabled(quiet)) as bar:
            info = lay.generate(tmp, scale, seed, layouts, progress=bar, workers=workers)
        old = None
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=out.name + ".old-", dir=out.parent))
            os.rename(out, old / "d")
        os.rename(tmp, out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(e, OSError):
            raise click.ClickException(f"{getattr(e, 'filename', None) or out}: {e.strerror or e}") from None
        raise
    seconds = time.time() - t0
    emit_summary({"frames": info["frames"], "models": info["models"], "layouts": list(layouts), "out": str(out),
                  "seconds": round(seconds, 3)},
                 f"synth: wrote {info['frames']} frames and {info['models']} models of {','.join(layouts)} to "
                 f"{out} in {seconds:.1f} s", as_json)
