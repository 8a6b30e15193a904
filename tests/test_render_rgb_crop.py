"""The stored RGB crop: the source's own pixels when its pixel square fits ``rgb_size``, resampled down otherwise,
and the trainer's input crop taken from it equals OpenCV's crop of the original frame (GIVEPose crops the frame)."""
import json
import math

import cv2
import numpy as np
import pytest
import torch

from ivfc_tools import conventions as cv
from ivfc_tools.crop import CropBox, crop_bilinear, crop_bilinear_reference, crop_box, crop_rgb, crop_window, pixel_box
from ivfc_tools.datasets.io import read_color
from ivfc_tools.render.maps import MapParams
from ivfc_tools.shards.sample import CropMeta, SampleMeta
from ivfc_tools.shards.writer import ShardWriter, encode_sample
from ivfc_tools.train import data as D

from helpers.render_fixtures import make_scenes, render_in_process

torch.set_num_threads(1)


def _cv2_crop(img: np.ndarray, center, side: float, n: int) -> np.ndarray:
    """OpenCV's bilinear crop of the frame itself: square (centre, side) source px -> n x n, black outside."""
    sc = n / side
    x0, y0 = center[0] - side / 2, center[1] - side / 2
    M = np.array([[1 / sc, 0, x0 + 0.5 / sc - 0.5], [0, 1 / sc, y0 + 0.5 / sc - 0.5]])
    return cv2.warpAffine(img, M, (n, n), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))


def _trainer_crop(stored: np.ndarray, K_rgb: np.ndarray, K: np.ndarray, center, side: float, n: int) -> np.ndarray:
    """The trainer's RGB input (train.data.make_sample's resampling, before colour augmentation), as uint8."""
    t = torch.from_numpy(np.ascontiguousarray(stored.transpose(2, 0, 1))).float() / 255.0
    out = D._resample(t, D._crop_grid(np.asarray(center, float), side, n), D._affine(K_rgb, K), "bilinear")
    return (out.numpy().transpose(1, 2, 0) * 255.0).round().astype(np.uint8)


def test_pixel_box_is_the_smallest_whole_pixel_square_holding_the_box():
    rng = np.random.default_rng(0)
    for _ in range(200):
        box = CropBox(float(rng.uniform(-50, 600)), float(rng.uniform(-50, 400)), float(rng.uniform(1, 300)))
        pb = pixel_box(box)
        assert pb.x0 == math.floor(pb.x0) and pb.y0 == math.floor(pb.y0) and pb.side == math.floor(pb.side)
        assert pb.x0 <= box.x0 and pb.y0 <= box.y0
        assert pb.x0 + pb.side >= box.x0 + box.side and pb.y0 + pb.side >= box.y0 + box.side
        assert pb.x0 > box.x0 - 1 and pb.y0 > box.y0 - 1 and pb.side <= math.ceil(box.side) + 1
    assert pixel_box(CropBox(3.0, 4.0, 10.0)) == CropBox(3.0, 4.0, 10.0)


def test_crop_window_is_the_frame_pixels_with_black_outside():
    """At scale 1 on whole pixels the bilinear reference samples pixel centres: the window equals it exactly,
    inside the image and leaving it on every side."""
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (60, 80, 3)).astype(np.uint8)
    for x0, y0, n in ((10, 5, 20), (-7, -3, 15), (70, 50, 25), (-10, -10, 100), (90, 0, 5)):
        box = CropBox(float(x0), float(y0), float(n))
        w = crop_window(img, box)
        assert w.shape == (n, n, 3)
        np.testing.assert_array_equal(w, crop_bilinear_reference(img, box, n))
    with pytest.raises(ValueError, match="pixel-aligned"):
        crop_window(img, CropBox(0.5, 0.0, 10.0))


