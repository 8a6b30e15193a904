"""``ivfc export --format givepose`` of mugs: what GIVEPose's loader decodes is the map in the label frame, and
every label index gets its PNG or the export fails naming the instance."""
import copy

import numpy as np
import pytest

from ivfc_tools.datasets.base import Skip
from ivfc_tools.datasets.labels import apply_mug_meta
from ivfc_tools.render.export import ExportError, export_givepose, export_png_path, missing_labels
from ivfc_tools.render.maps import MapParams
from ivfc_tools.render.worker import Worker

from helpers.render_fixtures import fixture_consensus, make_scenes

SHIFT, SCALE = np.array([0.06, -0.02, 0.01]), 0.85        # an SPD mug_meta entry [T0, s0]


@pytest.fixture(scope="module")
def mug_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("mugs")
    frames = make_scenes(root, n_frames=3, per_frame=3, seed=4)
    mugs = [(f, i) for f in frames for i in f.instances if i.category == "mug"]
    assert len(mugs) >= 2
    # the label frame of SPD's released labels: mugs re-centred by mug_meta, p' = s0 (p + T0); the consensus
    # used with such poses lives in that frame too (``build-prior --mug-frame spd``)
    for f in frames:
        for inst in f.instances:
            if inst.category == "mug":
                inst.s, inst.R, inst.t = apply_mug_meta(inst.s, inst.R, inst.t, SHIFT, SCALE)
                inst.mug_shift, inst.mug_scale = SHIFT, SCALE
    spd = fixture_consensus()["mug"].copy()
    spd.vertices = SCALE * (spd.vertices + SHIFT)
    spd.export(root / "PRIORS" / "mug" / "consensus.obj")
    return root, frames, spd


def test_coord_png_channels_pinned_by_a_hand_made_pixel(tmp_path):
    """A file pixel R, G, B = 204, 51, 102 is, by GIVEPose's cv2 rule, NOCS (0.3, -0.3, 0.1); our encoder writes
    exactly that pixel for that point and our decoder reads it back."""
    from PIL import Image

    from ivfc_tools import conventions as cv

    from helpers.independent import read_like_givepose

    p = tmp_path / "one_coor_0.png"
    Image.fromarray(np.array([[[204, 51, 102]]], np.uint8)).save(p)        # file order R, G, B
    got, fg, _ = read_like_givepose(p)
    assert fg[0, 0] and np.allclose(got[0, 0], [0.3, -0.3, 0.1], atol=1e-6)
    point = np.array([[[0.3, -0.3, 0.1]]])
    np.testing.assert_array_equal(cv.encode_coord(point, np.ones((1, 1), bool)), [[[204, 51, 102]]])
    np.testing.assert_allclose(cv.decode_coord(np.asarray(Image.open(p))), point, atol=1e-6)


def test_mug_export_round_trips_through_the_official_decoding(mug_scene, tmp_path):
    """cv2-read + GIVEPose's decoding + its mug step s0 (c + T0) gives trimesh's ray cast of the mug in the label
    frame (independent of the backend that rendered the PNG)."""
    from helpers.independent import assert_export_png_exact

    root, frames, spd = mug_scene
    w = Worker("raycast", MapParams(map_size=16), root / "PRIORS")
    written = export_givepose(frames, root, w, tmp_path / "gp", ("ivfc",), progress=False)
    assert len(written) == sum(len(f.instances) for f in frames)
    n_mugs = 0
    for f in frames:
        for inst in f.instances:
            if inst.category != "mug":
                continue
            n_mugs += 1
            assert_export_png_exact(export_png_path(tmp_path / "gp", f, root, inst.index, "ivfc"), spd, inst.s,
                                    inst.R, inst.t, f.K, f.width, f.height,
                                    post=lambda c: SCALE * (c + SHIFT.astype(np.float32)), scale=SCALE)
    assert n_mugs >= 2


def test_every_label_index_gets_a_png_or_the_export_fails(mug_scene, tmp_path):
    root, frames, _ = mug_scene
    w = Worker("raycast", MapParams(map_size=16), root / "PRIORS")
    gap = copy.deepcopy(frames[:1])
    dropped = gap[0].instances.pop(0)
    with pytest.raises(ExportError, match=rf"{gap[0].frame} label index {dropped.index}: dropped"):
        export_givepose(gap + frames[1:], root, w, tmp_path / "a", ("ivfc",), progress=False)
    assert not (tmp_path / "a").exists()                     # checked before anything is written
    f = frames[1]
    skips = [Skip(f"{f.mask_path}#9", "mug mug_x not in mug_meta"),
             Skip(f"{f.mask_path}#8", "instance in 0000_meta.txt not visible in the mask", "filter")]
    assert missing_labels(frames, skips) == [f"{f.frame} instance 9: mug mug_x not in mug_meta"]
    with pytest.raises(ExportError, match="instance 9: mug mug_x not in mug_meta"):
        export_givepose(frames, root, w, tmp_path / "b", ("ivfc",), progress=False, reader_skipped=skips)
    nomodel = copy.deepcopy(frames)
    nomodel[0].instances[0].model_path, nomodel[0].instances[0].model_kind = None, "none"
    with pytest.raises(ExportError, match=rf"{nomodel[0].frame} instance {nomodel[0].instances[0].instance_id}: "
                                          "no NOCS map"):
        export_givepose(nomodel, root, w, tmp_path / "c", ("ivfc", "nocs"), progress=False)
