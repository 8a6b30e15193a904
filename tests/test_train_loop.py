"""Training loop, exact resume, evaluation to NOCS results pkls, CLI; small oracle/pose heads to stay fast."""
import copy
import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from test_train_data_shards import make_sample, write_shards

from ivfc_tools import conventions as cv
from ivfc_tools.train import trainer as T
from ivfc_tools.train.evaluate import evaluate_checkpoint, results_per_frame
from ivfc_tools.train.metrics import evaluate
from ivfc_tools.train.optim import Ranger, centralize
from ivfc_tools.train.results import load_results_dir

torch.set_num_threads(1)
SMALL = dict(pose_channels=16, pose_fc=(64, 32))


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("loop")
    return (write_shards(root / "train", 8, per_shard=4, seed=11, split="train", per_frame=1),
            write_shards(root / "test", 6, per_shard=6, seed=12, split="test"))


def _cfg(train_shards, out, **kw):
    base = dict(shards=train_shards, out=str(out), preset="cpu-small", oracle="ivfc", batch_size=4, workers=0,
                iters=8, log_every=1, warmup=2, lr=2e-3, model_overrides=SMALL)
    return T.TrainConfig(**{**base, **kw})


def test_schedule():
    f = T.FlatCosine(total=100, warmup=10, anneal_from=0.72)
    assert f(0) == pytest.approx(0.001) and f(10) == 1.0 and f(72) == 1.0
    assert f(86) == pytest.approx(0.5, abs=0.01) and f(100) == pytest.approx(0.0, abs=1e-9)


def test_ranger_first_step_centralises_the_gradient():
    """Step 1 of Ranger2020 (rho_1 = 1 <= 5: bias-corrected momentum SGD): update = -lr * GC(g).
    A 2x2 weight's gradient [[1, 3], [2, 6]] loses its row means (2, 4) -> [[-1, 1], [-2, 2]]; a bias is not
    centralised."""
    w = torch.nn.Parameter(torch.zeros(2, 2))
    b = torch.nn.Parameter(torch.zeros(2))
    opt = Ranger([w, b], lr=0.1)
    g = torch.tensor([[1.0, 3.0], [2.0, 6.0]])
    (w * g).sum().add((b * torch.tensor([1.0, 3.0])).sum()).backward()
    opt.step()
    torch.testing.assert_close(w.detach(), torch.tensor([[0.1, -0.1], [0.2, -0.2]]))
    torch.testing.assert_close(b.detach(), torch.tensor([-0.1, -0.3]))
    assert centralize(g).sum(dim=1).abs().max() == 0 and torch.equal(centralize(g[0]), g[0])


def test_ranger_radam_steps_and_lookahead_by_hand():
    """Constant gradient g on a scalar: steps 1-5 (rho_t <= 5) move by exactly lr * g each (m_t = (1 - b1^t) g,
    step 1 / (1 - b1^t)); step 6 is the rectified Adam step lr * r_6 * g / (|g| + eps / sqrt(1 - b2^6)); then
    Lookahead (k 6, alpha 0.5) pulls the weights halfway back to their initial value."""
    lr, g, b1, b2, eps = 0.01, 0.5, 0.95, 0.999, 1e-5
    p = torch.nn.Parameter(torch.tensor([1.0], dtype=torch.float64))
    opt = Ranger([p], lr=lr)
    assert opt.defaults["betas"] == (b1, b2) and opt.defaults["eps"] == eps and opt.defaults["weight_decay"] == 0
    seen = []
    for _ in range(6):
        opt.zero_grad()
        (p * g).sum().backward()
        opt.step()
        seen.append(float(p.detach()))
    for t in range(5):
        assert seen[t] == pytest.approx(1.0 - lr * g * (t + 1), rel=1e-12)
    rho_inf = 2 / (1 - b2) - 1
    rho5, rho = (rho_inf - 2 * t * b2 ** t / (1 - b2 ** t) for t in (5, 6))
    assert rho5 <= 5 < rho                          # step 5 was not rectified, step 6 is
    r = math.sqrt((1 - b2 ** 6) * (rho - 4) * (rho - 2) * rho_inf / ((rho_inf - 4) * (rho_inf - 2) * rho))
    r /= 1 - b1 ** 6
    m, v = (1 - b1 ** 6) * g, (1 - b2 ** 6) * g * g
    fast = seen[4] - lr * r * m / (math.sqrt(v) + eps)
    assert seen[5] == pytest.approx(1.0 + 0.5 * (fast - 1.0), rel=1e-12)
    # the slow weights are optimizer state: a state_dict round trip continues identically
    twin = torch.nn.Parameter(p.detach().clone())
    opt2 = Ranger([twin], lr=lr)
    opt2.load_state_dict(copy.deepcopy(opt.state_dict()))      # as through torch.save / torch.load
    for q, o in ((p, opt), (twin, opt2)):
        for _ in range(7):
            o.zero_grad()
            (q * q).sum().backward()
            o.step()
    assert torch.equal(p.detach(), twin.detach())
    assert torch.equal(opt.state[p]["slow_buffer"], opt2.state[twin]["slow_buffer"])


