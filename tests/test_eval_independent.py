"""The pose metrics against errors chosen by hand (not evaluate() against itself): six test instances, one per
class, predicted from the GT with a known rotation error about x and a known t/s offset; one prediction per GT,
so each class's AP at a threshold is 100 if its error is within it and 0 otherwise. Every offset leaves the pair
matched at 3D IoU > 0.1 (the NOCS pose APs count only such pairs), so the APs and the all-instance accuracy agree."""
import numpy as np
import pytest
from test_train_data_shards import half_extents, make_sample, random_pose

from ivfc_tools.train.evaluate import instance_accuracy, results_per_frame
from ivfc_tools.train.metrics import evaluate

ROT_DEG = {1: 3.0, 2: 7.0, 3: 12.0, 4: 4.0, 5: 15.0, 6: 8.0}   # per class id; about x, so symmetric classes count it
OFFSET_D = {1: 0.1, 2: 0.3, 3: 0.1, 4: 0.35, 5: 0.1, 6: 0.3}    # t/s error, units of the NOCS diagonal d = 1


def _rx(deg):
    a = np.radians(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def _expected(rot_max, off_max):
    ok = [c for c in ROT_DEG
          if (rot_max is None or ROT_DEG[c] < rot_max) and (off_max is None or OFFSET_D[c] < off_max)]
    return 100.0 * len(ok) / len(ROT_DEG)


@pytest.fixture(scope="module")
def preds():
    rng = np.random.default_rng(5)
    out = []
    for i, cid in enumerate(sorted(ROT_DEG)):
        s, R, t = random_pose(rng)
        meta = make_sample(f"scene_1_{i // 2:04d}_{i % 2}", f"scene_1/{i // 2:04d}", i % 2, cid, s, R, t).meta
        out.append((meta, R @ _rx(ROT_DEG[cid]), t / s + np.array([OFFSET_D[cid], 0.0, 0.0]), meta.size))
    return out


def test_pose_aps_equal_the_hand_counted_fractions(preds):
    m = evaluate(list(results_per_frame(preds).values()))["scale_agnostic"]["mean"]
    assert all(OFFSET_D[c] < 0.75 * 2 * half_extents(c)[0] for c in OFFSET_D)   # overlapping boxes: IoU > 0.1
    assert m["10deg"] == pytest.approx(_expected(10, None)) == pytest.approx(400 / 6)     # classes 1, 2, 4, 6
    assert m["0.2d"] == pytest.approx(_expected(None, 0.2)) == 50.0                       # 1, 3, 5
    assert m["0.5d"] == pytest.approx(_expected(None, 0.5)) == 100.0
    assert m["10deg_0.5d"] == pytest.approx(_expected(10, 0.5))                           # 1, 2, 4, 6
    assert m["10deg_0.2d"] == pytest.approx(_expected(10, 0.2))                           # 1


def test_instance_accuracy_equals_the_hand_counted_fractions(preds):
    acc = instance_accuracy(preds)
    assert acc["n"] == 6
    assert acc["10deg"] == pytest.approx(_expected(10, None)) and acc["0.5d"] == pytest.approx(_expected(None, 0.5))
    assert acc["5deg_0.2d"] == pytest.approx(_expected(5, 0.2))
    assert acc["median_deg"] == pytest.approx(np.median(list(ROT_DEG.values())), abs=1e-6)
