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


def _brute_force(value, offset, mask, k, stride):
    """sum_P mask * bilinear(value_g, centre + grid + offset) pixel by pixel, in Python floats (3x3, dilation 1)."""
    N, C = value.shape[:2]
    _, Ho, Wo, G, _, _ = offset.shape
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
    return ref


@pytest.mark.parametrize("stride", [1, 2])
def test_random_offsets_match_brute_force_sampler(stride):
    g = torch.Generator().manual_seed(1)
    N, C, H, W, G, k = 2, 4, 6, 5, 2, 3
    Ho, Wo = (H - 1) // stride + 1, (W - 1) // stride + 1
    value = torch.randn(N, C, H, W, generator=g, dtype=torch.float64)
    offset = torch.randn(N, Ho, Wo, G, k * k, 2, generator=g, dtype=torch.float64) * 1.5
    mask = torch.rand(N, Ho, Wo, G, k * k, generator=g, dtype=torch.float64)
    out = dcnv3_sample(value, offset, mask, k, stride=stride)
    assert torch.allclose(out, _brute_force(value, offset, mask, k, stride), atol=1e-10)


def test_layer_with_input_dependent_offsets_matches_brute_force_and_is_differentiable():
    """Offset and mask predictors with random weights (not only biases: a fresh layer's are zero), so offsets
    differ from pixel to pixel; the layer equals input_proj -> brute-force sampling -> output_proj."""
    torch.manual_seed(2)
    layer = DCNv3(8, 8, stride=2, group=4).double()
    with torch.no_grad():
        assert layer.offset.weight.abs().max() == 0 and layer.mask.weight.abs().max() == 0   # zero-initialised
        layer.offset.weight.normal_(std=0.5)
        layer.offset.bias.normal_(std=0.7)
        layer.mask.weight.normal_()
        layer.mask.bias.normal_()
    x = torch.randn(1, 8, 8, 8, dtype=torch.float64, requires_grad=True)
    with torch.no_grad():
        off, mask = layer.offsets_and_mask(x)
        assert off.std(dim=(1, 2)).min() > 0.1 and off.abs().max() > 1.0      # input-dependent, sub-pixel and beyond
        expect = _lin(_brute_force(_lin(x, layer.input_proj), off, mask, 3, 2), layer.output_proj)
    y = layer(x)
    assert y.shape == (1, 8, 4, 4)
    assert torch.allclose(y, expect, atol=1e-10)
    y.square().sum().backward()
    assert layer.offset.weight.grad.abs().sum() > 0 and layer.mask.weight.grad.abs().sum() > 0
    assert x.grad.abs().sum() > 0
    # offsets actually move the samples: output differs from the same layer with its offset predictor zeroed
    with torch.no_grad():
        ref = DCNv3(8, 8, stride=2, group=4).double()
        ref.load_state_dict(layer.state_dict())
        ref.offset.weight.zero_()
        ref.offset.bias.zero_()
        assert (ref(x) - y).abs().max() > 1e-3