def test_train_refuses_an_existing_checkpoint_and_loss_drops(data, tmp_path):
    """(Exact resume of the full model: test_train_resume.py.)"""
    train_shards, _ = data
    part = tmp_path / "part"
    T.train(_cfg(train_shards, part), progress=False, stop_at=5)
    ck = T.load_checkpoint(part)
    assert ck["iteration"] == 5 and not ck["done"]
    with pytest.raises(T.TrainError, match="--resume"):
        T.train(_cfg(train_shards, part), progress=False)
    # a longer run on the same 8 samples (DZI on): the loss clearly falls
    long = T.train(_cfg(train_shards, tmp_path / "long", iters=100, log_every=20, lr=2e-2), progress=False)
    log = T.read_log(long)
    assert log[-1]["total"] < 0.85 * log[0]["total"], (log[0]["total"], log[-1]["total"])
    assert log[-1]["trans"] < 0.8 * log[0]["trans"]
    cfg = json.loads((long / "config.json").read_text())
    assert cfg["iters_per_epoch"] == 2 and cfg["total_iters"] == 100 and cfg["model"]["oracle"] == "ivfc"


@pytest.mark.slow
def test_paper_preset_trains_one_iteration_on_cpu(data, tmp_path):
    """--preset paper as it is (ConvNeXt-base, the official DCAE and heads at full width, Ranger2020 with weight
    decay 0) for one iteration, at a 64 px input and batch 2 to stay fast on CPU."""
    train_shards, _ = data
    cfg = T.TrainConfig(shards=train_shards, out=str(tmp_path / "paper"), preset="paper", iters=1, batch_size=2,
                        workers=0, threads=1, model_overrides={"input_size": 64})
    run = T.train(cfg, progress=False)
    ck = T.load_checkpoint(run)
    assert ck["done"] and ck["iteration"] == 1
    m, t = ck["config"]["model"], ck["config"]["train"]
    assert m["backbone"] == "convnext-base" and tuple(m["enc_channels"]) == (256, 256, 256) and m["map_size"] == 64
    assert t["weight_decay"] == 0.0 and t["lr"] == 1e-3
    group = ck["optimizer"]["param_groups"][0]
    assert group["betas"] == (0.95, 0.999) and group["eps"] == 1e-5 and group["k"] == 6 and group["alpha"] == 0.5
    state = ck["optimizer"]["state"]
    assert len(state) == sum(1 for p in T.build_model(T.ModelConfig.from_dict(m), 0).parameters())
    assert all(s["step"] == 1 and "slow_buffer" in s for s in state.values())
    (rec,) = T.read_log(run)
    assert math.isfinite(rec["total"]) and rec["total"] > 0


@pytest.mark.slow
def test_eval_writes_valid_pkls_the_metrics_accept(data, tmp_path):
    train_shards, test_shards = data
    run = T.train(_cfg(train_shards, tmp_path / "run", iters=2), progress=False)
    m = evaluate_checkpoint(run, test_shards, tmp_path / "ev", progress=False)
    results = load_results_dir(tmp_path / "ev" / "results")
    assert len(results) == 3                                  # 6 instances, 2 per frame
    assert sorted(p.name for p in (tmp_path / "ev" / "results").glob("*.pkl"))[0] == "results_scene_1_0000.pkl"
    for r in results:
        for i in range(len(r["gt_class_ids"])):
            s_gt, R_gt, t_gt = cv.split_sRT(r["gt_RTs"][i])
            s_pr, R_pr, _ = cv.split_sRT(r["pred_RTs"][i])
            assert s_pr == pytest.approx(s_gt, rel=1e-9)       # the GT-scale oracle
            np.testing.assert_allclose(R_pr @ R_pr.T, np.eye(3), atol=1e-6)
            np.testing.assert_allclose(np.linalg.norm(r["pred_scales"][i]), 1.0, atol=1e-6)
        np.testing.assert_array_equal(r["pred_class_ids"], r["gt_class_ids"])
    assert evaluate(results)["scale_agnostic"] == m["scale_agnostic"]   # the pkls hold what was scored
    md = (tmp_path / "ev" / "metrics.md").read_text()
    assert "GT metric scale" in md
    # with the untrained network (same initialization) as a second row of the report
    evaluate_checkpoint(run, test_shards, tmp_path / "ev0", with_untrained=True, progress=False)
    doc = json.loads((tmp_path / "ev0" / "metrics.json").read_text())
    assert set(doc["rows"]) == {"untrained"} and "| untrained |" in (tmp_path / "ev0" / "metrics.md").read_text()
    assert len(list((tmp_path / "ev0" / "untrained" / "results").glob("*.pkl"))) == 3


