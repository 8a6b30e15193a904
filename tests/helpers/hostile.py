"""Hostile inputs for the reliability tests: shards with junk / traversal / broken members, unwritable and full
folders, and the one-line-error assertion."""
from __future__ import annotations

import contextlib
import io
import subprocess
import tarfile
import uuid
from pathlib import Path

from click.testing import CliRunner

from ivfc_tools.cli import main


def tar_members(path) -> list[tuple[str, bytes]]:
    """(name, bytes) of a shard's file members, in order."""
    with tarfile.open(path) as tf:
        return [(m.name, tf.extractfile(m).read()) for m in tf if m.isfile()]


def write_tar(path, members) -> Path:
    """A tar of (name, bytes) members, in order."""
    path = Path(path)
    with tarfile.open(path, "w") as tf:
        for name, data in members:
            ti = tarfile.TarInfo(name)
            ti.size = len(data)
            tf.addfile(ti, io.BytesIO(data))
    return path


def edited_shard(src, dst, edit) -> Path:
    """A copy of shard ``src`` at ``dst`` whose member list went through ``edit(list) -> list``."""
    return write_tar(dst, edit(tar_members(src)))


def tree(root) -> dict:
    """{relative path: bytes} of every file under ``root`` (to assert nothing changed)."""
    root = Path(root)
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()} if root.exists() \
        else {}


def fails_with_one_line(args, *must_contain, code: int | None = None) -> str:
    """Run ``ivfc args``; assert exit != 0 (or == ``code``), no traceback, exactly one error line, holding every
    string of ``must_contain``; returns it."""
    r = CliRunner().invoke(main, [str(a) for a in args])
    assert r.exit_code != 0 if code is None else r.exit_code == code, r.output
    assert isinstance(r.exception, SystemExit) and "Traceback" not in r.output, (r.output, r.exception)
    errors = [ln for ln in r.output.replace("\r", "\n").splitlines() if ln.startswith("Error")]
    assert len(errors) == 1, r.output
    for s in must_contain:
        assert str(s) in errors[0], (s, errors[0])
    return errors[0]


@contextlib.contextmanager
def small_tmpfs(where: Path, size: str = "64k", readonly: bool = False):
    """A fresh tmpfs mounted at ``where`` (as root); None if this machine cannot mount one."""
    where = Path(where)
    where.mkdir(parents=True, exist_ok=True)
    opts = f"size={size}" + (",ro" if readonly else "")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, f"ivfc-test-{uuid.uuid4().hex[:8]}", str(where)],
                       capture_output=True)
    if r.returncode != 0:
        yield None
        return
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


@contextlib.contextmanager
def unwritable_dir(tmp_path: Path):
    """A folder nothing can be written to: a read-only tmpfs where this machine allows it (root ignores chmod),
    else a path below a regular file."""
    with small_tmpfs(tmp_path / "ro", readonly=True) as ro:
        if ro is not None:
            yield ro / "out"
            return
    blocker = tmp_path / "a-file"
    blocker.write_bytes(b"")
    yield blocker / "out"
