"""``ivfc export --workers N``: the same files for any N, and errors found in worker processes stay one line."""
import json

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner
from PIL import Image

from ivfc_tools import conventions as cv
from ivfc_tools.render.export import ExportError, export_givepose, export_png_path, export_workers

from helpers.hostile import fails_with_one_line
from helpers.render_fixtures import make_scenes, write_priors


@pytest.fixture(scope="module")
def synth(synth_tiny, tmp_path_factory):
    """(REAL275 root of the session's ``ivfc synth --scale tiny`` data (read-only), priors of its categories)."""
    data = next(p for p in [synth_tiny, *sorted(synth_tiny.glob("*"))] if (p / "Real").is_dir())
    return data, write_priors(tmp_path_factory.mktemp("priors") / "PRIORS", cv.CATEGORIES)


def _args(data, priors, out, workers, maps="ivfc,nocs,ball"):
    return ["export", "--dataset", "real275", "--root", data, "--split", "test", "--priors", priors, "--out", out,
            "--maps", maps, "--workers", str(workers), "--quiet"]


def _tree(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_one_and_two_workers_write_byte_identical_trees(synth, tmp_path):
    from ivfc_tools.cli import main
    from ivfc_tools.datasets import open_dataset

    data, priors = synth
    frames = list(open_dataset("real275", data, "test").frames())
    n_inst = sum(len(f.instances) for f in frames)
    assert len(frames) >= 2 and n_inst >= 2                     # two workers really share the frames
    trees = {}
    for n in (1, 2):
        r = CliRunner().invoke(main, [str(a) for a in _args(data, priors, tmp_path / f"w{n}", n)])
        assert r.exit_code == 0, r.output
        trees[n] = _tree(tmp_path / f"w{n}")
    assert trees[1].keys() == trees[2].keys()
    assert [k for k in trees[1] if trees[1][k] != trees[2][k]] == []
    pngs = [k for k in trees[1] if k.endswith(".png")]
    assert len(pngs) == 3 * n_inst and set(trees[1]) == {*pngs, "export.json"}
    expect = {export_png_path(tmp_path / "w1", f, data, i.index, m).relative_to(tmp_path / "w1").as_posix()
              for f in frames for i in f.instances for m in ("ivfc", "nocs", "ball")}
    assert set(pngs) == expect                                  # every label index of every frame, every map
    rec = json.loads(trees[2]["export.json"])
    assert rec["pngs"] == rec["planned"] == 3 * n_inst and rec["failed"] is None and rec["skipped"] == []


@pytest.fixture()
def scenes(tmp_path):
    """3 exactly known frames (helpers.render_fixtures) in a folder of this test's own (its models may be broken)."""
    frames = make_scenes(tmp_path / "data", n_frames=3, per_frame=3, seed=5)
    return tmp_path / "data", frames


def test_in_process_and_worker_processes_give_the_same_pngs(scenes, tmp_path):
    root, frames = scenes
    got = {}
    for n in (1, 2):
        with export_workers(n, "raycast", root / "PRIORS") as w:
            written = export_givepose(frames, root, w, tmp_path / f"o{n}", ("ivfc", "nocs"), progress=False)
        assert written == [export_png_path(tmp_path / f"o{n}", f, root, i.index, m)
                           for f in frames for i in f.instances for m in ("ivfc", "nocs")]  # frame order
        got[n] = _tree(tmp_path / f"o{n}")
    assert got[1] == got[2] and len(got[1]) == 2 * sum(len(f.instances) for f in frames)
    # not all empty: each PNG holds its object
    assert all(np.asarray(Image.open(tmp_path / "o2" / k))[..., 0].any() for k in got[2])


def test_a_model_broken_for_the_workers_fails_in_one_line_before_writing(scenes, tmp_path):
    """The NOCS models are loaded (and checked) in the worker processes: a broken one fails the export naming the
    file, as in one process, and nothing is written."""
    root, frames = scenes
    inst = frames[1].instances[0]
    trimesh.Trimesh(vertices=np.zeros((3, 3)), faces=np.zeros((0, 3), int)).export(inst.model_path)
    msgs = {}
    for n in (1, 2):
        with export_workers(n, "raycast", root / "PRIORS") as w, pytest.raises(ExportError) as e:
            export_givepose(frames, root, w, tmp_path / f"o{n}", ("ivfc", "nocs"), progress=False)
        msgs[n] = str(e.value)
        assert not (tmp_path / f"o{n}").exists()
    assert msgs[1] == msgs[2] and "\n" not in msgs[2]
    assert f"{frames[1].frame} instance {inst.instance_id}: no NOCS map ({inst.model_path}" in msgs[2]


def test_a_write_error_with_two_workers_is_one_line_naming_the_file(synth, tmp_path):
    data, priors = synth
    lines = {}
    for n in (1, 2):
        out = tmp_path / f"w{n}"
        (out / "IVFC" / "Real").mkdir(parents=True)
        (out / "IVFC" / "Real" / "test").write_text("a file where the export needs a folder")
        lines[n] = fails_with_one_line(_args(data, priors, out, n, maps="ivfc"), out / "IVFC" / "Real" / "test")
        assert not list(out.rglob("*.png")) and not list(out.rglob("*.tmp"))
    assert lines[1].replace("/w1/", "/w2/") == lines[2]
