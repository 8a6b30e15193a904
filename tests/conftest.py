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
