"""PRIORS replaced as a whole: a build writes a new tree beside it (``.<name>.new-<pid>``, starting as a copy of
the current one, so categories the build does not redo keep their outputs) and swaps it in when complete, with
one ``renameat2(RENAME_EXCHANGE)`` on Linux (else two renames). A build killed at any point leaves the old tree
or the new one, never a mix of the two; its stage is removed by the next build.
"""
from __future__ import annotations

import ctypes
import os
import shutil
import sys
from pathlib import Path

from ..fsutil import remove_dead_leftovers

_RENAME_EXCHANGE = 2   # <linux/fs.h>
_AT_FDCWD = -100


def stage(final) -> Path:
    """A fresh tree beside ``final`` holding a copy of its files (empty if there is none); dead builds' stages
    removed first."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    for tag in ("new", "old"):
        remove_dead_leftovers(final.parent, f".{final.name}.{tag}-")
    new = final.with_name(f".{final.name}.new-{os.getpid()}")
    shutil.rmtree(new, ignore_errors=True)
    if final.is_dir():
        shutil.copytree(final, new, symlinks=True)
    else:
        new.mkdir()
    return new


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux renameat2); False where the call is not available."""
    if not sys.platform.startswith("linux"):
        return False
    libc = ctypes.CDLL(None, use_errno=True)
    fn = getattr(libc, "renameat2", None)
    if fn is None:
        return False
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (38, 22):  # ENOSYS, EINVAL: kernel or file system without RENAME_EXCHANGE
        return False
    raise OSError(err, os.strerror(err), str(b))


def swap_in(new: Path, final) -> None:
    """Make the complete tree ``new`` the one at ``final``; the previous tree is removed afterwards."""
    final = Path(final)
    if not final.exists():
        os.replace(new, final)
        return
    if _exchange(new, final):  # ``new`` now holds the previous tree
        shutil.rmtree(new, ignore_errors=True)
        return
    old = final.with_name(f".{final.name}.old-{os.getpid()}")
    os.replace(final, old)
    os.replace(new, final)
    shutil.rmtree(old, ignore_errors=True)


def discard(new: Path) -> None:
    """Remove a stage that was not swapped in (no-op once it was)."""
    shutil.rmtree(new, ignore_errors=True)