def test_crop_rgb_native_when_it_fits_else_resampled_down():
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (120, 160, 3)).astype(np.uint8)
    box = crop_box((40.3, 30.6, 70.1, 52.2), 2.5)  # side 74.5 px
    rgb, grid = crop_rgb(img, box, 128)
    assert grid == pixel_box(box) and rgb.shape == (int(grid.side),) * 2 + (3,) and grid.side <= 128
    x0, y0, n = int(grid.x0), int(grid.y0), int(grid.side)
    np.testing.assert_array_equal(rgb, img[y0:y0 + n, x0:x0 + n])
    rgb, grid = crop_rgb(img, box, 64)  # the pixel square (76 px) is wider than 64: resampled over the box itself
    assert grid == box and rgb.shape == (64, 64, 3)
    np.testing.assert_array_equal(rgb, crop_bilinear(img, box, 64))


def test_trainer_crop_of_a_native_crop_equals_opencv_crop_of_the_frame():
    """Random boxes (inside the image and over its edges) and GIVEPose's DZI crops of them: the trainer's 256 px
    input from the stored native crop (through K_rgb) equals OpenCV's crop of the original frame with the same
    square, to interpolation rounding (OpenCV's 1/32 px fixed point)."""
    rng = np.random.default_rng(3)
    H, W = 480, 640
    img = cv2.GaussianBlur(rng.integers(0, 256, (H, W, 3)).astype(np.uint8), (0, 0), 1.5)  # textured, not noise
    K = np.array([[577.5, 0, 319.5], [0, 577.5, 239.5], [0, 0, 1.0]])
    diffs = []
    for k in range(40):
        w, h = rng.uniform(20, 200), rng.uniform(20, 200)
        x1, y1 = rng.uniform(-0.3 * w, W - 0.7 * w), rng.uniform(-0.3 * h, H - 0.7 * h)
        bbox = (x1, y1, x1 + w, y1 + h)
        box = crop_box(bbox, 2.5)
        stored, grid = crop_rgb(img, box, 576)
        assert grid.side <= 576 and stored.shape[0] == grid.side
        for c, side in [D.dzi_crop(bbox, None)] + [D.dzi_crop(bbox, np.random.default_rng([k, j])) for j in range(3)]:
            d = np.abs(_trainer_crop(stored, grid.K(K, stored.shape[0]), K, c, side, 256).astype(int)
                       - _cv2_crop(img, c, side, 256).astype(int))
            diffs.append(d.mean())
            assert d.max() <= 2, (k, d.max())
    assert np.mean(diffs) < 0.1


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    return make_scenes(tmp_path_factory.mktemp("rgbcrop"), n_frames=2, per_frame=3, seed=5, width=640, height=480)


def _render(frames, params):
    """[(frame, its colour image, Sample)] of every instance (helpers.render_fixtures.render_in_process)."""
    colors = {f.frame: read_color(f.color_path) for f in frames}
    return [(f, colors[f.frame], smp) for f, _, smp in render_in_process("raycast", frames, params)]


