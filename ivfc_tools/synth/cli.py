"""``ivfc synth``: write synthetic meshes and frames in the REAL275 / CAMERA25 / Wild6D layouts."""
from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

import click

from .layouts import LAYOUTS, SCALES


def _parse_layouts(value: str) -> tuple[str, ...]:
    names = tuple(x.strip() for x in value.split(",") if x.strip())
    bad = [x for x in names if x not in LAYOUTS]
    if bad or not names:
        raise click.ClickException(f"--layouts: unknown layout {bad[0] if bad else value!r}; expected a comma "
                                   f"list of {', '.join(LAYOUTS)}")
    return tuple(x for x in LAYOUTS if x in names)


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


@click.command("synth")
@click.option("--out", "out", required=True, type=click.Path(path_type=Path),
              help="Output root (created; must be empty unless --overwrite).")
@click.option("--scale", default="small", show_default=True,
              help="tiny: a few frames per split (tests); small: demo; full: REAL275-sized.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed; the same seed gives identical files.")
@click.option("--layouts", "layouts", default=",".join(LAYOUTS), show_default=True,
              help="Comma list of layouts to write.")
@click.option("--overwrite", is_flag=True, help="Replace a non-empty --out.")
@click.option("--workers", type=int, default=0, show_default=True,
              help="Render processes (0 = auto: 1 for tiny, else up to 2); the files do not depend on it.")
def synth(out: Path, scale: str, seed: int, layouts: str, overwrite: bool, workers: int) -> None:
    """Synthetic NOCS-category meshes and RGB-D frames in the exact REAL275/CAMERA25/Wild6D layouts."""
    if scale not in SCALES:
        raise click.ClickException(f"--scale: unknown scale {scale!r}; expected one of {', '.join(SCALES)}")
    layouts = _parse_layouts(layouts)
    if workers < 0:
        raise click.ClickException(f"--workers: must be >= 0, got {workers}")
    if workers == 0:
        workers = 1 if scale == "tiny" else max(1, min(2, os.cpu_count() or 1))
    from tqdm import tqdm

    from . import layouts as lay
    from ..fsutil import remove_dead_leftovers

    out = Path(out).absolute()
    _check_out(out, overwrite)
    try:  # (trees of killed runs, named with their pid, are removed first)
        for tag in ("tmp", "old"):
            remove_dead_leftovers(out.parent, f"{out.name}.{tag}-")
        tmp = Path(tempfile.mkdtemp(prefix=f"{out.name}.tmp-{os.getpid()}-", dir=out.parent))
    except OSError as e:
        raise click.ClickException(f"{out}: cannot create a directory beside it ({e.strerror})") from None
    t0 = time.time()
    try:
        total = lay.n_frames(SCALES[scale], layouts)
        with tqdm(total=total, desc="synth", unit="frame", disable=None) as bar:
            info = lay.generate(tmp, scale, seed, layouts, progress=bar, workers=workers)
        old = None
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f"{out.name}.old-{os.getpid()}-", dir=out.parent))
            os.rename(out, old / "d")
        os.rename(tmp, out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(e, OSError):
            raise click.ClickException(f"{getattr(e, 'filename', None) or out}: {e.strerror or e}") from None
        raise
    click.echo(f"synth: wrote {info['frames']} frames and {info['models']} models of {','.join(layouts)} to "
               f"{out} in {time.time() - t0:.1f} s")
