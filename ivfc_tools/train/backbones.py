"""Image backbones in pure torch (no torchvision/timm at run time), all with output stride 32.

``build_backbone(name)`` -> module with attribute ``C_out``; forward (B, 3, S, S) -> (B, C_out, S/32, S/32).
  resnet-tiny   ResNet (BasicBlock, layers 1-1-1-1) at width 16: C_out 128 (~0.3 M params), the demo's CPU backbone
  resnet-small  ResNet (BasicBlock, layers 2-2-2-2) at width 32: C_out 256 (~2.8 M params), for CPU
  resnet18      torchvision ResNet-18 layout and width: C_out 512
  convnext-tiny ConvNeXt-T (depths 3-3-9-3, dims 96..768): C_out 768
  convnext-base ConvNeXt-B (depths 3-3-27-3, dims 128..1024): C_out 1024 (GIVEPose's backbone)
Parameter names follow timm (ConvNeXt: stem.*, stages.i.downsample.*, stages.i.blocks.j.{conv_dw,norm,mlp.fc1,
mlp.fc2,gamma}; ResNet: conv1, bn1, layerN.j.*, the torchvision names timm shares). ``load_pretrained`` maps
torchvision and the official facebookresearch ConvNeXt names onto them.
"""
from __future__ import annotations

import re
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["ResNet", "ConvNeXt", "build_backbone", "BACKBONES", "load_pretrained"]


# ----------------------------------------------------------------------------------------------------- ResNet
class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + (x if self.downsample is None else self.downsample(x)))


class ResNet(nn.Module):
    """ResNet with BasicBlocks; widths (w, 2w, 4w, 8w); (B, 3, S, S) -> (B, 8w, S/32, S/32)."""

    def __init__(self, layers=(2, 2, 2, 2), width: int = 64):
        super().__init__()
        self.conv1 = nn.Conv2d(3, width, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin = width
        for i, n in enumerate(layers):
            cout = width * 2 ** i
            blocks = [BasicBlock(cin if j == 0 else cout, cout, (1 if i == 0 else 2) if j == 0 else 1)
                      for j in range(n)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
            cin = cout
        self.C_out = cin
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x):
        x = self.maxpool(F.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


# --------------------------------------------------------------------------------------------------- ConvNeXt
class LayerNorm2d(nn.LayerNorm):
    """LayerNorm over channels of an NCHW tensor (timm's LayerNorm2d)."""

    def forward(self, x):
        return F.layer_norm(x.permute(0, 2, 3, 1), self.normalized_shape, self.weight, self.bias,
                            self.eps).permute(0, 3, 1, 2)


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class ConvNeXtBlock(nn.Module):
    """dw 7x7 conv -> LN (channels last) -> MLP x4 -> layer scale gamma -> residual (+ stochastic depth)."""

    def __init__(self, dim: int, drop_path: float = 0.0, ls_init: float = 1e-6):
        super().__init__()
        self.conv_dw = nn.Conv2d(dim, dim, 7, padding=3, groups=dim)
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, 4 * dim)
        self.gamma = nn.Parameter(torch.full((dim,), ls_init))
        self.drop_path = drop_path

    def forward(self, x):
        y = self.mlp(self.norm(self.conv_dw(x).permute(0, 2, 3, 1))) * self.gamma
        y = y.permute(0, 3, 1, 2)
        if self.training and self.drop_path > 0:
            keep = torch.rand(x.shape[0], 1, 1, 1, device=x.device, dtype=x.dtype) >= self.drop_path
            y = y * keep / (1 - self.drop_path)
        return x + y


class ConvNeXtStage(nn.Module):
    def __init__(self, cin: int, cout: int, depth: int, drop_paths, downsample: bool):
        super().__init__()
        self.downsample = (nn.Sequential(LayerNorm2d(cin, eps=1e-6), nn.Conv2d(cin, cout, 2, 2))
                           if downsample else nn.Identity())
        self.blocks = nn.Sequential(*[ConvNeXtBlock(cout, dp) for dp in drop_paths[:depth]])

    def forward(self, x):
        return self.blocks(self.downsample(x))


class ConvNeXt(nn.Module):
    """ConvNeXt feature extractor (timm layout, no head): (B, 3, S, S) -> (B, dims[-1], S/32, S/32)."""

    def __init__(self, depths=(3, 3, 9, 3), dims=(96, 192, 384, 768), drop_path_rate: float = 0.0):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, dims[0], 4, 4), LayerNorm2d(dims[0], eps=1e-6))
        dpr = torch.linspace(0, drop_path_rate, sum(depths)).tolist()
        stages, cin, k = [], dims[0], 0
        for i, (d, c) in enumerate(zip(depths, dims)):
            stages.append(ConvNeXtStage(cin, c, d, dpr[k:k + d], downsample=i > 0))
            cin, k = c, k + d
        self.stages = nn.Sequential(*stages)
        self.C_out = dims[-1]
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)

    def forward(self, x):
        return self.stages(self.stem(x))


