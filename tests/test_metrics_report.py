"""Evaluation report files (ivfc_tools.train.report) written from real evaluate() output."""
import json

import numpy as np
from PIL import Image
from test_metrics import imperfect, perfect, result, scene

from ivfc_tools.train import metrics as M
from ivfc_tools.train.report import write_report


def test_report_files(tmp_path):
    gts = scene()
    trained = M.evaluate([result(gts, perfect(gts))])
    untrained = M.evaluate([result(gts, imperfect(gts, 3))], absolute=False)
    paths = write_report(trained, tmp_path / "E", title="demo", rows={"untrained": untrained}, name="trained")

    doc = json.loads(paths["json"].read_text())
    assert doc["scale_agnostic"]["mean"] == trained["scale_agnostic"]["mean"]
    assert doc["absolute"]["per_class"]["mug"]["5deg2cm"] == 100.0
    assert doc["rows"]["untrained"]["scale_agnostic"] == untrained["scale_agnostic"]["mean"]
    assert doc["rows"]["untrained"]["absolute"] is None
    assert len(doc["curves"]["scale_agnostic"]["iou"]["mean"]) == len(M.IOU_THRESHOLDS)

    md = paths["md"].read_text().splitlines()
    header = "| method | " + " | ".join(M.METRIC_KEYS["scale_agnostic"]) + " |"
    assert md[0] == "# demo" and header in md
    i = md.index(header)
    assert md[i + 2] == "| trained | " + " | ".join(["100.0"] * 9) + " |"
    u = untrained["scale_agnostic"]["mean"]
    assert md[i + 3] == "| untrained | " + " | ".join(f"{u[k]:.1f}" for k in M.METRIC_KEYS["scale_agnostic"]) + " |"
    abs_header = "| method | " + " | ".join(M.METRIC_KEYS["absolute"]) + " |"
    j = md.index(abs_header)
    assert md[j + 3] == "| untrained | " + " | ".join(["–"] * 8) + " |"
    assert sum(line.startswith("| mug |") for line in md) == 2  # per-class tables of both passes

    img = np.asarray(Image.open(paths["png"]).convert("L"), dtype=float)
    assert img.shape[0] > 400 and img.shape[1] > 1000 and img.std() > 10  # two rows of three panels, drawn
    assert not list((tmp_path / "E").glob("*.tmp"))
