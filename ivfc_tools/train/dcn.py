"""DCNv3 (InternImage, Wang et al. 2023) in pure torch: grouped, modulated deformable convolution via grid_sample.

Semantics follow InternImage's ``DCNv3`` module and its PyTorch reference core op:
  x_proj  = input_proj(x)                                   (per-pixel linear C_in -> C_in)
  f       = GELU(LN(depthwise_conv_kxk(x)))                 (from the *unprojected* input)
  offset  = Linear(f) -> (G, P, 2) pixel offsets (dx, dy),  P = k*k sampling points per group
  mask    = softmax_P(Linear(f)) -> (G, P) modulation
  y[p0]   = sum_k mask_k * bilinear(x_proj_g, p0 + p_k + offset_k)   per group g (zero outside the image)
  out     = output_proj(y)                                   (per-pixel linear C_in -> C_out)
with p0 = the k x k window centre of output pixel (i, j) (stride s, padding (k-1)//2 * dilation) and p_k the regular
k x k grid (dilation d). Offsets and mask are zero-initialised, so a fresh layer is input_proj -> uniform k x k
average (zero padding) -> output_proj. Difference from InternImage: the depthwise conv uses the layer's stride so that
offsets are predicted at the output resolution, one set per output pixel, which is what a strided DCNv3 means; this
gives the stride-2 layers of GIVEPose's DCAE. InternImage's depthwise conv always has stride 1, and its CUDA op
(used by GIVEPose ``network/dcnv3.py``) reads that input-resolution offset map at the output pixel's (i, j), i.e.
the offsets of input pixel (i, j) instead of (2i, 2j) for stride 2: a bug we do not reproduce.
The depthwise branch's LayerNorm has eps 1e-6 (InternImage's build_norm_layer).
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["DCNv3", "dcnv3_sample"]


def _kernel_grid(k: int, dilation: int, dtype, device) -> torch.Tensor:
    """(P, 2) regular grid offsets (dx, dy) in pixels, x-major order as InternImage (P = k*k)."""
    r = (torch.arange(k, dtype=dtype, device=device) - (k - 1) / 2) * dilation
    gx, gy = torch.meshgrid(r, r, indexing="ij")          # gx varies slowest: point index = ix * k + iy
    return torch.stack((gx.reshape(-1), gy.reshape(-1)), dim=-1)


def dcnv3_sample(value: torch.Tensor, offset: torch.Tensor, mask: torch.Tensor, k: int, stride: int = 1,
                 dilation: int = 1, pad: int | None = None) -> torch.Tensor:
    """Core op. value : (N, C, H, W); offset : (N, Ho, Wo, G, P, 2) px (dx, dy); mask : (N, Ho, Wo, G, P).

    Returns (N, C, Ho, Wo) = sum_P mask * bilinear(value_g, centre + grid + offset), zero outside the image.
    Output pixel (i, j) has its window centre at input pixel index (j*stride + c0, i*stride + c0),
    c0 = dilation*(k-1)//2 - pad (pad defaults to dilation*(k-1)//2, i.e. 'same' for stride 1).
    """
    N, C, H, W = value.shape
    _, Ho, Wo, G, P, _ = offset.shape
    if pad is None:
        pad = dilation * (k - 1) // 2
    c0 = dilation * (k - 1) // 2 - pad
    dt, dev = value.dtype, value.device
    cy = torch.arange(Ho, dtype=dt, device=dev) * stride + c0
    cx = torch.arange(Wo, dtype=dt, device=dev) * stride + c0
    centre = torch.stack(torch.meshgrid(cx, cy, indexing="xy"), dim=-1)           # (Ho, Wo, 2) (x, y)
    loc = centre[:, :, None, None, :] + _kernel_grid(k, dilation, dt, dev) + offset  # (N, Ho, Wo, G, P, 2)
    # pixel index -> grid_sample normalised coordinates (align_corners=False: pixel i centre at (2i+1)/W - 1)
    size = torch.tensor([W, H], dtype=dt, device=dev)
    grid = (2.0 * loc + 1.0) / size - 1.0
    grid = grid.permute(0, 3, 1, 2, 4, 5).reshape(N * G, Ho, Wo * P, 2)
    v = value.reshape(N * G, C // G, H, W)
    s = F.grid_sample(v, grid, mode="bilinear", padding_mode="zeros", align_corners=False)  # (NG, C/G, Ho, Wo*P)
    s = s.reshape(N, G, C // G, Ho, Wo, P)
    m = mask.permute(0, 3, 1, 2, 4)[:, :, None]                                    # (N, G, 1, Ho, Wo, P)
    return (s * m).sum(-1).reshape(N, C, Ho, Wo)


class DCNv3(nn.Module):
    """Deformable conv v3 layer, NCHW in and out.

    x : (N, in_channels, H, W) -> (N, out_channels, Ho, Wo), Ho = (H + 2 pad - d (k-1) - 1)//stride + 1.
    ``group`` must divide in_channels. ``offset_scale`` multiplies the predicted offsets (InternImage default 1).
    """

    def __init__(self, in_channels: int, out_channels: int | None = None, kernel_size: int = 3, stride: int = 1,
                 dilation: int = 1, group: int = 4, offset_scale: float = 1.0):
        super().__init__()
        out_channels = out_channels or in_channels
        if in_channels % group:
            raise ValueError(f"DCNv3: in_channels {in_channels} not divisible by group {group}")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.k, self.stride, self.dilation, self.group = kernel_size, stride, dilation, group
        self.pad = dilation * (kernel_size - 1) // 2
        self.offset_scale = offset_scale
        P = kernel_size * kernel_size
        self.input_proj = nn.Linear(in_channels, in_channels)
        self.dw_conv = nn.Conv2d(in_channels, in_channels, kernel_size, stride=stride, padding=(kernel_size - 1) // 2,
                                 groups=in_channels)
        self.dw_norm = nn.LayerNorm(in_channels, eps=1e-6)
        self.offset = nn.Linear(in_channels, group * P * 2)
        self.mask = nn.Linear(in_channels, group * P)
        self.output_proj = nn.Linear(in_channels, out_channels)
        self.reset_parameters()

    def reset_parameters(self):
        for lin in (self.offset, self.mask):
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)
        for lin in (self.input_proj, self.output_proj):
            nn.init.xavier_uniform_(lin.weight)
            nn.init.zeros_(lin.bias)

    def offsets_and_mask(self, x: torch.Tensor):
        """x : (N, C, H, W) -> offset (N, Ho, Wo, G, P, 2) px, mask (N, Ho, Wo, G, P) (softmax over P)."""
        f = self.dw_conv(x).permute(0, 2, 3, 1)
        f = F.gelu(self.dw_norm(f))
        N, Ho, Wo, _ = f.shape
        P = self.k * self.k
        off = self.offset(f).reshape(N, Ho, Wo, self.group, P, 2) * self.offset_scale
        mask = self.mask(f).reshape(N, Ho, Wo, self.group, P).softmax(-1)
        return off, mask

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        off, mask = self.offsets_and_mask(x)
        v = self.input_proj(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
        y = dcnv3_sample(v, off, mask, self.k, self.stride, self.dilation, self.pad)
        Ho, Wo = off.shape[1:3]
        expect = ((x.shape[2] + 2 * self.pad - self.dilation * (self.k - 1) - 1) // self.stride + 1,
                  (x.shape[3] + 2 * self.pad - self.dilation * (self.k - 1) - 1) // self.stride + 1)
        assert (Ho, Wo) == expect, (Ho, Wo, expect)
        return self.output_proj(y.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