BACKBONES = {
    "resnet-tiny": lambda **kw: ResNet((1, 1, 1, 1), width=16),
    "resnet-small": lambda **kw: ResNet((2, 2, 2, 2), width=32),
    "resnet18": lambda **kw: ResNet((2, 2, 2, 2), width=64),
    "convnext-tiny": lambda drop_path_rate=0.0: ConvNeXt((3, 3, 9, 3), (96, 192, 384, 768), drop_path_rate),
    "convnext-base": lambda drop_path_rate=0.0: ConvNeXt((3, 3, 27, 3), (128, 256, 512, 1024), drop_path_rate),
}


def build_backbone(name: str, drop_path_rate: float = 0.0) -> nn.Module:
    """Backbone by name (see BACKBONES); ``C_out`` attribute gives the feature channels."""
    if name not in BACKBONES:
        raise ValueError(f"unknown backbone {name!r}; choose from {sorted(BACKBONES)}")
    return BACKBONES[name](drop_path_rate=drop_path_rate)


# ------------------------------------------------------------------------------------------- pretrained loading
_TV_CONVNEXT = [  # torchvision convnext_* names -> timm
    (r"^features\.0\.0\.", "stem.0."),
    (r"^features\.0\.1\.", "stem.1."),
    (r"^features\.([246])\.([01])\.", lambda m: f"stages.{int(m[1]) // 2}.downsample.{m[2]}."),
    (r"^features\.([1357])\.(\d+)\.block\.0\.", lambda m: f"stages.{int(m[1]) // 2}.blocks.{m[2]}.conv_dw."),
    (r"^features\.([1357])\.(\d+)\.block\.2\.", lambda m: f"stages.{int(m[1]) // 2}.blocks.{m[2]}.norm."),
    (r"^features\.([1357])\.(\d+)\.block\.3\.", lambda m: f"stages.{int(m[1]) // 2}.blocks.{m[2]}.mlp.fc1."),
    (r"^features\.([1357])\.(\d+)\.block\.5\.", lambda m: f"stages.{int(m[1]) // 2}.blocks.{m[2]}.mlp.fc2."),
    (r"^features\.([1357])\.(\d+)\.layer_scale$", lambda m: f"stages.{int(m[1]) // 2}.blocks.{m[2]}.gamma"),
]
_FB_CONVNEXT = [  # facebookresearch/ConvNeXt names -> timm
    (r"^downsample_layers\.0\.([01])\.", lambda m: f"stem.{m[1]}."),
    (r"^downsample_layers\.([123])\.([01])\.", lambda m: f"stages.{m[1]}.downsample.{m[2]}."),
    (r"^stages\.(\d)\.(\d+)\.dwconv\.", lambda m: f"stages.{m[1]}.blocks.{m[2]}.conv_dw."),
    (r"^stages\.(\d)\.(\d+)\.norm\.", lambda m: f"stages.{m[1]}.blocks.{m[2]}.norm."),
    (r"^stages\.(\d)\.(\d+)\.pwconv1\.", lambda m: f"stages.{m[1]}.blocks.{m[2]}.mlp.fc1."),
    (r"^stages\.(\d)\.(\d+)\.pwconv2\.", lambda m: f"stages.{m[1]}.blocks.{m[2]}.mlp.fc2."),
    (r"^stages\.(\d)\.(\d+)\.gamma$", lambda m: f"stages.{m[1]}.blocks.{m[2]}.gamma"),
]
_HEAD = re.compile(r"^(head|fc|classifier|norm)\.|^head\.")


def _rename(key: str, rules) -> str | None:
    for pat, rep in rules:
        new, n = re.subn(pat, rep, key, count=1)
        if n:
            return new
    return None


def _map(sd: dict, target_keys):
    target = set(target_keys)
    out, unused = {}, []
    for k0, v in sd.items():
        k = re.sub(r"^(module\.|backbone\.)+", "", k0)
        new = k if k in target else (_rename(k, _TV_CONVNEXT) or _rename(k, _FB_CONVNEXT))
        if new is not None and new in target:
            out[new] = v.reshape(-1) if new.endswith("gamma") else v
        elif not _HEAD.match(k):
            unused.append(k0)
    return out, unused


def load_pretrained(model: nn.Module, path: str | Path) -> dict:
    """Load a local timm/torchvision state dict into a backbone (or into ``model.backbone``).

    Returns {'loaded': n, 'missing': [own keys not in the file], 'ignored': [file keys not used, heads excluded]}.
    Raises ValueError naming the file when a tensor's shape disagrees or when nothing matches.
    """
    net = getattr(model, "backbone", model)
    sd = torch.load(str(path), map_location="cpu", weights_only=True)
    for wrap in ("model", "state_dict", "model_state"):
        if isinstance(sd, dict) and wrap in sd and isinstance(sd[wrap], dict):
            sd = sd[wrap]
    if not isinstance(sd, dict):
        raise ValueError(f"{path}: not a state dict")
    own = net.state_dict()
    mapped, unused = _map(sd, own.keys())
    for k, v in mapped.items():
        if tuple(v.shape) != tuple(own[k].shape):
            raise ValueError(f"{path}: {k} has shape {tuple(v.shape)}, backbone expects {tuple(own[k].shape)}")
    if not mapped:
        raise ValueError(f"{path}: no tensor matches the backbone's parameter names")
    net.load_state_dict(mapped, strict=False)
    missing = sorted(k for k in own if k not in mapped and not k.endswith("num_batches_tracked"))
    return {"loaded": len(mapped), "missing": missing, "ignored": unused}
