"""`ivfc synth` command: determinism and bad input (one-line errors, non-zero exit, nothing half-written)."""
from __future__ import annotations

import os
from pathlib import Path

import pytest
from click.testing import CliRunner

from ivfc_tools.synth.cli import synth

os.environ.setdefault("OMP_NUM_THREADS", "1")


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _leftovers(parent: Path) -> list[str]:
    return [p.name for p in parent.iterdir() if ".tmp-" in p.name or ".old-" in p.name]


def test_non_empty_out_refused(tmp_path):
    out = tmp_path / "a"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    res = CliRunner().invoke(synth, ["--out", str(out), "--scale", "tiny"])
    assert res.exit_code != 0 and "not empty" in res.output and len(res.output.strip().splitlines()) == 1
    assert _tree(out) == {"keep.txt": b"mine"}
    assert not _leftovers(tmp_path)


@pytest.mark.parametrize("extra, needle", [
    (["--layouts", "real275,kitti"], "unknown layout"),
    (["--scale", "huge"], "unknown scale"),
])
def test_bad_options(tmp_path, extra, needle):
    out = tmp_path / "o"
    res = CliRunner().invoke(synth, ["--out", str(out), *extra])
    assert res.exit_code != 0 and needle in res.output and len(res.output.strip().splitlines()) == 1
    assert not out.exists() and not _leftovers(tmp_path)


def test_unwritable_out(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    res = CliRunner().invoke(synth, ["--out", str(f / "sub"), "--scale", "tiny"])
    assert res.exit_code != 0 and str(f) in res.output
    assert len(res.output.strip().splitlines()) == 1
    res = CliRunner().invoke(synth, ["--out", str(f), "--scale", "tiny"])
    assert res.exit_code != 0 and "not a directory" in res.output
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):  # running as root: permissions are not enforced
            pytest.skip("root ignores directory permissions")
        res = CliRunner().invoke(synth, ["--out", str(ro / "d"), "--scale", "tiny"])
        assert res.exit_code != 0 and "not writable" in res.output
        assert list(ro.iterdir()) == []
    finally:
        ro.chmod(0o700)
    assert not _leftovers(tmp_path)
