import math

import pytest
import torch

from torchseg.errors import ShapeError
from torchseg.motion import (
    RigidMotion,
    axis_angle_to_matrix,
    kabsch,
    matrix_to_axis_angle,
    motion_error,
    rotation_angle,
)


def _random_motions(n, generator, dtype=torch.float64):
    aa = torch.randn(n, 3, generator=generator, dtype=dtype)
    return RigidMotion(axis_angle_to_matrix(aa), torch.randn(n, 3, generator=generator, dtype=dtype))


def test_compose_inverse_and_apply():
    g = torch.Generator().manual_seed(0)
    a, b = _random_motions(5, g), _random_motions(5, g)
    X = torch.randn(5, 7, 3, generator=g, dtype=torch.float64)
    assert torch.allclose(a.compose(b).apply(X), a.apply(b.apply(X)), atol=1e-12)
    ident = a.compose(a.inverse())
    assert torch.allclose(ident.R, torch.eye(3, dtype=torch.float64).expand(5, 3, 3), atol=1e-12)
    assert torch.allclose(ident.t, torch.zeros(5, 3, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(RigidMotion.from_matrix(a.matrix()).R, a.R)


def test_axis_angle_round_trip_including_near_zero_and_pi():
    g = torch.Generator().manual_seed(1)
    aa = torch.randn(100, 3, generator=g, dtype=torch.float64)
    aa = aa / aa.norm(dim=-1, keepdim=True) * torch.rand(100, 1, generator=g, dtype=torch.float64) * 3.1
    aa = torch.cat([aa, torch.tensor([[1e-10, 0, 0], [0, math.pi - 1e-5, 0]], dtype=torch.float64)])
    R = axis_angle_to_matrix(aa)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(R), atol=1e-12)
    assert torch.allclose(axis_angle_to_matrix(matrix_to_axis_angle(R)), R, atol=1e-6)
    assert torch.allclose(rotation_angle(R), aa.norm(dim=-1), atol=1e-6)


def test_kabsch_recovers_a_motion_and_never_reflects():
    g = torch.Generator().manual_seed(2)
    m = _random_motions(8, g)
    P = torch.randn(8, 20, 3, generator=g, dtype=torch.float64)
    est = kabsch(P, m.apply(P))
    rot, trans = motion_error(est, m)
    assert rot.max() < 1e-6 and trans.max() < 1e-6
    planar = P.clone()
    planar[..., 2] = 0  # a degenerate (planar) cloud must still give a rotation, det +1
    assert torch.allclose(torch.linalg.det(kabsch(planar, m.apply(planar)).R), torch.ones(8, dtype=torch.float64))
    mirrored = P * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)
    assert torch.allclose(torch.linalg.det(kabsch(P, mirrored).R), torch.ones(8, dtype=torch.float64))


def test_kabsch_invariant_to_a_change_of_frame():
    g = torch.Generator().manual_seed(3)
    m, frame = _random_motions(1, g), _random_motions(1, g)
    P = torch.randn(1, 10, 3, generator=g, dtype=torch.float64)
    Q = m.apply(P) + 1e-3 * torch.randn(1, 10, 3, generator=g, dtype=torch.float64)
    a = kabsch(P, Q)
    b = kabsch(frame.apply(P), frame.apply(Q))  # b = frame a frame^-1
    assert torch.allclose(b.R, frame.R @ a.R @ frame.R.transpose(-1, -2), atol=1e-10)


def test_bad_inputs():
    with pytest.raises(ShapeError, match="same batch shape"):
        RigidMotion(torch.eye(3).expand(2, 3, 3), torch.zeros(3, 3))
    with pytest.raises(ShapeError, match="source"):
        kabsch(torch.zeros(4, 2), torch.zeros(4, 2))
    with pytest.raises(ShapeError, match="must match"):
        kabsch(torch.zeros(4, 3), torch.zeros(5, 3))
