"""Category-level pose metrics exactly as the NOCS / SPD / LaPose / GIVEPose evaluators compute them.

Semantics (NOCS ``utils.py``, GIVEPose / LaPose ``evaluation/eval_utils_cass.py``; where the public evaluators
differ, the choice is stated):

* 3D box: the 8 corners ``±scales/2`` in the NOCS frame, mapped to the camera by the 4x4 ``[sR | t]``.
  3D IoU = IoU of the two *camera-frame axis-aligned* boxes around those corners (what the NOCS code computes).
  NOCS/SPD took min/max over axis 0 of the (3, 8) corner array (a bug); GIVEPose/LaPose fixed it (axis 1, i.e.
  per coordinate). Default: the fix; ``nocs_axis_bug=True`` reproduces the old numbers.
* Symmetry: bottle/bowl/can, and a mug whose ground truth has ``handle_visibility == 0``, are y-symmetric:
  IoU = max over the prediction rotated about its own y axis by 2*pi*i/20, i = 0..19; rotation error = angle
  between the two y axes. Otherwise the geodesic angle of R_pred R_gt^T. R = sR / cbrt(det(sR)).
* Matching per image and class, predictions in descending score order (stable for ties), greedy as VOC/NOCS:
  each prediction takes the unmatched GT of highest IoU; a match needs IoU > threshold (strictly, as the code).
  Pose ("Pose_Only" in NOCS ``compute_degree_cm_mAP``): only predictions and GTs matched at IoU 0.1 take part;
  a prediction then takes the unmatched GT with the smallest (degree + shift) sum within both thresholds
  (error <= threshold). So a missed or extra detection lowers IoU AP but not pose AP (NOCS behaviour).
* AP: VOC all-point interpolation over all images of a class (precision envelope integrated over recall).
  Mean over the classes 1..6 that have at least one GT instance.
* Scale-agnostic pass: every [sR | t] is divided by its metric diagonal s * ||scales|| (= s for the unit-norm
  NOCS extents) and sizes are normalized to unit norm: t becomes t/s, shifts are in units of the diagonal (d).
  Absolute pass: as stored, shifts in cm.
"""
from __future__ import annotations

import numpy as np

from ivfc_tools.conventions import CATEGORIES, is_symmetric

N_SYM_ROTATIONS = 20
IOU_THRESHOLDS = np.round(np.linspace(0.0, 1.0, 101), 2)
"""IoU thresholds of the AP-vs-IoU curve (contains 0.1, the pose-matching threshold, exactly)."""
POSE_IOU_THRESHOLD = 0.1
DEGREE_THRESHOLDS = np.concatenate([np.arange(61, dtype=np.float64), [360.0]])
"""Rotation thresholds in degrees; 360 = no rotation limit."""
SHIFT_THRESHOLDS = {
    "scale_agnostic": np.concatenate([np.round(np.arange(51) * 0.01, 2), [np.inf]]),  # units of d
    "absolute": np.concatenate([np.arange(21) * 0.5, [np.inf]]),  # cm
}
SHIFT_UNITS = {"scale_agnostic": "d", "absolute": "cm"}

# key -> ("iou", threshold) or ("pose", degrees, shift); values reported in percent
METRIC_KEYS: dict[str, dict[str, tuple]] = {
    "scale_agnostic": {
        "NIoU25": ("iou", 0.25), "NIoU50": ("iou", 0.5), "NIoU75": ("iou", 0.75),
        "5deg_0.2d": ("pose", 5, 0.2), "10deg_0.2d": ("pose", 10, 0.2), "10deg_0.5d": ("pose", 10, 0.5),
        "0.2d": ("pose", 360, 0.2), "0.5d": ("pose", 360, 0.5), "10deg": ("pose", 10, np.inf),
    },
    "absolute": {
        "IoU25": ("iou", 0.25), "IoU50": ("iou", 0.5), "IoU75": ("iou", 0.75),
        "5deg2cm": ("pose", 5, 2), "5deg5cm": ("pose", 5, 5), "10deg5cm": ("pose", 10, 5),
        "10deg10cm": ("pose", 10, 10), "10cm": ("pose", 360, 10),
    },
}


# ------------------------------------------------------------------------------------------- geometry
_CORNER_SIGNS = np.array([[x, y, z] for x in (1, -1) for y in (1, -1) for z in (1, -1)], dtype=np.float64)


