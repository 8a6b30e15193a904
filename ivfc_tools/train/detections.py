"""Evaluation on 2D detections: DualPoseNet / SPD segmentation results -> network inputs -> NOCS results pkls.

Detection files (one per frame, as GIVEPose ``evaluation/load_data_eval.py`` reads them from
``<root>/detection_dualposenet/data/segmentation_results/{REAL275,CAMERA25}/``): ``results_test_<scene>_<id>.pkl``
(REAL275) or ``results_val_<scene>_<id>.pkl`` (CAMERA25); a dict with (N detections)

* ``pred_class_ids`` (N,) int, NOCS class ids 1..6
* ``pred_bboxes`` (N, 4) int, [y1, x1, y2, x2] (x2, y2 exclusive)
* ``pred_scores`` (N,) float
* ``pred_masks`` (H, W, N) bool

Wild6D has no released detections: GIVEPose ``evaluation/load_data_eval_wild.py`` uses each annotated object's
mask, its tight box and score 1, which :func:`mask_detections` builds (a ``--detections`` folder of
``results_test_<frame path, '/' -> '_'>.pkl`` files may be given instead).

Crop (as the reference at test time): centre = box centre, side = 1.5 max(w, h) clipped to max(H, W), nearest
resampling of the RGB to the network's input size (continuous pixel convention of ``ivfc_tools/crop.py``).
A detection whose class has no mean size in the checkpoint (no IVFC prior was trained for it), an empty mask or a
degenerate box (w or h <= 0, or no overlap with the image) is skipped and counted, never fatal.

The network is scale-agnostic; the results pkls carry ``pred_RTs = [s R | s (t/s)]`` with the GT metric scale s of
the same-class GT whose 2D box overlaps the detection most (a detection overlapping none: the frame's median GT s),
so the absolute metrics are "GT scale" ones; the scale-agnostic metrics do not depend on s.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .. import conventions as cv
from ..crop import CropBox, crop_box, crop_nearest
from ..errors import IvfcError
from .data import BBOX_PAD, IMAGENET_MEAN, IMAGENET_STD
from .results import load_pickle

SKIP_REASONS = ("no_prior", "empty_mask", "degenerate_box")


class DetectionError(IvfcError, ValueError):
    """A detections file that is missing, unreadable or not in the segmentation-results format (names the file)."""


def validate_detections(d, path, image_hw: tuple[int, int]) -> dict:
    """Normalized copy of a detections dict (shapes of the module docstring); DetectionError naming ``path``."""
    if not isinstance(d, dict):
        raise DetectionError(f"{path}: expected a dict, got {type(d).__name__}")
    missing = [k for k in ("pred_class_ids", "pred_bboxes", "pred_scores", "pred_masks") if k not in d]
    if missing:
        raise DetectionError(f"{path}: missing field(s) {', '.join(missing)}")
    try:
        ids = np.asarray(d["pred_class_ids"], dtype=np.int64).reshape(-1)
        n = len(ids)
        boxes = np.asarray(d["pred_bboxes"], dtype=np.float64).reshape(n, 4)
        scores = np.asarray(d["pred_scores"], dtype=np.float64).reshape(n)
        masks = np.asarray(d["pred_masks"])
    except (TypeError, ValueError) as exc:
        raise DetectionError(f"{path}: fields do not have N entries each ({exc})") from None
    H, W = image_hw
    if n and masks.shape != (H, W, n):
        raise DetectionError(f"{path}: pred_masks has shape {masks.shape}, expected ({H}, {W}, {n})")
    if not (np.all(np.isfinite(boxes)) and np.all(np.isfinite(scores))):
        raise DetectionError(f"{path}: non-finite boxes or scores")
    return {"pred_class_ids": ids, "pred_bboxes": boxes, "pred_scores": scores,
            "pred_masks": masks.astype(bool) if n else np.zeros((H, W, 0), bool)}


def read_detections(path, image_hw: tuple[int, int]) -> dict:
    path = Path(path)
    if not path.is_file():
        raise DetectionError(f"{path}: missing detections file")
    return validate_detections(load_pickle(path, DetectionError), path, image_hw)


def mask_detections(frame) -> dict:
    """Detections dict of a frame from its annotated instances: instance mask, tight box, score 1 (Wild6D)."""
    from ..datasets.io import read_mask

    ids = read_mask(frame.mask_path, frame.mask_kind)
    inst = sorted(frame.instances, key=lambda i: i.index)
    n = len(inst)
    return {"pred_class_ids": np.array([i.class_id for i in inst], dtype=np.int64).reshape(n),
            "pred_bboxes": np.array([cv.bbox_xyxy_to_yxyx(i.bbox_xyxy) for i in inst], np.float64).reshape(n, 4),
            "pred_scores": np.ones(n),
            "pred_masks": np.stack([ids == i.instance_id for i in inst], -1) if n else np.zeros((*ids.shape, 0), bool)}


def eval_crop(bbox_yxyx, image_hw: tuple[int, int]) -> CropBox | None:
    """The reference's test crop of a detection box, or None for a degenerate box."""
    y1, x1, y2, x2 = (float(v) for v in bbox_yxyx)
    H, W = image_hw
    if x2 <= x1 or y2 <= y1 or x2 <= 0 or y2 <= 0 or x1 >= W or y1 >= H:
        return None
    box = crop_box((x1, y1, x2, y2), BBOX_PAD)
    side = min(box.side, float(max(H, W)))
    return CropBox((x1 + x2) / 2 - side / 2, (y1 + y2) / 2 - side / 2, side)


