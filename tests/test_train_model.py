"""GIVEPose model: output shapes for every variant / oracle, gradients, losses, the official DCAE / heads and their
init, Wild6D depth calibration, pretrained-weight name mapping."""
import math

import pytest
import torch

from ivfc_tools import conventions as C
from ivfc_tools.train import geometry as G
from ivfc_tools.train.backbones import ConvNeXt, ResNet, build_backbone, load_pretrained
from ivfc_tools.train.losses import compute_losses, rotate_map
from ivfc_tools.train.model import ORACLES, VARIANTS, GIVEPose, MapEncoder, ModelConfig, PatchPnP, TopDownDecoder

torch.set_num_threads(1)


def _rotations(n, g):
    q = torch.randn(n, 4, generator=g)
    q = q / q.norm(dim=1, keepdim=True)
    w, x, y, z = q.unbind(1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


def _sphere_map(R, t, s, K, center, size, M, radius):
    """Ray-cast a sphere (radius in NOCS units, centred at the NOCS origin) over the crop's M x M pixel grid.
    Returns NOCS coords (B, 3, M, M) = R^T (X - t) / s and mask (B, 1, M, M)."""
    B = R.shape[0]
    f = (torch.arange(M, dtype=torch.float32) + 0.5) / M - 0.5
    u = center[:, 0, None, None] + f[None, None, :] * size[:, None, None]
    v = center[:, 1, None, None] + f[None, :, None] * size[:, None, None]
    h = torch.stack((u.expand(B, M, M), v.expand(B, M, M), torch.ones(B, M, M)), -1)
    d = torch.einsum("bij,bhwj->bhwi", torch.linalg.inv(K), h)
    r = radius * s
    dd, dt, tt = (d * d).sum(-1), (d * t[:, None, None]).sum(-1), (t * t).sum(-1)[:, None, None]
    disc = dt * dt - dd * (tt - r[:, None, None] ** 2)
    hit = disc > 0
    lam = (dt - disc.clamp_min(0).sqrt()) / dd
    X = lam[..., None] * d
    p = torch.einsum("bji,bhwj->bihw", R, X - t[:, None, None]) / s[:, None, None, None]
    mask = hit[:, None].float()
    return p * mask, mask


def make_batch(B=4, S=128, M=64, seed=0, upright=False):
    """A synthetic batch that follows the data contract with consistent geometry (sphere maps ray-cast from the
    pose; NOCS/IVFC/Ball maps are spheres of radius 0.35/0.32/0.3; RGB is the NOCS map upsampled).
    upright: R = Rx(tilt) Ry(yaw), yaw within +-45 deg, tilt within 20..70 deg (a tabletop view), else uniform."""
    g = torch.Generator().manual_seed(seed)
    cls = torch.randint(1, 7, (B,), generator=g)
    sym = torch.tensor([C.category_of(int(c)) in C.SYMMETRIC for c in cls])
    if upright:
        yaw = (torch.rand(B, generator=g) * 2 - 1) * math.radians(45)
        tilt = torch.rand(B, generator=g) * math.radians(50) + math.radians(20)
        c, s_ = torch.cos(tilt), torch.sin(tilt)
        o, one = torch.zeros(B), torch.ones(B)
        Rx = torch.stack((torch.stack((one, o, o), -1), torch.stack((o, c, -s_), -1), torch.stack((o, s_, c), -1)), -2)
        R = Rx @ G.y_rotation(yaw)
    else:
        R = _rotations(B, g)
    t = torch.stack([torch.rand(B, generator=g) * 0.2 - 0.1, torch.rand(B, generator=g) * 0.2 - 0.1,
                     torch.rand(B, generator=g) * 0.4 + 0.6], 1)
    s = torch.rand(B, generator=g) * 0.15 + 0.15
    K = torch.tensor(C.REAL275_K, dtype=torch.float32).expand(B, 3, 3).contiguous()
    uv = (K @ t[..., None])[..., 0]
    uv = uv[:, :2] / uv[:, 2:]
    size_px = 1.5 * K[:, 0, 0] * s * 0.7 / t[:, 2]
    center = uv + (torch.rand(B, 2, generator=g) - 0.5) * 0.2 * size_px[:, None]
    nocs, m_n = _sphere_map(R, t, s, K, center, size_px, M, 0.35)
    ivfc, m_i = _sphere_map(R, t, s, K, center, size_px, M, 0.32)
    ball, m_b = _sphere_map(R, t, s, K, center, size_px, M, 0.30)
    ext = torch.rand(B, 3, generator=g) + 0.5
    ext = ext / ext.norm(dim=1, keepdim=True)
    pts = (torch.rand(B, 256, 3, generator=g) - 0.5) * ext[:, None]
    f = (torch.arange(M, dtype=torch.float32) + 0.5) / M - 0.5
    gu = (center[:, 0, None, None] + f[None, None, :] * size_px[:, None, None]).expand(B, M, M) / 640 * 2 - 1
    gv = (center[:, 1, None, None] + f[None, :, None] * size_px[:, None, None]).expand(B, M, M) / 480 * 2 - 1
    rgb = torch.nn.functional.interpolate(nocs * 4, size=(S, S), mode="nearest")
    rgb = rgb + 0.1 * torch.randn(B, 3, S, S, generator=g)
    return {"rgb": rgb, "coord2d": torch.stack((gu, gv), 1), "nocs": nocs, "ivfc": ivfc, "ball": ball,
            "mask_nocs": m_n, "mask_ivfc": m_i, "mask_ball": m_b, "mask_visible": m_n, "class_id": cls, "sym": sym,
            "R": R, "R_allo": G.ego_to_allo(R, t), "t": t, "s": s, "t_over_s": t / s[:, None], "size": ext,
            "mean_size": ext + 0.05, "points": pts, "K": K, "crop_center": center, "crop_size": size_px}


def tiny_config(**kw):
    """The cpu-small preset (64-pixel input, 2x2 features, 32x32 maps: M_TINY)."""
    return ModelConfig.preset("cpu-small", input_size=64, map_size=M_TINY, **kw)


M_TINY = 32


def test_batch_maps_are_consistent_with_pose():
    b = make_batch(B=3)
    m = b["mask_nocs"][:, 0] > 0
    assert m.sum() > 100
    r = b["nocs"].norm(dim=1)[m]
    assert torch.allclose(r, torch.full_like(r, 0.35), atol=1e-4)          # on the sphere
    # visible hemisphere: camera-frame normals face the camera
    Xc = torch.einsum("bij,bjhw->bihw", b["R"], b["nocs"])
    assert ((Xc[:, 2] < 1e-6) | ~m).all()
    ts = G.site_decode(G.site_encode(b["t_over_s"], b["crop_center"], b["crop_size"], b["K"]), b["crop_center"],
                       b["crop_size"], b["K"])
    assert torch.allclose(ts, b["t_over_s"], atol=1e-4)


@pytest.mark.parametrize("variant", VARIANTS)
def test_variant_shapes_and_gradients(variant):
    torch.manual_seed(0)
    cfg = tiny_config(variant=variant)
    model = GIVEPose(cfg)
    b = make_batch(B=2, S=64, M=M_TINY)
    out = model(b)
    assert out["nocs"].shape == (2, 3, M_TINY, M_TINY) and out["ivfc"].shape == (2, 3, M_TINY, M_TINY)
    assert out["rot6d"].shape == (2, 6) and out["site"].shape == (2, 3) and out["size"].shape == (2, 3)
    for k in ("R", "R_allo"):
        eye = torch.eye(3).expand(2, 3, 3)
        assert torch.allclose(out[k].transpose(1, 2) @ out[k], eye, atol=1e-5)
    assert torch.allclose(out["R"], G.allo_to_ego(out["R_allo"], out["t_over_s"]), atol=1e-6)
    assert torch.allclose(out["t_over_s"], G.site_decode(out["site"], b["crop_center"], b["crop_size"], b["K"],
                                                         M_TINY))
    losses = compute_losses(out, b, cfg)
    assert set(losses) == {"rot", "pm", "trans", "size", "nocs", "ivfc", "total"}
    assert all(torch.isfinite(v) for v in losses.values())
    losses["total"].backward()
    assert model.backbone.conv1.weight.grad.abs().sum() > 0
    if variant not in ("concat",):
        # the NOCS map is not detached: the pose loss alone reaches the NOCS head through the encoder
        model.zero_grad()
        out = model(b)
        (out["R"].sum() + out["site"].sum()).backward()
        assert model.nocs_head.out.weight.grad.abs().sum() > 0


def test_loss_weights_per_variant():
    b = make_batch(B=2, S=64, M=M_TINY)
    torch.manual_seed(0)
    out = GIVEPose(tiny_config()).eval()(b)
    parts = compute_losses(out, b, tiny_config())
    base = parts["rot"] + parts["pm"] + parts["trans"] + parts["size"]
    for v, wn, wi in (("givepose", .1, .1), ("no-nocs", 0, .1), ("no-ivfc", .1, 0)):
        L = compute_losses(out, b, tiny_config(variant=v))
        assert torch.allclose(L["total"], base + wn * L["nocs"] + wi * L["ivfc"])
    Lb = compute_losses(out, b, tiny_config(variant="ball"))
    assert not torch.allclose(Lb["ivfc"], parts["ivfc"])   # supervised by the Ball map


@pytest.mark.parametrize("oracle", [o for o in ORACLES if o])
def test_oracle_shapes(oracle):
    torch.manual_seed(0)
    cfg = tiny_config(oracle=oracle)
    model = GIVEPose(cfg)
    assert not hasattr(model, "backbone")
    b = make_batch(B=2, S=64, M=M_TINY)
    out = model(b)
    assert out["nocs"] is None and out["ivfc"] is None and out["R"].shape == (2, 3, 3)
    assert torch.equal(out["size"], b["mean_size"])
    L = compute_losses(out, b, cfg)
    L["total"].backward()
    assert model.pose.convs[0].weight.grad.abs().sum() > 0
    # the GT map is the input: changing it changes the prediction
    b2 = dict(b, **{oracle: b[oracle] * -1})
    assert not torch.allclose(model(b2)["rot6d"], out["rot6d"])


def test_losses_zero_at_gt_and_symmetric_maps_rotate():
    b = make_batch(B=6, seed=3)
    b["sym"] = torch.tensor([True, True, True, False, False, False])
    cfg = tiny_config()

    def out_from(R, nocs, ivfc):
        return {"R": R, "t_over_s": b["t_over_s"], "size": b["size"], "nocs": nocs, "ivfc": ivfc}

    L = compute_losses(out_from(b["R"], b["nocs"], b["ivfc"]), b, cfg)
    for k in ("rot", "pm", "trans", "size", "nocs", "ivfc", "total"):
        assert float(L[k]) == pytest.approx(0.0, abs=1e-6), k
    # rotate the prediction about the object y axis by 40 deg and the maps consistently (p' = Ry^T p)
    Ry = G.y_rotation(torch.full((6,), math.radians(40.0)))
    R2 = b["R"] @ Ry
    L2 = compute_losses(out_from(R2, rotate_map(b["nocs"], Ry), rotate_map(b["ivfc"], Ry)), b, cfg)
    # per-row: sym rows are free, non-sym rows pay; compute with one row kind at a time
    for rows, zero in ((slice(0, 3), True), (slice(3, 6), False)):
        sub = {k: (v[rows] if torch.is_tensor(v) and v.dim() > 0 else v) for k, v in b.items()}
        o = out_from(R2[rows], rotate_map(b["nocs"], Ry)[rows], rotate_map(b["ivfc"], Ry)[rows])
        o["t_over_s"], o["size"] = sub["t_over_s"], sub["size"]
        Ls = compute_losses(o, sub, cfg)
        for k in ("rot", "pm", "nocs", "ivfc"):
            assert (float(Ls[k]) < 1e-5) == zero, (k, zero, float(Ls[k]))
    assert float(L2["rot"]) > 0.05
    # coordinate loss values: a constant 0.01 offset inside the mask -> 3 * 0.01^2 / 0.06 per pixel;
    # 0.1 -> 3 * (0.1 - 0.015)
    for off, expect in ((0.01, 3 * 0.01 ** 2 / 0.06), (0.1, 3 * 0.085)):
        Lc = compute_losses(out_from(b["R"], b["nocs"] + off, b["ivfc"]), b, cfg)
        assert float(Lc["nocs"]) == pytest.approx(expect, rel=1e-4)


def _timm_convnext_sd(depths, dims):
    return {k: torch.randn(v.shape) for k, v in ConvNeXt(depths, dims).state_dict().items()}


def test_load_pretrained_timm_torchvision_and_official_names(tmp_path):
    depths, dims = (1, 1, 2, 1), (8, 16, 24, 32)
    timm_sd = _timm_convnext_sd(depths, dims)
    timm_sd["head.fc.weight"] = torch.randn(10, 32)
    # torchvision names for the same tensors
    tv = {}
    for k, v in timm_sd.items():
        if k.startswith("head."):
            tv["classifier.2.weight"] = v
            continue
        if k.startswith("stem."):
            tv["features.0." + k[5:]] = v
            continue
        parts = k.split(".")
        i = int(parts[1])
        if parts[2] == "downsample":
            tv[f"features.{2 * i}.{parts[3]}.{parts[4]}"] = v
        else:
            j, rest = parts[3], ".".join(parts[4:])
            sub = {"conv_dw": "block.0", "norm": "block.2", "mlp.fc1": "block.3", "mlp.fc2": "block.5"}
            if rest == "gamma":
                tv[f"features.{2 * i + 1}.{j}.layer_scale"] = v.reshape(-1, 1, 1)
            else:
                name, p = rest.rsplit(".", 1)
                tv[f"features.{2 * i + 1}.{j}.{sub[name]}.{p}"] = v
    fb = {}
    for k, v in timm_sd.items():
        if k.startswith("head."):
            continue
        if k.startswith("stem."):
            fb["downsample_layers.0." + k[5:]] = v
            continue
        parts = k.split(".")
        if parts[2] == "downsample":
            fb[f"downsample_layers.{parts[1]}.{parts[3]}.{parts[4]}"] = v
        else:
            rest = ".".join(parts[4:]).replace("conv_dw", "dwconv").replace("mlp.fc1", "pwconv1").replace(
                "mlp.fc2", "pwconv2")
            fb[f"stages.{parts[1]}.{parts[3]}.{rest}"] = v
    x = torch.randn(1, 3, 64, 64)
    ref = ConvNeXt(depths, dims)
    ref.load_state_dict({k: v for k, v in timm_sd.items() if not k.startswith("head.")})
    want = ref.eval()(x)
    for name, sd in (("timm", {"model": timm_sd}), ("tv", tv), ("fb", {"model": fb})):
        p = tmp_path / f"{name}.pth"
        torch.save(sd, p)
        net = ConvNeXt(depths, dims)
        info = load_pretrained(net, p)
        assert info["missing"] == [] and info["ignored"] == [], (name, info)
        assert torch.allclose(net.eval()(x), want, atol=1e-6), name
    # torchvision resnet names load as they are (fc dropped); a wrong shape is a one-line error naming the file
    rs = {k: torch.randn(v.shape) if v.dtype.is_floating_point else v for k, v in ResNet(width=8).state_dict().items()}
    rs["fc.weight"] = torch.randn(10, 64)
    torch.save(rs, tmp_path / "r.pth")
    net = ResNet(width=8)
    assert load_pretrained(net, tmp_path / "r.pth")["missing"] == []
    assert torch.equal(net.conv1.weight, rs["conv1.weight"])
    with pytest.raises(ValueError, match="r.pth"):
        load_pretrained(ResNet(width=16), tmp_path / "r.pth")


def test_backbone_shapes():
    for name, c in (("resnet-small", 256), ("convnext-tiny", 768)):
        m = build_backbone(name)
        assert m.C_out == c and m(torch.zeros(1, 3, 64, 64)).shape == (1, c, 2, 2)


def _std_and_bias(layers):
    w = torch.cat([m.weight.detach().reshape(-1) for m in layers])
    b = [m.bias for m in layers if m.bias is not None]
    return float(w.std()), max((float(x.detach().abs().max()) for x in b), default=0.0), w.numel()


def test_dcae_is_the_official_map_encoder():
    """Paper widths: three blocks [1x1 conv 3|256 -> 256, DCNv3(256, k3, stride 2, group 4), GN 32, ReLU],
    64x64 -> 8x8; every conv / linear inside N(0, 1e-3) with zero biases (GIVEPose MAPEncoder's init)."""
    torch.manual_seed(0)
    cfg = ModelConfig.preset("paper")
    assert cfg.enc_channels == (256, 256, 256) and cfg.dcn_group == 4
    enc = MapEncoder(cfg.enc_channels, "dcn", cfg.dcn_group)
    kinds = [type(m).__name__ for m in enc.body]
    assert kinds == ["Conv2d", "DCNv3", "GroupNorm", "ReLU"] * 3
    convs, dcns, gns = enc.body[0::4], enc.body[1::4], enc.body[2::4]
    assert [(c.in_channels, c.out_channels, c.kernel_size, c.stride) for c in convs] == \
        [(3, 256, (1, 1), (1, 1)), (256, 256, (1, 1), (1, 1)), (256, 256, (1, 1), (1, 1))]
    for d in dcns:
        assert (d.in_channels, d.out_channels, d.k, d.stride, d.group, d.offset_scale) == (256, 256, 3, 2, 4, 1.0)
        assert d.dw_conv.stride == (2, 2) and d.dw_conv.groups == 256
    assert all(g.num_groups == 32 and g.num_channels == 256 for g in gns)
    x = torch.rand(2, 3, 64, 64) - 0.5
    assert enc(x).shape == (2, 256, 8, 8)
    lin = [m for m in enc.modules() if isinstance(m, (torch.nn.Linear, torch.nn.Conv2d))]
    assert len(lin) == 3 * (1 + 1 + 4)       # per block: 1x1 conv, depthwise conv, input/offset/mask/output proj
    for name in ("offset", "mask", "input_proj", "output_proj"):
        std, bias, n = _std_and_bias([getattr(d, name) for d in dcns])
        assert std == pytest.approx(1e-3, rel=3 / math.sqrt(n) + 0.01) and bias == 0.0, name
    std, bias, n = _std_and_bias(list(convs) + [d.dw_conv for d in dcns])
    assert std == pytest.approx(1e-3, rel=0.05) and bias == 0.0
    # at init the offsets are ~0 (|offset| << 1 px) and the modulation is ~uniform over the 9 points
    off, mask = dcns[0].offsets_and_mask(convs[0](x))
    assert off.abs().max() < 1e-3 and (mask - 1 / 9).abs().max() < 1e-4
    # C0 (cae): the same encoder with plain 3x3 stride-2 convs
    cae = MapEncoder(cfg.enc_channels, "conv")
    assert [type(m).__name__ for m in cae.body] == ["Conv2d", "GroupNorm", "ReLU"] * 3
    assert cae(x).shape == (2, 256, 8, 8)


def test_pose_head_has_its_own_z_branch_and_nocs_head_init():
    torch.manual_seed(0)
    head = PatchPnP(5, 64, 128, (1024, 256), 9.0)
    assert [(m.in_features, m.out_features) for m in head.fc_z if isinstance(m, torch.nn.Linear)] == \
        [(8192, 1024), (1024, 256), (256, 1)]
    assert [(m.in_features, m.out_features) for m in head.fc_rt if isinstance(m, torch.nn.Linear)] == \
        [(8192, 1024), (1024, 256)]
    # z depends only on its own branch: changing the rot/xy branch leaves z unchanged and vice versa
    x = torch.randn(2, 5, 64, 64)
    r0, s0 = head(x)
    with torch.no_grad():
        head.fc_rt[0].weight.add_(0.1)
    r1, s1 = head(x)
    assert torch.equal(s0[:, 2], s1[:, 2]) and not torch.allclose(r0, r1)
    with torch.no_grad():
        head.fc_z[0].weight.add_(0.1)
    r2, s2 = head(x)
    assert torch.equal(r1, r2) and not torch.allclose(s1[:, 2], s2[:, 2])
    # NOCS/IVFC decoder: bilinear x2 with align_corners=True; convs N(0, 1e-3), output conv N(0, 1e-2), zero biases
    dec = TopDownDecoder(1024, 256, 8, 64)
    ups = [m for m in dec.body if isinstance(m, torch.nn.Upsample)]
    assert len(ups) == 2 and all(u.mode == "bilinear" and u.align_corners for u in ups)
    body = [m for m in dec.body if isinstance(m, (torch.nn.Conv2d, torch.nn.ConvTranspose2d))]
    std, bias, _ = _std_and_bias(body)
    assert std == pytest.approx(1e-3, rel=0.02) and bias == 0.0
    out_std, out_bias, _ = _std_and_bias([dec.out])
    assert out_std == pytest.approx(1e-2, rel=0.2) and out_bias == 0.0
    assert dec(torch.randn(1, 1024, 8, 8)).shape == (1, 3, 64, 64)


def test_nocs_loss_ignores_occluded_pixels_and_is_per_sample():
    """The amodal NOCS map is supervised only where the instance is visible; the coordinate loss of each sample
    is normalised by its own mask, then averaged over the batch."""
    b = make_batch(B=2, seed=5)
    cfg = tiny_config()
    M = b["nocs"].shape[-1]
    visible = b["mask_nocs"].clone()
    visible[..., : M // 2] = 0                       # the left half of each crop is occluded
    b["mask_visible"] = visible
    occluded = b["mask_nocs"] - visible
    assert occluded.sum() > 50 and visible.sum() > 50

    def nocs_loss(pred):
        out = {"R": b["R"], "t_over_s": b["t_over_s"], "size": b["size"], "nocs": pred, "ivfc": b["ivfc"]}
        return float(compute_losses(out, b, cfg)["nocs"])

    assert nocs_loss(b["nocs"] + 0.3 * occluded) == pytest.approx(0.0, abs=1e-7)   # wrong where occluded: free
    # wrong by 0.1 per channel where visible: 3 * (0.1 - 0.015) per visible pixel, in both samples
    assert nocs_loss(b["nocs"] + 0.1 * visible) == pytest.approx(3 * 0.085, rel=1e-4)
    # per-sample normalisation: only sample 0 wrong -> half of its per-pixel loss, whatever the mask sizes
    err = torch.zeros_like(visible)
    err[0] = visible[0]
    assert visible[0].sum() != visible[1].sum()
    assert nocs_loss(b["nocs"] + 0.1 * err) == pytest.approx(3 * 0.085 / 2, rel=1e-4)
    # the IVFC loss keeps the IVFC map's own (amodal) coverage
    out = {"R": b["R"], "t_over_s": b["t_over_s"], "size": b["size"], "nocs": b["nocs"],
           "ivfc": b["ivfc"] + 0.1 * b["mask_ivfc"]}
    assert float(compute_losses(out, b, cfg)["ivfc"]) == pytest.approx(3 * 0.085, rel=1e-4)


def test_wild6d_depth_is_calibrated_by_fx_at_test_only():
    torch.manual_seed(0)
    model = GIVEPose(tiny_config())
    b = make_batch(B=2, S=64, M=M_TINY)
    b["K"] = b["K"].clone()
    b["K"][1, 0, 0] = 472.5
    b["dataset"] = ["real275", "wild6d"]
    model.eval()
    with torch.no_grad():
        out = model(b)
        ref = model(dict(b, dataset=["real275", "real275"]))
    torch.testing.assert_close(out["t_over_s"][0], ref["t_over_s"][0], rtol=0, atol=0)
    torch.testing.assert_close(out["t_over_s"][1], ref["t_over_s"][1] * (472.5 / 590.0))
    torch.testing.assert_close(out["R"], ref["R"], rtol=0, atol=1e-6)   # allocentric -> egocentric: direction only
    model.train()
    out_train = model(b)
    assert torch.allclose(out_train["t_over_s"][1],
                          G.site_decode(out_train["site"], b["crop_center"], b["crop_size"], b["K"], M_TINY)[1])