def box_corners(RT: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """Corners (..., 8, 3) of the NOCS boxes ``±scales/2`` (..., 3) mapped by RT (..., 4, 4) [sR | t] to the camera."""
    RT = np.asarray(RT, dtype=np.float64)
    p = _CORNER_SIGNS * (np.asarray(scales, dtype=np.float64)[..., None, :] / 2.0)
    return p @ np.swapaxes(RT[..., :3, :3], -1, -2) + RT[..., None, :3, 3]


def y_rotation(theta: float) -> np.ndarray:
    """(4, 4) rotation by ``theta`` radians about the object y axis (right-multiplies an object pose)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0.0, s, 0.0], [0.0, 1.0, 0.0, 0.0], [-s, 0.0, c, 0.0], [0.0, 0.0, 0.0, 1.0]])


_SYM_ROTATIONS = np.stack([y_rotation(2 * np.pi * i / N_SYM_ROTATIONS) for i in range(N_SYM_ROTATIONS)])


def aabb_iou(corners_1: np.ndarray, corners_2: np.ndarray, nocs_axis_bug: bool = False) -> np.ndarray:
    """IoU (...) of the axis-aligned boxes around corner sets (..., 8, 3) (broadcast), camera frame.

    ``nocs_axis_bug`` reproduces NOCS/SPD: min/max taken per corner over its 3 coordinates (axis 0 of (3, 8)).
    """
    axis = -1 if nocs_axis_bug else -2
    lo1, hi1 = corners_1.min(axis), corners_1.max(axis)
    lo2, hi2 = corners_2.min(axis), corners_2.max(axis)
    inter_ext = np.minimum(hi1, hi2) - np.maximum(lo1, lo2)
    inter = np.where(inter_ext.min(-1) < 0, 0.0, np.prod(inter_ext, -1))
    union = np.prod(hi1 - lo1, -1) + np.prod(hi2 - lo2, -1) - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def iou_matrix(pred_RTs, gt_RTs, pred_scales, gt_scales, symmetric, nocs_axis_bug: bool = False) -> np.ndarray:
    """3D IoU (P, G) of predictions (P, 4, 4)/(P, 3) and GTs (G, 4, 4)/(G, 3); symmetric (G,) bool GTs take the max
    over the prediction rotated about its own y axis by 2*pi*i/20 (NOCS ``compute_3d_iou_new``)."""
    pred_RTs = np.asarray(pred_RTs, dtype=np.float64).reshape(-1, 4, 4)
    gt_RTs = np.asarray(gt_RTs, dtype=np.float64).reshape(-1, 4, 4)
    pred_scales = np.asarray(pred_scales, dtype=np.float64).reshape(-1, 3)
    spun = box_corners(pred_RTs[:, None] @ _SYM_ROTATIONS, pred_scales[:, None])  # (P, 20, 8, 3)
    gt_c = box_corners(gt_RTs, np.asarray(gt_scales, dtype=np.float64).reshape(-1, 3))  # (G, 8, 3)
    iou = aabb_iou(spun[:, :, None], gt_c[None, None], nocs_axis_bug)  # (P, 20, G)
    return np.where(np.asarray(symmetric, dtype=bool)[None, :], iou.max(1), iou[:, 0])


def iou_3d(pred_RT, gt_RT, pred_scales, gt_scales, symmetric: bool, nocs_axis_bug: bool = False) -> float:
    """3D IoU in [0, 1] of one prediction and one GT box (see ``iou_matrix``)."""
    return float(iou_matrix(pred_RT, gt_RT, pred_scales, gt_scales, [symmetric], nocs_axis_bug)[0, 0])


def rotation_error_deg(pred_RT, gt_RT, symmetric: bool) -> float:
    """Rotation error (degrees) of two (4, 4) [sR | t]: angle between the y axes if ``symmetric``, else geodesic.

    The scale is removed first (R = sR / cbrt(det(sR))).
    """
    R1 = np.asarray(pred_RT, dtype=np.float64)[:3, :3]
    R2 = np.asarray(gt_RT, dtype=np.float64)[:3, :3]
    R1 = R1 / np.cbrt(np.linalg.det(R1))
    R2 = R2 / np.cbrt(np.linalg.det(R2))
    if symmetric:
        y1, y2 = R1[:, 1], R2[:, 1]
        cos = y1 @ y2 / (np.linalg.norm(y1) * np.linalg.norm(y2))
    else:
        cos = (np.trace(R1 @ R2.T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def translation_error(pred_RT, gt_RT) -> float:
    """||t_pred - t_gt|| in the units of the RTs (metres, or d in the scale-agnostic pass)."""
    d = np.asarray(pred_RT, dtype=np.float64)[:3, 3] - np.asarray(gt_RT, dtype=np.float64)[:3, 3]
    return float(np.linalg.norm(d))


def to_scale_agnostic(RTs: np.ndarray, scales: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n, 4, 4) [sR | t], (n, 3) extents -> [R | t/D], unit-norm extents, D = cbrt(det(sR)) * ||extents||."""
    RTs = np.asarray(RTs, dtype=np.float64).reshape(-1, 4, 4).copy()
    scales = np.asarray(scales, dtype=np.float64).reshape(-1, 3)
    norms = np.linalg.norm(scales, axis=1)
    if np.any(norms <= 0):
        raise ValueError("scale-agnostic evaluation needs non-zero extents")
    diag = np.cbrt(np.linalg.det(RTs[:, :3, :3])) * norms
    RTs[:, :3, :] /= diag[:, None, None]
    return RTs, scales / norms[:, None]


# ------------------------------------------------------------------------------------------- matching
def match_iou(overlaps: np.ndarray, thresholds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Greedy VOC/NOCS matching at every threshold.

    overlaps : (P, G) IoU, predictions already in descending score order. Returns pred_match (K, P) and
    gt_match (K, G): index of the matched GT / prediction, -1 if none. A pair matches if IoU > threshold.
    """
    P, G = overlaps.shape
    K = len(thresholds)
    pred_match = -np.ones((K, P), dtype=np.int64)
    gt_match = -np.ones((K, G), dtype=np.int64)
    for i in range(P):
        done = np.zeros(K, dtype=bool)
        for j in np.argsort(-overlaps[i], kind="stable"):
            avail = ~done & (gt_match[:, j] < 0)
            iou = overlaps[i, j]
            done |= avail & (iou < thresholds)
            hit = avail & (iou > thresholds)
            gt_match[hit, j] = i
            pred_match[hit, i] = j
            done |= hit
    return pred_match, gt_match


def match_pose(deg: np.ndarray, shift: np.ndarray, deg_thr: np.ndarray, shift_thr: np.ndarray,
               sort_key: np.ndarray | None = None) -> np.ndarray:
    """Greedy NOCS pose matching on a (D, T) threshold grid.

    deg, shift : (P, G) errors, predictions in descending score order. Each prediction takes the unmatched GT of
    smallest ``sort_key`` (default deg + shift; NOCS: degrees + cm) with deg <= d and shift <= t.
    Returns pred_match (D, T, P) bool.
    """
    sort_key = deg + shift if sort_key is None else sort_key
    P, G = deg.shape
    D, T = len(deg_thr), len(shift_thr)
    pred_match = np.zeros((D, T, P), dtype=bool)
    gt_taken = np.zeros((D, T, G), dtype=bool)
    for i in range(P):
        done = np.zeros((D, T), dtype=bool)
        for j in np.argsort(sort_key[i], kind="stable"):
            ok = ~done & ~gt_taken[:, :, j] & (deg[i, j] <= deg_thr)[:, None] & (shift[i, j] <= shift_thr)[None, :]
            gt_taken[:, :, j] |= ok
            pred_match[:, :, i] |= ok
            done |= ok
    return pred_match


def voc_ap(matched: np.ndarray, scores: np.ndarray, n_gt: int) -> np.ndarray:
    """VOC all-point interpolated AP in [0, 1] (NOCS ``compute_ap_from_matches_scores``).

    matched : (..., n) bool, true positives; scores : (n,). Ranked by descending score (stable for ties);
    AP = (1/n_gt) * sum over true positives of the precision envelope max_{k >= i} precision_k. 0 if n_gt == 0.
    """
    matched = np.asarray(matched, dtype=bool)
    if n_gt == 0 or matched.shape[-1] == 0:
        return np.zeros(matched.shape[:-1])
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    tp = matched[..., order]
    precision = np.cumsum(tp, axis=-1) / np.arange(1, tp.shape[-1] + 1)
    envelope = np.flip(np.maximum.accumulate(np.flip(precision, -1), axis=-1), -1)
    return np.sum(envelope * tp, axis=-1) / n_gt


# ------------------------------------------------------------------------------------------- evaluation
class _ClassAccumulator:
    """Matches of one class in one pass, concatenated over images."""

    def __init__(self, n_deg: int, n_shift: int):
        self.iou_tp, self.iou_scores, self.n_gt = [], [], 0
        self.pose_tp, self.pose_scores, self.n_gt_pose = [], [], 0
        self.n_pred = 0
        self.n_deg, self.n_shift = n_deg, n_shift

    def ap(self):
        k = len(IOU_THRESHOLDS)
        iou_tp = np.concatenate(self.iou_tp, -1) if self.iou_tp else np.zeros((k, 0), bool)
        pose_tp = np.concatenate(self.pose_tp, -1) if self.pose_tp else np.zeros((self.n_deg, self.n_shift, 0), bool)
        iou_ap = voc_ap(iou_tp, np.concatenate(self.iou_scores) if self.iou_scores else np.zeros(0), self.n_gt)
        pose_ap = voc_ap(pose_tp, np.concatenate(self.pose_scores) if self.pose_scores else np.zeros(0), self.n_gt_pose)
        return iou_ap, pose_ap


def _evaluate_pass(results: list[dict], pass_name: str, nocs_axis_bug: bool) -> tuple[dict, dict, dict]:
    deg_thr, shift_thr = DEGREE_THRESHOLDS, SHIFT_THRESHOLDS[pass_name]
    shift_factor = 100.0 if pass_name == "absolute" else 1.0  # metres -> cm, as NOCS
    sort_factor = 1.0 if pass_name == "absolute" else 100.0  # NOCS sorts by degree + cm; d -> percent of d
    pose_k = int(np.flatnonzero(IOU_THRESHOLDS == POSE_IOU_THRESHOLD)[0])
    acc = {c: _ClassAccumulator(len(deg_thr), len(shift_thr)) for c in range(1, len(CATEGORIES) + 1)}
    for r in results:
        gt_ids, pred_ids = np.asarray(r["gt_class_ids"]), np.asarray(r["pred_class_ids"])
        gt_RTs, pred_RTs = np.asarray(r["gt_RTs"], np.float64), np.asarray(r["pred_RTs"], np.float64)
        gt_sc, pred_sc = np.asarray(r["gt_scales"], np.float64), np.asarray(r["pred_scales"], np.float64)
        if pass_name == "scale_agnostic":
            gt_RTs, gt_sc = to_scale_agnostic(gt_RTs, gt_sc)
            pred_RTs, pred_sc = to_scale_agnostic(pred_RTs, pred_sc)
        hv = np.asarray(r["gt_handle_visibility"])
        scores = np.asarray(r["pred_scores"], np.float64)
        for c, a in acc.items():
            cat = CATEGORIES[c - 1]
            g = np.flatnonzero(gt_ids == c)
            p = np.flatnonzero(pred_ids == c)
            p = p[np.argsort(-scores[p], kind="stable")]
            a.n_gt += len(g)
            a.n_pred += len(p)
            if len(g) == 0 and len(p) == 0:
                continue
            sym = [is_symmetric(cat, hv[j] if cat == "mug" else 1) for j in g]
            overlaps = iou_matrix(pred_RTs[p], gt_RTs[g], pred_sc[p], gt_sc[g], sym, nocs_axis_bug)
            pm, gm = match_iou(overlaps, IOU_THRESHOLDS)
            a.iou_tp.append(pm > -1)
            a.iou_scores.append(scores[p])
            # pose: only pairs matched at IoU 0.1, re-matched by pose error
            pi = np.flatnonzero(pm[pose_k] > -1)
            gi = np.flatnonzero(gm[pose_k] > -1)
            a.n_gt_pose += len(gi)
            if len(pi) == 0:
                continue
            deg = np.array([[rotation_error_deg(pred_RTs[p[i]], gt_RTs[g[j]], sym[j]) for j in gi] for i in pi])
            sh = np.array([[translation_error(pred_RTs[p[i]], gt_RTs[g[j]]) * shift_factor for j in gi] for i in pi])
            a.pose_tp.append(match_pose(deg, sh, deg_thr, shift_thr, sort_key=deg + sh * sort_factor))
            a.pose_scores.append(scores[p[pi]])

    per_class, curves, counts = {}, {"iou": {}, "degree": {}, "shift": {}}, {}
    iou_aps, pose_aps = {}, {}
    for c, a in acc.items():
        cat = CATEGORIES[c - 1]
        counts[cat] = {"gt": a.n_gt, "pred": a.n_pred, "gt_matched_iou10": a.n_gt_pose}
        if a.n_gt == 0:
            continue
        iou_aps[cat], pose_aps[cat] = a.ap()
    if iou_aps:
        iou_aps["mean"] = np.mean([iou_aps[k] for k in list(iou_aps)], axis=0)
        pose_aps["mean"] = np.mean([pose_aps[k] for k in list(pose_aps)], axis=0)
    for name in iou_aps:
        per_class[name] = _metric_values(pass_name, iou_aps[name], pose_aps[name], deg_thr, shift_thr)
        curves["iou"][name] = (100 * iou_aps[name]).tolist()
        curves["degree"][name] = (100 * pose_aps[name][:, -1]).tolist()
        curves["shift"][name] = (100 * pose_aps[name][-1, :]).tolist()
    curves["iou_thresholds"] = IOU_THRESHOLDS.tolist()
    curves["degree_thresholds"] = deg_thr.tolist()
    curves["shift_thresholds"] = [float(x) if np.isfinite(x) else None for x in shift_thr]  # None = no limit
    curves["shift_unit"] = SHIFT_UNITS[pass_name]
    mean = per_class.pop("mean", {k: None for k in METRIC_KEYS[pass_name]})
    return {"mean": mean, "per_class": per_class}, curves, counts


def _metric_values(pass_name, iou_ap, pose_ap, deg_thr, shift_thr) -> dict[str, float]:
    out = {}
    for key, spec in METRIC_KEYS[pass_name].items():
        if spec[0] == "iou":
            v = iou_ap[int(np.flatnonzero(np.isclose(IOU_THRESHOLDS, spec[1]))[0])]
        else:
            d = int(np.flatnonzero(deg_thr == spec[1])[0])
            t = len(shift_thr) - 1 if np.isinf(spec[2]) else int(np.flatnonzero(np.isclose(shift_thr, spec[2]))[0])
            v = pose_ap[d, t]
        out[key] = round(float(100.0 * v), 6)
    return out


def evaluate(results: list[dict], absolute: bool = True, nocs_axis_bug: bool = False, progress: bool = False) -> dict:
    """NOCS-style metrics of results dicts (results.py format), values in percent.

    Returns ``{"scale_agnostic": {"mean": {key: %}, "per_class": {category: {key: %}}},
    "absolute": same or None (if not ``absolute``), "curves": {pass: {"iou"|"degree"|"shift": {category|"mean":
    [AP %]}, "*_thresholds": [...] (shift None = no limit), "shift_unit": "d"|"cm"}},
    "counts": {"images": n, "per_class": {category: {"gt", "pred", "gt_matched_iou10_<pass>"}}}}``.
    ``per_class`` holds the classes with GT and ``mean`` averages them; mean values are None when no class has GT.
    Curves: AP vs IoU; AP vs degree at no shift limit; AP vs shift at no rotation limit.
    ``progress`` shows a tqdm bar per pass (REAL275-sized sets take about a minute on one core).
    """
    results = list(results)
    out = {"scale_agnostic": None, "absolute": None, "curves": {}, "counts": {}}
    for pass_name in ("scale_agnostic", "absolute") if absolute else ("scale_agnostic",):
        items = results
        if progress:
            from tqdm import tqdm

            items = tqdm(results, desc=f"metrics ({pass_name})", unit="image")
        summary, curves, counts = _evaluate_pass(items, pass_name, nocs_axis_bug)
        out[pass_name] = summary
        out["curves"][pass_name] = curves
        out["counts"].setdefault("per_class", {})
        for cat, c in counts.items():
            entry = out["counts"]["per_class"].setdefault(cat, {"gt": c["gt"], "pred": c["pred"]})
            entry[f"gt_matched_iou10_{pass_name}"] = c["gt_matched_iou10"]
    out["counts"]["images"] = len(results)
    return out