_MEAN = np.asarray(IMAGENET_MEAN, dtype=np.float32)
_STD = np.asarray(IMAGENET_STD, dtype=np.float32)


def network_input(rgb: np.ndarray, box: CropBox, K: np.ndarray, class_id: int, mean_size, input_size: int,
                  map_size: int) -> dict:
    """One detection's network inputs (the keys the model reads at inference), as ``train.data.make_sample``
    builds them: normalized RGB (3, S, S), coord2d (2, M, M) of the full image in [-1, 1], crop centre/side, K."""
    H, W = rgb.shape[:2]
    crop = crop_nearest(rgb, box, input_size).astype(np.float32) / 255.0
    crop = ((crop - _MEAN) / _STD).transpose(2, 0, 1)
    xs, ys = box.source_coords(map_size)
    xx, yy = np.meshgrid(xs, ys)
    coord2d = np.stack([2 * xx / W - 1, 2 * yy / H - 1]).astype(np.float32)
    centre = np.array([box.x0 + box.side / 2, box.y0 + box.side / 2], dtype=np.float32)
    return {"rgb": torch.from_numpy(np.ascontiguousarray(crop)), "coord2d": torch.from_numpy(coord2d),
            "class_id": torch.tensor(int(class_id)), "mean_size": torch.tensor(mean_size, dtype=torch.float32),
            "K": torch.from_numpy(np.asarray(K, dtype=np.float32)), "crop_center": torch.from_numpy(centre),
            "crop_size": torch.tensor(box.side, dtype=torch.float32)}


def _box_iou(a, b) -> float:
    """IoU of two [y1, x1, y2, x2] boxes."""
    h = min(a[2], b[2]) - max(a[0], b[0])
    w = min(a[3], b[3]) - max(a[1], b[1])
    inter = max(h, 0) * max(w, 0)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def gt_fields(frame) -> dict:
    """NOCS results GT fields of a dataset frame (label order)."""
    inst = sorted(frame.instances, key=lambda i: i.index)
    n = len(inst)
    return {
        "gt_class_ids": np.array([i.class_id for i in inst], dtype=np.int64).reshape(n),
        "gt_bboxes": np.array([cv.bbox_xyxy_to_yxyx(i.bbox_xyxy) for i in inst], dtype=np.int64).reshape(n, 4),
        "gt_RTs": np.array([cv.sRT_matrix(i.s, i.R, i.t) for i in inst], dtype=np.float64).reshape(n, 4, 4),
        "gt_scales": np.array([i.size for i in inst], dtype=np.float64).reshape(n, 3),
        "gt_handle_visibility": np.array([int(bool(i.handle_visible)) for i in inst], dtype=np.int64).reshape(n),
    }


def gt_scale_for(det_box, class_id: int, gts: dict) -> float:
    """Metric scale for a detection's results pose: s of the same-class GT of highest 2D IoU, else the median."""
    s_all = np.cbrt(np.linalg.det(gts["gt_RTs"][:, :3, :3])) if len(gts["gt_RTs"]) else np.ones(1)
    best, s = 0.0, float(np.median(s_all))
    for j in np.flatnonzero(gts["gt_class_ids"] == class_id):
        iou = _box_iou(det_box, gts["gt_bboxes"][j])
        if iou > best:
            best, s = iou, float(s_all[j])
    return s


def frame_inputs(frame, rgb: np.ndarray, dets: dict, mean_sizes: dict, input_size: int, map_size: int,
                 skipped: dict) -> tuple[list[int], list[dict]]:
    """Indices of the usable detections of a frame and their network inputs; ``skipped[reason]`` counts the rest."""
    keep, inputs = [], []
    H, W = rgb.shape[:2]
    for j, cid in enumerate(dets["pred_class_ids"]):
        if int(cid) not in mean_sizes:
            skipped["no_prior"] += 1
            continue
        box = eval_crop(dets["pred_bboxes"][j], (H, W))
        if box is None:
            skipped["degenerate_box"] += 1
            continue
        if not dets["pred_masks"][:, :, j].any():
            skipped["empty_mask"] += 1
            continue
        keep.append(j)
        inputs.append(network_input(rgb, box, frame.K, int(cid), mean_sizes[int(cid)], input_size, map_size))
    return keep, inputs


def result_dict(frame, dets: dict, keep: list[int], R: np.ndarray, t_over_s: np.ndarray, size: np.ndarray) -> dict:
    """NOCS results dict of a frame: GT from the dataset, the kept detections with their predicted poses."""
    gts = gt_fields(frame)
    ids = dets["pred_class_ids"][keep]
    boxes = dets["pred_bboxes"][keep]
    RTs = []
    for k, j in enumerate(keep):
        s = gt_scale_for(dets["pred_bboxes"][j], int(dets["pred_class_ids"][j]), gts)
        RTs.append(cv.sRT_matrix(s, R[k], s * t_over_s[k]))
    m = len(keep)
    return {"image_path": f"{frame.dataset}/{frame.split}/{frame.frame}", **gts,
            "pred_class_ids": ids.astype(np.int64), "pred_bboxes": np.round(boxes).astype(np.int64).reshape(m, 4),
            "pred_scores": dets["pred_scores"][keep], "pred_RTs": np.array(RTs, dtype=np.float64).reshape(m, 4, 4),
            "pred_scales": np.asarray(size, dtype=np.float64).reshape(m, 3)}
