"""`ivfc datasets labels --derive --executor ray` on a local 2-CPU Ray: the same label files as the local run."""
from pathlib import Path

import pytest
from click.testing import CliRunner

from ivfc_tools.datasets.cli import datasets as datasets_cli
from ivfc_tools.fsutil import file_sha256

from helpers import datasets_fixtures as F

ray = pytest.importorskip("ray")


def _tree(out):
    return {p.relative_to(out).as_posix(): file_sha256(p) for p in sorted(out.rglob("*_label.pkl"))}


@pytest.mark.slow
def test_ray_derived_labels_equal_local(tmp_path):
    root = F.copy_root(tmp_path / "data")
    for p in root.rglob("*_label.pkl"):
        p.unlink()
    args = ["labels", "--dataset", "camera25", "--root", str(root), "--split", "train", "--derive"]
    runner = CliRunner()
    local = tmp_path / "local"
    r = runner.invoke(datasets_cli, [*args, "--out", str(local)])
    assert r.exit_code == 0 and "written 3" in r.output, r.output
    repo = Path(__file__).resolve().parents[1]
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False,
             runtime_env={"env_vars": {"PYTHONPATH": str(repo)}})
    try:
        remote = tmp_path / "ray"
        r = runner.invoke(datasets_cli, [*args, "--out", str(remote), "--executor", "ray"])
        assert r.exit_code == 0 and "written 3" in r.output, r.output
        r = runner.invoke(datasets_cli, [*args, "--out", str(remote), "--executor", "ray"])
        assert r.exit_code == 0 and "resumed 3" in r.output, r.output
    finally:
        ray.shutdown()
    assert len(_tree(local)) == 3 and _tree(remote) == _tree(local)
    mode = 0o666 & ~_umask()
    assert all(p.stat().st_mode & 0o777 == mode for p in remote.rglob("*_label.pkl"))


def _umask():
    import os

    m = os.umask(0)
    os.umask(m)
    return m
