"""Pure-torch DCNv3: closed form at zero offsets, brute-force bilinear sampling for random offsets."""
import math

import pytest
import torch
import torch.nn.functional as F

from ivfc_tools.train.dcn import DCNv3, dcnv3_sample

torch.set_num_threads(1)


def _lin(x, lin):
    return lin(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


@pytest.mark.parametrize("stride,size", [(1, 7), (2, 8), (2, 9)])
def test_zero_offsets_uniform_mask_is_projected_box_filter(stride, size):
    torch.manual_seed(0)
    layer = DCNv3(8, 12, kernel_size=3, stride=stride, group=4).double()
    with torch.no_grad():   # make the offset/mask predictor non-trivial, then zero only what the closed form needs
        layer.dw_conv.weight.normal_()
        layer.input_proj.bias.normal_()
    x = torch.randn(2, 8, size, size, dtype=torch.float64)
    out = layer(x)
    v = _lin(x, layer.input_proj)
    box = F.conv2d(v, torch.full((8, 1, 3, 3), 1 / 9, dtype=torch.float64), stride=stride, padding=1, groups=8)
    expect = _lin(box, layer.output_proj)
    ho = (size + 2 - 3) // stride + 1
    assert out.shape == (2, 12, ho, ho)
    assert torch.allclose(out, expect, atol=1e-12)


def _bilinear(img, x, y):
    """img (H, W); value at continuous pixel-index position (x, y), zero outside (corner-wise)."""
    H, W = img.shape
    x0, y0 = math.floor(x), math.floor(y)
    acc = 0.0
    for xi, wx in ((x0, 1 - (x - x0)), (x0 + 1, x - x0)):
        for yi, wy in ((y0, 1 - (y - y0)), (y0 + 1, y - y0)):
            if 0 <= xi < W and 0 <= yi < H:
                acc += wx * wy * float(img[yi, xi])
    return acc


@pytest.mark.parametrize("stride", [1, 2])
def test_random_offsets_match_brute_force_sampler(stride):
    g = torch.Generator().manual_seed(1)
    N, C, H, W, G, k = 2, 4, 6, 5, 2, 3
    Ho, Wo = (H - 1) // stride + 1, (W - 1) // stride + 1
    value = torch.randn(N, C, H, W, generator=g, dtype=torch.float64)
    offset = torch.randn(N, Ho, Wo, G, k * k, 2, generator=g, dtype=torch.float64) * 1.5
    mask = torch.rand(N, Ho, Wo, G, k * k, generator=g, dtype=torch.float64)
    out = dcnv3_sample(value, offset, mask, k, stride=stride)
    ref = torch.zeros(N, C, Ho, Wo, dtype=torch.float64)
    cg = C // G
    for n in range(N):
        for c in range(C):
            gi = c // cg
            for i in range(Ho):
                for j in range(Wo):
                    acc = 0.0
                    for ix in range(k):          # point index = ix * k + iy, grid offset (ix - 1, iy - 1)
                        for iy in range(k):
                            p = ix * k + iy
                            x = j * stride + (ix - 1) + float(offset[n, i, j, gi, p, 0])
                            y = i * stride + (iy - 1) + float(offset[n, i, j, gi, p, 1])
                            acc += float(mask[n, i, j, gi, p]) * _bilinear(value[n, c], x, y)
                    ref[n, c, i, j] = acc
    assert torch.allclose(out, ref, atol=1e-10)


def test_layer_with_random_offsets_is_differentiable_and_uses_offsets():
    torch.manual_seed(2)
    layer = DCNv3(8, 8, stride=2, group=4)
    with torch.no_grad():
        layer.offset.bias.normal_(std=0.7)
        layer.mask.bias.normal_()
    x = torch.randn(1, 8, 8, 8, requires_grad=True)
    y = layer(x)
    assert y.shape == (1, 8, 4, 4)
    y.square().sum().backward()
    assert layer.offset.weight.grad.abs().sum() > 0 and layer.mask.weight.grad.abs().sum() > 0
    assert x.grad.abs().sum() > 0
    # offsets actually move the samples: output differs from the zero-offset layer
    with torch.no_grad():
        ref = DCNv3(8, 8, stride=2, group=4)
        ref.load_state_dict(layer.state_dict())
        ref.offset.bias.zero_()
        assert (ref(x) - y).abs().max() > 1e-3
