import math

import numpy as np
import pytest
import torch
from kornia.geometry.calibration import distort_points

from torchseg.cameras import Cameras, look_at
from torchseg.errors import ShapeError


def _rig(dtype=torch.float64, dist=None, skew=0.0):
    eye = torch.tensor([[2.0, 0.0, 1.0], [0.0, -2.5, 1.5], [-2.0, 0.3, 0.8]], dtype=dtype)
    R, t = look_at(eye, torch.tensor([[0.0, 0.0, 1.0]] * 3, dtype=dtype), torch.tensor([0.0, 0.0, 1.0], dtype=dtype))
    K = torch.tensor([[500.0, skew, 319.5], [0.0, 510.0, 239.5], [0.0, 0.0, 1.0]], dtype=dtype).expand(3, 3, 3)
    d = torch.zeros(3, 5, dtype=dtype) if dist is None else torch.tensor([dist] * 3, dtype=dtype)
    return Cameras(("a", "b", "c"), K.clone(), R, t, d, ((640, 480),) * 3)


def test_projection_matches_hand_computation():
    cams = _rig(skew=3.0)
    X = torch.tensor([[0.1, -0.2, 1.3], [0.0, 0.0, 1.0]], dtype=torch.float64)
    uv, depth = cams.project(X)
    for c in range(3):
        K, R, t = cams.K[c].numpy(), cams.R[c].numpy(), cams.t[c].numpy()
        for n in range(2):
            xc = R @ X[n].numpy() + t
            x, y = xc[0] / xc[2], xc[1] / xc[2]
            u = K[0, 0] * x + K[0, 1] * y + K[0, 2]
            v = K[1, 1] * y + K[1, 2]
            assert uv[c, n].numpy() == pytest.approx([u, v], abs=1e-9)
            assert depth[c, n].item() == pytest.approx(xc[2], abs=1e-12)


def test_the_target_projects_to_the_image_centre_and_up_is_up():
    cams = _rig()
    uv, depth = cams.project(torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.1]], dtype=torch.float64))
    # pixel (0, 0) is the centre of the top-left pixel: the centre of 640 x 480 is (319.5, 239.5)
    assert torch.allclose(uv[0, 0], torch.tensor([319.5, 239.5], dtype=torch.float64), atol=1e-9)
    assert (uv[:, 1, 1] < uv[:, 0, 1]).all()  # higher in the world is up in the image (smaller v)
    assert (depth > 0).all()
    assert torch.allclose(torch.linalg.det(cams.R), torch.ones(3, dtype=torch.float64))


def test_distortion_goes_through_kornia_and_undistorts_back():
    dist = [-0.2, 0.05, 0.001, -0.002, 0.01]
    cams = _rig(dist=dist)
    X = torch.rand(50, 3, dtype=torch.float64) * 0.4 - 0.2 + torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    uv, _ = cams.project(X)
    ideal, _ = cams.project(X, distort=False)
    assert torch.allclose(uv, distort_points(ideal, cams.K, cams.dist), atol=1e-9)
    # OpenCV's model by hand for one point
    c, n = 1, 7
    xc = cams.R[c] @ X[n] + cams.t[c]
    x, y = (xc[:2] / xc[2]).tolist()
    k1, k2, p1, p2, k3 = dist
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    K = cams.K[c]
    assert uv[c, n].tolist() == pytest.approx([float(K[0, 0] * xd + K[0, 2]), float(K[1, 1] * yd + K[1, 2])], abs=1e-9)
    assert torch.allclose(cams.undistort(uv), ideal, atol=1e-6)


def test_projection_matrix_decomposition_round_trip():
    cams = _rig(skew=0.0)
    P = cams.projection_matrices()
    for scale in (1.0, -3.0, 1e-3):
        back = Cameras.from_projection(P * scale, cams.names, cams.resolution)
        assert torch.allclose(back.K, cams.K, atol=1e-8)
        assert torch.allclose(back.R, cams.R, atol=1e-10)
        assert torch.allclose(back.t, cams.t, atol=1e-10)
        assert torch.allclose(torch.linalg.det(back.R), torch.ones(3, dtype=torch.float64))
    X = torch.tensor([[0.1, 0.2, 1.1]], dtype=torch.float64)
    assert (Cameras.from_projection(-P, cams.names, cams.resolution).project(X)[1] > 0).all()


def test_pixel_rays_pass_through_the_points():
    cams = _rig(dist=[-0.1, 0.0, 0.0, 0.0, 0.0])
    X = torch.tensor([[0.05, -0.1, 1.2], [0.2, 0.1, 0.9]], dtype=torch.float64)
    uv, _ = cams.project(X)
    rays = cams.pixel_rays(uv)  # (C, N, 3)
    to_point = X[None] - cams.centres()[:, None]
    to_point = to_point / to_point.norm(dim=-1, keepdim=True)
    assert torch.allclose(rays, to_point, atol=1e-7)


def test_in_image_uses_pixel_centres():
    cams = _rig()
    uv = torch.tensor([[[-0.49, 0.0], [-0.51, 0.0], [639.49, 479.49], [639.51, 0.0]]], dtype=torch.float64)
    assert cams.select([0]).in_image(uv).tolist() == [[True, False, True, False]]


def test_bad_shapes_are_refused():
    cams = _rig()
    with pytest.raises(ShapeError, match=r"expected shape \(3, 3, 3\), got \(3, 3, 4\)"):
        Cameras(cams.names, torch.zeros(3, 3, 4), cams.R, cams.t, cams.dist, cams.resolution)
    with pytest.raises(ShapeError, match="D in"):
        Cameras(cams.names, cams.K, cams.R, cams.t, torch.zeros(3, 3), cams.resolution)
    with pytest.raises(ShapeError, match="X"):
        cams.project(torch.zeros(4, 2))
    with pytest.raises(ShapeError, match="P"):
        Cameras.from_projection(torch.zeros(3, 3, 3), cams.names, cams.resolution)


def test_float32_and_device(device):
    cams = _rig(torch.float32).to(device)
    uv, depth = cams.project(torch.tensor([[0.0, 0.0, 1.0]], device=device))
    assert uv.device.type == device.type and uv.dtype == torch.float32
    assert math.isclose(uv[0, 0, 0].item(), 319.5, abs_tol=1e-3)
    assert np.isfinite(depth.cpu().numpy()).all()
