"""Session-wide fixtures: expensive inputs that several test modules read (never modify: copy first)."""
from __future__ import annotations

from pathlib import Path

import pytest

SYNTH_TINY_SEED = 3


@pytest.fixture(scope="session")
def synth_tiny(tmp_path_factory) -> Path:
    """`ivfc synth --scale tiny --seed 3` output (every layout), written once per test session. Read-only."""
    from click.testing import CliRunner

    from ivfc_tools.synth.cli import synth

    out = tmp_path_factory.mktemp("synth_tiny") / "d"
    res = CliRunner().invoke(synth, ["--out", str(out), "--scale", "tiny", "--seed", str(SYNTH_TINY_SEED)])
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture(scope="session")
def render_shards(tmp_path_factory) -> str:
    """Shards written by ``run_render`` (raycast, 64² maps, 128² RGB) of 3 exactly known 640×480 frames
    (helpers.render_fixtures.make_scenes): the real render→train handover. A glob of the tars. Read-only."""
    from helpers.render_fixtures import make_scenes
    from ivfc_tools.render.config import RenderConfig
    from ivfc_tools.render.maps import MapParams
    from ivfc_tools.render.run import run_render

    root = tmp_path_factory.mktemp("render_shards")
    frames = make_scenes(root / "data", n_frames=3, per_frame=3, seed=11, width=640, height=480)
    cfg = RenderConfig(dataset="real275", split="test", root=str(root / "data"), priors=root / "data" / "PRIORS",
                       out=root / "shards", params=MapParams(map_size=64, rgb_size=128), progress=False,
                       backend="raycast", shard_size=4)
    res = run_render(frames, cfg)
    assert res.samples == sum(len(f.instances) for f in frames) > 0
    return str(root / "shards" / "*.tar")