def test_rendered_samples_record_their_rgb_crop_and_the_trainer_reads_it(scenes, tmp_path):
    """rgb_size 1024 (every crop native) and 48 (every crop resampled): the JSON records the RGB's square and
    camera (a point projects to the same stored pixel through K_rgb as through K and the square); the maps do not
    depend on it; through a shard and ShardDataset (eval crop, 256 px) the input equals OpenCV's crop of the frame
    for native crops."""
    X = np.array([[0.02, -0.03, 0.6], [-0.05, 0.04, 0.8]])
    native = _render(scenes, MapParams(map_size=32, rgb_size=1024))
    small = _render(scenes, MapParams(map_size=32, rgb_size=48))
    for (f, color, a), (_, _, b) in zip(native, small):
        for smp, is_native in ((a, True), (b, False)):
            crop = smp.meta.crop
            rx1, ry1, rx2, ry2 = crop.rgb_box
            n = smp.rgb.shape[0]
            assert smp.rgb.shape == (n, n, 3) and crop.rgb_size == n and np.isclose(rx2 - rx1, ry2 - ry1)
            np.testing.assert_allclose(cv.project(X, crop.K_rgb),
                                       (cv.project(X, f.K) - [rx1, ry1]) * n / (rx2 - rx1))
            if is_native:
                assert n == rx2 - rx1 <= 1024 and crop.rgb_box != crop.box_xyxy
                np.testing.assert_array_equal(smp.rgb, crop_window(color, CropBox(rx1, ry1, n)))
            else:
                assert n == 48 and crop.rgb_box == crop.box_xyxy
            d = json.loads(smp.meta.to_json())["crop"]
            assert d["rgb_box_xyxy"] == list(crop.rgb_box) and d["rgb_size"] == n
            back = SampleMeta.from_json(smp.meta.to_json()).crop
            assert back.rgb_box == crop.rgb_box and np.array_equal(back.K_rgb, crop.K_rgb)
        assert a.meta.crop.box_xyxy == b.meta.crop.box_xyxy
        for name in a.channels:
            np.testing.assert_array_equal(a.channels[name], b.channels[name])
    # a shard of native crops, read by the trainer
    w = ShardWriter(tmp_path / "s.tar")
    for _, _, smp in sorted(native, key=lambda r: r[2].key):
        w.add(smp.key, encode_sample(smp, False))
    w.close()
    ds = D.ShardDataset(str(tmp_path / "s.tar"), input_size=256, train=False, per_image=False)
    frames = {smp.key: (f, color) for f, color, smp in native}
    n = 0
    for s in ds:
        f, color = frames[s["key"]]
        got = (s["rgb"] * torch.tensor(D.IMAGENET_STD).view(3, 1, 1) + torch.tensor(D.IMAGENET_MEAN).view(3, 1, 1))
        got = (got.numpy().transpose(1, 2, 0) * 255).round().astype(int)
        ref = _cv2_crop(color, s["crop_center"].double().numpy(), float(s["crop_size"]), 256).astype(int)
        assert np.abs(got - ref).max() <= 2 and np.abs(got - ref).mean() < 0.1
        n += 1
    assert n == len(native) == 6


def test_old_shards_without_the_rgb_box_read_as_the_map_box():
    meta = {"box_xyxy": [1.0, 2.0, 11.0, 12.0], "map_size": 8, "rgb_size": 16, "K_map": np.eye(3).tolist(),
            "K_rgb": np.eye(3).tolist()}
    c = CropMeta.from_dict(meta)
    assert c.rgb_box == (1.0, 2.0, 11.0, 12.0) and c.to_dict()["rgb_box_xyxy"] == [1.0, 2.0, 11.0, 12.0]
    with pytest.raises(ValueError, match="rgb_box_xyxy"):
        CropMeta.from_dict({**meta, "rgb_box_xyxy": [1.0, 2.0]})


def test_preview_shows_the_rgb_over_the_maps_box():
    """The contact sheet's RGB panel of a crop stored at the frame's pixels covers the maps' box (crop.box_xyxy):
    it equals Pillow's crop of the frame itself over that box (a steep gradient: 1.25 grey levels per px)."""
    from types import SimpleNamespace

    from PIL import Image

    from ivfc_tools.render.preview import rgb_panel

    yy, xx = np.mgrid[0:200, 0:200]
    frame = np.repeat(np.clip(1.25 * xx + 0.6 * yy, 0, 255).round().astype(np.uint8)[..., None], 3, axis=2)
    for bbox in ((60.3, 70.6, 90.1, 101.2), (100.7, 90.1, 141.9, 109.4)):  # boxes inside the frame
        box = crop_box(bbox, 2.5)
        stored, grid = crop_rgb(frame, box, 576)
        assert grid != box
        meta = SimpleNamespace(crop=CropMeta(box.xyxy, 8, stored.shape[0], np.eye(3), np.eye(3), grid.xyxy))
        got = np.asarray(rgb_panel(stored, meta, side=64)).astype(int)
        a = box.side / 64
        ref = np.asarray(Image.fromarray(frame).transform((64, 64), Image.AFFINE, (a, 0, box.x0, 0, a, box.y0),
                                                          resample=Image.BILINEAR)).astype(int)
        d = np.abs(got - ref)
        assert d.max() <= 1 and d.mean() < 0.05, (d.max(), d.mean())