def test_results_from_gt_predictions_score_100(data):
    """The pkl builder itself: GT poses as predictions give 100 on every scale-agnostic metric."""
    from ivfc_tools.train.data import ShardDataset
    _, test_shards = data
    ds = ShardDataset(test_shards, input_size=32, train=False)
    preds = [(s["meta"], s["meta"].R, s["meta"].t / s["meta"].s, s["meta"].size) for s in ds]
    res = results_per_frame(preds)
    assert sorted(res) == ["scene_1_0000", "scene_1_0001", "scene_1_0002"]
    r = res["scene_1_0001"]
    assert r["gt_bboxes"].shape == (2, 4) and r["image_path"] == "real275/test/scene_1/0001"
    m = evaluate(list(res.values()))
    assert all(v == pytest.approx(100.0) for v in m["scale_agnostic"]["mean"].values())
    assert all(v == pytest.approx(100.0) for v in m["absolute"]["mean"].values())


def test_cli_train_eval_and_bad_input(data, tmp_path):
    from ivfc_tools.cli import main
    train_shards, test_shards = data
    r = CliRunner().invoke(main, ["train", "--shards", ",".join(train_shards), "--out", str(tmp_path / "r"),
                                  "--oracle", "nocs", "--iters", "1", "--batch-size", "4", "--quiet"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(main, ["eval", "--checkpoint", str(tmp_path / "r"), "--shards", test_shards[0],
                                  "--out", str(tmp_path / "e"), "--quiet"])
    assert r.exit_code == 0, r.output
    assert "NIoU25" in r.output
    r = CliRunner().invoke(main, ["eval", "--results", str(tmp_path / "e" / "results"), "--out", str(tmp_path / "e2")])
    assert r.exit_code == 0, r.output
    a = json.loads((tmp_path / "e" / "metrics.json").read_text())["scale_agnostic"]
    b = json.loads((tmp_path / "e2" / "metrics.json").read_text())["scale_agnostic"]
    assert a == b
    r = CliRunner().invoke(main, ["train", "--shards", str(tmp_path / "missing"), "--out", str(tmp_path / "x")])
    assert r.exit_code != 0 and "missing" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(main, ["eval", "--checkpoint", train_shards[0], "--shards", test_shards[0],
                                  "--out", str(tmp_path / "y")])
    assert r.exit_code != 0 and "checkpoint" in r.output


def test_oracle_experiment_writes_table_and_plot(data, tmp_path):
    from ivfc_tools.train.experiment import run_oracle
    train_shards, test_shards = data
    m = run_oracle(train_shards, test_shards, tmp_path / "o", maps=("nocs", "ball"), progress=False, iters=2,
                   batch_size=4, workers=0, model_overrides=SMALL)
    assert set(m) == {"nocs", "ball"}
    doc = json.loads((tmp_path / "o" / "oracle.json").read_text())
    assert set(doc["nocs"]["scale_agnostic"]) >= {"NIoU25", "10deg_0.2d", "0.5d"}
    assert "GT ball" in (tmp_path / "o" / "oracle.md").read_text()
    assert (tmp_path / "o" / "oracle.png").read_bytes()[:4] == b"\x89PNG"
    assert T.load_checkpoint(tmp_path / "o" / "ball")["config"]["model"]["oracle"] == "ball"


def test_instance_accuracy_counts_every_instance():
    """GT as prediction: 100 everywhere; a 7 deg rotation about x: 5 deg metrics 0, 10 deg 100; a t/s offset of
    0.3 d: 0.2d 0, 0.5d 100; symmetric (can) rows ignore rotations about y."""
    from ivfc_tools.train.evaluate import instance_accuracy

    def rx(deg):
        a = np.radians(deg)
        return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])

    def ry(deg):
        a = np.radians(deg)
        return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])

    R0, t, s = rx(30.0), np.array([0.1, -0.05, 0.8]), 0.2
    meta = make_sample("scene_1_0000_0", "scene_1/0000", 0, cv.CLASS_IDS["camera"], s, R0, t).meta
    gt = [(meta, R0, t / s, None)] * 3
    acc = instance_accuracy(gt)
    assert acc["n"] == 3 and all(acc[k] == 100.0 for k in ("5deg_0.2d", "10deg_0.2d", "0.2d", "10deg"))
    acc = instance_accuracy([(meta, R0 @ rx(7.0), t / s + np.array([0.3, 0, 0]), None)])
    assert acc["5deg_0.2d"] == 0 and acc["10deg"] == 100 and acc["0.2d"] == 0 and acc["0.5d"] == 100
    assert acc["10deg_0.5d"] == 100 and acc["median_deg"] == pytest.approx(7.0, abs=1e-6)
    can = dataclasses.replace(meta, class_id=cv.CLASS_IDS["can"], category="can")
    acc = instance_accuracy([(can, R0 @ ry(90.0), t / s, None), (meta, R0 @ ry(90.0), t / s, None)])
    assert acc["10deg"] == 50.0


def test_amp_on_cpu_is_a_noted_no_op(data, tmp_path, capsys):
    train_shards, _ = data
    a = T.train(_cfg(train_shards, tmp_path / "a", iters=3), progress=False)
    capsys.readouterr()
    b = T.train(_cfg(train_shards, tmp_path / "b", iters=3, amp=True), progress=False)
    assert "--amp has no effect on cpu" in capsys.readouterr().err
    wa, wb = T.load_checkpoint(a)["model"], T.load_checkpoint(b)["model"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
