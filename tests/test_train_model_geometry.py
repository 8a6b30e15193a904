"""Geometry of the pose parameterisations: 6D rotations, allo/ego, SITE, y-symmetry."""
import math

import numpy as np
import torch

from ivfc_tools import conventions as C
from ivfc_tools.train import geometry as G

torch.set_num_threads(1)


def _random_rotations(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=1, keepdim=True)
    w, x, y, z = q.unbind(1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def test_rot6d_round_trip_and_columns():
    R = _random_rotations(64)
    x = G.matrix_to_rot6d(R)
    assert torch.allclose(x[:, :3], R[:, :, 0]) and torch.allclose(x[:, 3:], R[:, :, 1])
    assert torch.allclose(G.rot6d_to_matrix(x), R, atol=1e-12)
    # arbitrary 6D vectors give proper rotations whose first column is the normalized first 3-vector
    raw = torch.randn(32, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) * 3
    M = G.rot6d_to_matrix(raw)
    eye = torch.eye(3, dtype=torch.float64).expand(32, 3, 3)
    assert torch.allclose(M.transpose(1, 2) @ M, eye, atol=1e-12)
    assert torch.allclose(torch.linalg.det(M), torch.ones(32, dtype=torch.float64))
    assert torch.allclose(M[:, :, 0], raw[:, :3] / raw[:, :3].norm(dim=1, keepdim=True))
    # second column lies in the plane of the two raw vectors
    n = torch.cross(raw[:, :3], raw[:, 3:], dim=1)
    assert torch.allclose((M[:, :, 1] * n).sum(1), torch.zeros(32, dtype=torch.float64), atol=1e-9)


def test_allo_ego_identity_on_axis_and_round_trip():
    R = _random_rotations(16)
    t_axis = torch.tensor([[0.0, 0.0, 1.3]], dtype=torch.float64).expand(16, 3)
    assert torch.allclose(G.ego_to_allo(R, t_axis), R, atol=1e-12)
    assert torch.allclose(G.allo_to_ego(R, t_axis), R, atol=1e-12)
    t = torch.randn(16, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2)) * 0.3
    t[:, 2] = t[:, 2].abs() + 0.5
    A = G.ego_to_allo(R, t)
    assert torch.allclose(G.allo_to_ego(A, t), R, atol=1e-12)
    # the correcting rotation Rc = A R^T brings the ray through t onto +z and is a minimal rotation (axis _|_ z, ray)
    Rc = A @ R.transpose(1, 2)
    ray = t / t.norm(dim=1, keepdim=True)
    assert torch.allclose((Rc @ ray[..., None])[..., 0], torch.tensor([0.0, 0, 1], dtype=torch.float64).expand(16, 3),
                          atol=1e-12)
    angle = torch.acos(((Rc.diagonal(dim1=1, dim2=2).sum(1) - 1) / 2).clamp(-1, 1))
    assert torch.allclose(angle, torch.acos(ray[:, 2]), atol=1e-7)
    # scale invariance: t and t/s give the same allocentric rotation
    assert torch.allclose(G.ego_to_allo(R, t / 0.2), A, atol=1e-12)


def test_allocentric_is_viewpoint_invariant_for_pure_translation():
    # an object moved sideways while keeping its allocentric rotation projects with the same appearance:
    # its egocentric rotation changes by exactly the ray-alignment rotation (checked against an explicit axis-angle)
    A = _random_rotations(1, seed=5)
    t = torch.tensor([[0.3, -0.2, 1.0]], dtype=torch.float64)
    ray = t / t.norm()
    axis = torch.cross(torch.tensor([[0.0, 0, 1]], dtype=torch.float64), ray, dim=1)
    axis = axis / axis.norm()
    ang = torch.acos(ray[0, 2])
    kx = torch.tensor([[0, -axis[0, 2], axis[0, 1]], [axis[0, 2], 0, -axis[0, 0]], [-axis[0, 1], axis[0, 0], 0]],
                      dtype=torch.float64)
    R_cam_to_ray = torch.eye(3, dtype=torch.float64) + torch.sin(ang) * kx + (1 - torch.cos(ang)) * kx @ kx
    assert torch.allclose(G.allo_to_ego(A, t)[0], R_cam_to_ray @ A[0], atol=1e-12)


