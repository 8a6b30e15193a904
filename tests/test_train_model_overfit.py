"""The cpu-small GIVEPose overfits 16 consistent synthetic samples: total loss falls by >= 10x.

The cpu-small preset as it is (resnet-tiny, 96 px input, 24 px maps: the demo's network). Samples: sphere
NOCS/IVFC/Ball maps ray-cast from tabletop-like poses, RGB = the NOCS map (test_train_model.make_batch). Training
stops as soon as the mean loss of the last 5 steps is 10x below the first step's loss.
"""
import time

import pytest
import torch
from test_train_model import make_batch

from ivfc_tools.train.geometry import rotation_error_deg
from ivfc_tools.train.losses import compute_losses
from ivfc_tools.train.model import GIVEPose, ModelConfig

torch.set_num_threads(1)


@pytest.mark.slow
def test_cpu_small_overfits_16_samples():
    torch.manual_seed(0)
    cfg = ModelConfig.preset("cpu-small")
    model = GIVEPose(cfg)
    batch = make_batch(B=16, S=cfg.input_size, M=cfg.map_size, seed=1, upright=True)
    max_steps = 200
    opt = torch.optim.Adam(model.parameters(), lr=5e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max_steps)
    hist, t0 = [], time.time()
    for _ in range(max_steps):
        loss = compute_losses(model(batch), batch, cfg)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        hist.append(loss.item())
        if len(hist) > 5 and sum(hist[-5:]) / 5 < hist[0] / 10:
            break
    ratio = hist[0] / (sum(hist[-5:]) / 5)
    assert ratio >= 10, f"loss fell only {ratio:.1f}x in {len(hist)} steps ({time.time() - t0:.0f} s)"
    with torch.no_grad():
        out = model(batch)
    # the fit is a real pose fit, not only map terms: rotations and t/s are close on the training samples
    err = rotation_error_deg(out["R"], batch["R"], batch["sym"])
    assert err.median() < 10, err
    assert (out["t_over_s"] - batch["t_over_s"]).abs().mean() < 0.1
