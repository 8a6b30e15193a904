"""Constructed results on which the GIVEPose/LaPose and the NOCS/SPD protocols differ; expected APs by hand.

Laptops (not symmetric) as cubes: unit-norm extents (1, 1, 1)/sqrt(3), s = 0.3 m, so the side is L = s/sqrt(3) and
a cube shifted by delta along x keeps IoU (L - delta)/(L + delta), also when turned by 90 degrees about y.
"""
import numpy as np
import pytest
from test_metrics import result, rot, sRT

from ivfc_tools.conventions import CLASS_IDS
from ivfc_tools.train import metrics as M

LAP = CLASS_IDS["laptop"]
CUBE = np.ones(3) / np.sqrt(3)
S = 0.3
L = S / np.sqrt(3)
DELTA = 2 * L / 3  # IoU 0.2; shift 11.5 cm = 0.385 d


def cube(t, R=np.eye(3)):
    return sRT(S, R, t)


def protocol_case():
    """Image 1: GTs A, B; P1 = A exactly (0.9), P2 = B turned 90 deg and shifted by DELTA (0.8: matched at IoU 0.1,
    wrong pose). Image 2: GT C missed; P3 far away (0.7), a false positive matched to nothing."""
    A, B, C = cube([-0.5, 0, 1.5]), cube([0.5, 0, 1.5]), cube([0, 0.5, 2.0])
    P2 = cube([0.5 + DELTA, 0, 1.5], rot("y", 90))
    P3 = cube([3.0, 0, 1.5])
    return [
        result([(LAP, A, CUBE, 1), (LAP, B, CUBE, 1)], [(LAP, A.copy(), CUBE, 0.9), (LAP, P2, CUBE, 0.8)]),
        result([(LAP, C, CUBE, 1)], [(LAP, P3, CUBE, 0.7)]),
    ]


def test_preconditions_of_the_constructed_case():
    B = cube([0.5, 0, 1.5])
    P2 = cube([0.5 + DELTA, 0, 1.5], rot("y", 90))
    assert M.iou_3d(P2, B, CUBE, CUBE, False) == pytest.approx(0.2)
    assert M.iou_3d(P2, B, CUBE, CUBE, False, nocs_axis_bug=True) > 0.1  # matched at 0.1 under both protocols
    P3, C = cube([3.0, 0, 1.5]), cube([0, 0.5, 2.0])
    assert M.iou_3d(P3, C, CUBE, CUBE, False) == 0.0
    assert M.iou_3d(P3, C, CUBE, CUBE, False, nocs_axis_bug=True) < 0.1
    assert M.rotation_error_deg(P2, B, False) == pytest.approx(90.0)
    assert 100 * DELTA == pytest.approx(11.547, abs=1e-3)


def test_givepose_keeps_missed_gts_in_the_pose_denominator():
    m = M.evaluate(protocol_case(), "givepose")
    assert m["protocol"] == "givepose"
    sa, ab = m["scale_agnostic"]["mean"], m["absolute"]["mean"]
    # IoU: ranked P1 (TP), P2 (TP at 0.1, FP from 0.25: IoU 0.2), P3 (FP) over 3 GTs
    assert m["curves"]["absolute"]["iou"]["mean"][10] == pytest.approx(100 * 2 / 3)
    for key in ("IoU25", "IoU50", "IoU75"):
        assert ab[key] == pytest.approx(100 / 3)
    for key in ("NIoU25", "NIoU50", "NIoU75"):
        assert sa[key] == pytest.approx(100 / 3)
    # pose: P3 dropped (no IoU-0.1 match); P1 TP, P2 wrong by 90 degrees and 11.5 cm = 0.385 d; 3 GTs
    for key in ("5deg2cm", "5deg5cm", "10deg5cm", "10deg10cm", "10cm"):
        assert ab[key] == pytest.approx(100 / 3), key
    for key in ("5deg_0.2d", "10deg_0.2d", "10deg_0.5d", "0.2d", "10deg"):
        assert sa[key] == pytest.approx(100 / 3), key
    assert sa["0.5d"] == pytest.approx(100 * 2 / 3)  # no rotation limit: P2 within 0.5 d of B


def test_nocs_drops_missed_gts_from_the_pose_aps():
    m = M.evaluate(protocol_case(), "nocs")
    assert m["protocol"] == "nocs"
    sa, ab = m["scale_agnostic"]["mean"], m["absolute"]["mean"]
    # only A and B (matched at IoU 0.1) count: P1 TP, P2 FP over 2 GTs
    for key in ("5deg2cm", "5deg5cm", "10deg5cm", "10deg10cm", "10cm"):
        assert ab[key] == pytest.approx(50.0), key
    for key in ("5deg_0.2d", "10deg_0.2d", "10deg_0.5d", "0.2d", "10deg"):
        assert sa[key] == pytest.approx(50.0), key
    assert sa["0.5d"] == pytest.approx(100.0)
    assert m["counts"]["per_class"]["laptop"]["gt_matched_iou10_absolute"] == 2