def test_site_round_trip_and_values():
    g = torch.Generator().manual_seed(3)
    B = 20
    t = torch.stack([torch.rand(B, generator=g) * 0.4 - 0.2, torch.rand(B, generator=g) * 0.4 - 0.2,
                     torch.rand(B, generator=g) + 0.5], 1).double()
    s = torch.rand(B, generator=g).double() * 0.2 + 0.1
    ts = t / s[:, None]
    K = torch.tensor(np.stack([C.REAL275_K] * (B // 2) + [C.CAMERA25_K] * (B // 2)), dtype=torch.float64)
    uv = torch.tensor(np.stack([C.project(t[i:i + 1].numpy(), K[i].numpy())[0] for i in range(B)]))
    center = uv + torch.randn(B, 2, generator=g).double() * 10
    size = torch.rand(B, generator=g).double() * 150 + 50
    site = G.site_encode(ts, center, size, K)
    assert torch.allclose(site[:, :2], (uv - center) / size[:, None], atol=1e-9)
    assert torch.allclose(site[:, 2], ts[:, 2] / (64.0 / size), atol=1e-12)
    assert torch.allclose(G.site_decode(site, center, size, K), ts, atol=1e-9)
    # map_size enters only z
    site128 = G.site_encode(ts, center, size, K, map_size=128)
    assert torch.allclose(site128[:, 2] * 2, site[:, 2]) and torch.allclose(site128[:, :2], site[:, :2])


def test_y_rotations_and_symmetric_target():
    Ry = G.y_rotations(360, dtype=torch.float64)
    assert Ry.shape == (360, 3, 3)
    assert torch.allclose(Ry[0], torch.eye(3, dtype=torch.float64))
    assert torch.allclose(Ry[:, :, 1], torch.tensor([0.0, 1, 0], dtype=torch.float64).expand(360, 3))
    p = torch.tensor([1.0, 0, 0], dtype=torch.float64)
    assert torch.allclose(Ry[90] @ p, torch.tensor([0.0, 0, -1], dtype=torch.float64), atol=1e-12)  # right-handed
    R_gt = _random_rotations(4, seed=7)
    theta = torch.tensor([0.0, 37.0, 123.0, 250.0], dtype=torch.float64) * math.pi / 180
    R_pred = R_gt @ G.y_rotation(theta)
    sym = torch.tensor([True, True, True, False])
    tgt, Rsel = G.symmetric_target_with_rot(R_pred, R_gt, sym)
    assert torch.allclose(tgt[:3], R_pred[:3], atol=1e-12)          # integer-degree offsets are recovered exactly
    assert torch.allclose(tgt[3], R_gt[3])                            # non-symmetric row untouched
    assert torch.allclose(Rsel[3], torch.eye(3, dtype=torch.float64))
    assert torch.allclose(G.symmetric_target(R_pred, R_gt, sym), tgt)
    # a non-integer offset snaps to the nearest degree
    R_pred2 = R_gt[:1] @ G.y_rotation(torch.tensor([10.4 * math.pi / 180], dtype=torch.float64))
    t2 = G.symmetric_target(R_pred2, R_gt[:1], torch.tensor([True]))
    assert torch.allclose(t2, R_gt[:1] @ Ry[10:11], atol=1e-12)


def test_rotation_error_deg():
    R = _random_rotations(3, seed=9)
    Ry = G.y_rotation(torch.tensor([0.5, 1.0, 2.0], dtype=torch.float64))
    sym = torch.tensor([True, False, True])
    err = G.rotation_error_deg(R, R @ Ry, sym)
    assert torch.allclose(err, torch.tensor([0.0, math.degrees(1.0), 0.0], dtype=torch.float64), atol=1e-5)
    Rx = torch.tensor([[1, 0, 0], [0, math.cos(0.3), -math.sin(0.3)], [0, math.sin(0.3), math.cos(0.3)]],
                      dtype=torch.float64)
    err2 = G.rotation_error_deg(R, R @ Rx, torch.tensor([True, False, True]))
    assert torch.allclose(err2, torch.full((3,), math.degrees(0.3), dtype=torch.float64), atol=1e-5)


def test_gradients_flow_through_geometry():
    x = torch.randn(4, 6, dtype=torch.float64, requires_grad=True)
    t = torch.tensor([[0.1, 0.2, 1.0], [0.0, 0.0, 2.0], [-0.3, 0.1, 0.8], [0.2, -0.2, 1.5]], dtype=torch.float64,
                     requires_grad=True)
    R = G.allo_to_ego(G.rot6d_to_matrix(x), t)
    R.sum().backward()
    assert torch.isfinite(x.grad).all() and torch.isfinite(t.grad).all() and x.grad.abs().sum() > 0
    assert torch.autograd.gradcheck(lambda a, b: G.allo_to_ego(G.rot6d_to_matrix(a), b), (x, t))