def test_givepose_rematches_against_all_gts():
    """P overlaps B (IoU 0.3, B turned 90 degrees) more than C (IoU 0.15, P's rotation): IoU matching gives P to B,
    C stays unmatched. GIVEPose re-matches P by pose error against all GTs, so P is a pose TP of C."""
    d_b, d_c = L * 0.7 / 1.3, L * 0.85 / 1.15  # (L - d)/(L + d) = 0.3 and 0.15
    B, P, C = cube([0, 0, 1.5], rot("y", 90)), cube([d_b, 0, 1.5]), cube([d_b + d_c, 0, 1.5])
    assert M.iou_3d(P, B, CUBE, CUBE, False) == pytest.approx(0.3)
    assert M.iou_3d(P, C, CUBE, CUBE, False) == pytest.approx(0.15)
    r = result([(LAP, B, CUBE, 1), (LAP, C, CUBE, 1)], [(LAP, P, CUBE, 0.9)])
    sa = M.evaluate([r], "givepose")["scale_agnostic"]["mean"]
    assert sa["NIoU25"] == pytest.approx(50.0)  # P TP (B), C missed
    # P vs C: 0 degrees, 0.427 d (sorted first: 0 + 42.7 < 90 + 31.1); over both GTs
    for key in ("10deg", "10deg_0.5d", "0.5d"):
        assert sa[key] == pytest.approx(50.0), key
    assert sa["0.2d"] == 0.0 and sa["10deg_0.2d"] == 0.0  # 0.427 d from C; B is not tried at 10 deg
    # NOCS/SPD IoU (min/max per corner) ranks C above B, so P is matched to C there and C is the only pose GT
    assert M.iou_3d(P, C, CUBE, CUBE, False, True) > M.iou_3d(P, B, CUBE, CUBE, False, True) > 0.1
    sn = M.evaluate([r], "nocs")["scale_agnostic"]["mean"]
    for key in ("10deg", "10deg_0.5d", "0.5d"):
        assert sn[key] == pytest.approx(100.0), key


def test_ties_ranked_as_argsort_reversed():
    """GT-box evaluation gives every prediction score 1: the reference ranks them by np.argsort(scores)[::-1], so
    the prediction of the later image comes first."""
    G1, G2 = cube([0, 0, 1.5]), cube([0, 0, 1.5])
    good, off = G1.copy(), cube([DELTA, 0, 1.5])  # TP; IoU 0.2 and 11.5 cm / 0.385 d
    images = [result([(LAP, G1, CUBE, 1)], [(LAP, good, CUBE, 1.0)]),
              result([(LAP, G2, CUBE, 1)], [(LAP, off, CUBE, 1.0)])]
    for protocol in M.PROTOCOLS:
        m = M.evaluate(images, protocol)
        ab, sa = m["absolute"]["mean"], m["scale_agnostic"]["mean"]
        if protocol == "givepose":  # (the NOCS/SPD IoU of these boxes is another number)
            assert ab["IoU50"] == pytest.approx(25.0)  # ranked FP, TP over 2 GTs: (1/2) / 2 (a stable sort: 50)
        assert ab["10deg10cm"] == pytest.approx(25.0)
        assert sa["0.5d"] == pytest.approx(100.0)
        assert sa["0.2d"] == pytest.approx(25.0)
    swapped = M.evaluate(images[::-1])["absolute"]["mean"]
    assert swapped["IoU50"] == pytest.approx(50.0)  # TP ranked first
    assert M.voc_ap(np.array([1, 0], bool), np.ones(2), 2) == pytest.approx(0.25)
    assert M.voc_ap(np.array([0, 1], bool), np.ones(2), 2) == pytest.approx(0.5)


def test_scale_agnostic_pass_divides_by_cbrt_det_only():
    """SPD-style results: s = 1 in the RTs and metric extents. The shift is measured in units of s (5 cm = 0.05 d),
    not of s * ||extents|| (which would make it 0.2 d)."""
    ext = np.array([0.1, 0.2, 0.1])
    gt = sRT(1.0, np.eye(3), [0, 0, 1])
    pred = sRT(1.0, np.eye(3), [0.05, 0, 1])  # IoU along x: 0.05 / 0.15
    r = result([(LAP, gt, ext, 1)], [(LAP, pred, ext, 0.9)])
    for protocol in M.PROTOCOLS:
        sa = M.evaluate([r], protocol)["scale_agnostic"]["mean"]
        if protocol == "givepose":
            assert sa["NIoU25"] == pytest.approx(100.0) and sa["NIoU50"] == 0.0
        assert sa["5deg_0.2d"] == pytest.approx(100.0)
        assert sa["0.2d"] == pytest.approx(100.0)


def test_unknown_protocol_is_an_error():
    with pytest.raises(ValueError, match="protocol"):
        M.evaluate(protocol_case(), "spd")
