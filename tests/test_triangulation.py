import dataclasses
import math

import numpy as np
import pytest
import torch
from scipy.optimize import least_squares

from torchseg.cameras import Cameras, look_at
from torchseg.errors import ConfigError, ShapeError
from torchseg.synthetic import make_scene
from torchseg.triangulation import (
    Tracks,
    TriangulationConfig,
    scene_tracks,
    tracks_from_points3d,
    triangulate,
)


def ring(C=8, dtype=torch.float64, device="cpu", distortion=None, focal=1000.0):
    """C cameras on a circle of radius 2.2 m at height 1.3 m looking at (0, 0, 0.5)."""
    a = torch.arange(C, dtype=torch.float64) * 2 * math.pi / C
    eye = torch.stack([2.2 * torch.cos(a), 2.2 * torch.sin(a), torch.full((C,), 1.3, dtype=torch.float64)], -1)
    target = torch.tensor([[0.0, 0.0, 0.5]], dtype=torch.float64).expand(C, 3)
    R, t = look_at(eye, target, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    K = torch.tensor([[focal, 0.0, 319.5], [0.0, focal, 239.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    dist = torch.zeros(C, 5, dtype=torch.float64)
    if distortion is not None:
        dist[:] = torch.tensor(distortion, dtype=torch.float64)
    cams = Cameras(tuple(f"c{i}" for i in range(C)), K.expand(C, 3, 3).clone(), R, t, dist, ((640, 480),) * C)
    return cams.to(device=device, dtype=dtype)


def cloud(F, N, seed=0, dtype=torch.float64, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    X = (torch.rand(F, N, 3, generator=g, dtype=torch.float64) - 0.5) * 0.6 + torch.tensor([0.0, 0.0, 0.5])
    return X.to(device=device, dtype=dtype)


def observe(cams, X, noise_px=0.0, seed=0):
    uv, z = cams.project(X)
    if noise_px:
        g = torch.Generator().manual_seed(seed)
        uv = uv + noise_px * torch.randn(uv.shape, generator=g, dtype=torch.float64).to(uv)
    visible = (z > 0) & cams.in_image(uv)
    return uv, visible


def test_noise_free_recovers_points(device, dtype):
    cams = ring(dtype=dtype, device=device, distortion=(-0.12, 0.03, 0.001, -0.0005, 0.0))
    X = cloud(3, 40, dtype=dtype, device=device)
    uv, visible = observe(cams, X)
    tracks = triangulate(cams, uv, visible)
    assert tracks.points.device.type == device.type and tracks.points.dtype == dtype
    assert tracks.present.all() and not tracks.rejected.any() and not tracks.dropped.any()
    assert torch.equal(tracks.views, visible)
    err = (tracks.points - X).norm(dim=-1).max().item()
    assert err < (1e-4 if dtype == torch.float32 else 1e-9)
    assert tracks.reprojection_error.max().item() < (1e-2 if dtype == torch.float32 else 1e-6)
    assert tracks.pixel_noise_px == TriangulationConfig().pixel_noise_floor_px  # the floor: no noise measured


def _numpy_dlt(K, R, t, uv, used):
    """Per point: the normalised DLT the module documents, with numpy's SVD."""
    centres = np.einsum("cji,cj->ci", R, -t)
    origin = centres.mean(0)
    scale = np.sqrt(((centres - origin) ** 2).sum(-1).mean())
    out = np.full((uv.shape[1], 3), np.nan)
    for n in range(uv.shape[1]):  # the slow obvious loop over points and views
        rows = []
        for c in np.nonzero(used[:, n])[0]:
            x = np.linalg.solve(K[c], np.array([uv[c, n, 0], uv[c, n, 1], 1.0]))
            P = np.hstack([R[c], ((R[c] @ origin + t[c]) / scale)[:, None]])
            rows.append(x[0] / x[2] * P[2] - P[0])
            rows.append(x[1] / x[2] * P[2] - P[1])
        h = np.linalg.svd(np.asarray(rows))[2][-1]
        out[n] = origin + scale * h[:3] / h[3]
    return out


def test_batched_dlt_matches_numpy_reference():
    cams = ring(C=6)
    X = cloud(1, 60, seed=3)
    uv, visible = observe(cams, X, noise_px=1.0, seed=4)
    g = torch.Generator().manual_seed(5)
    visible &= torch.rand(visible.shape, generator=g) < 0.6
    visible[:, :2] = True  # at least two views per point
    cfg = TriangulationConfig(gauss_newton_steps=0, max_outlier_rounds=0)
    tracks = triangulate(cams, uv, visible, cfg)
    ref = _numpy_dlt(cams.K.numpy(), cams.R.numpy(), cams.t.numpy(), uv[0].numpy(), visible[0].numpy())
    assert tracks.present.all()
    np.testing.assert_allclose(tracks.points[0].numpy(), ref, atol=1e-9)
    # the algebraic DLT is not the reprojection optimum: noisy pixels move it measurably
    assert np.abs(ref - X[0].numpy()).max() > 1e-4


def test_gauss_newton_reaches_least_squares_optimum():
    cams = ring(C=5)
    X = cloud(1, 30, seed=6)
    uv, visible = observe(cams, X, noise_px=0.8, seed=7)
    visible[0, 4, ::2] = False
    tracks = triangulate(cams, uv, visible, TriangulationConfig(max_outlier_rounds=0))
    K, R, t = cams.K.numpy(), cams.R.numpy(), cams.t.numpy()
    for n in range(X.shape[1]):  # scipy per point: the reference optimum of the reprojection error
        used = np.nonzero(visible[0, :, n].numpy())[0]

        def residual(p, used=used, n=n):
            xc = np.einsum("cij,j->ci", R[used], p) + t[used]
            pix = np.einsum("cij,cj->ci", K[used], xc / xc[:, 2:3])[:, :2]
            return (pix - uv[0, used, n].numpy()).ravel()

        opt = least_squares(residual, X[0, n].numpy(), xtol=1e-15, ftol=1e-15, gtol=1e-15).x
        np.testing.assert_allclose(tracks.points[0, n].numpy(), opt, atol=1e-8)
        rms = np.sqrt((residual(opt).reshape(-1, 2) ** 2).sum(-1).mean())
        assert abs(tracks.reprojection_error[0, n].item() - rms) < 1e-6


def test_accuracy_at_half_a_pixel():
    """0.5 px noise, 8 cameras, f = 1000 px at ~2.2 m: measured RMS 3-D error 0.92 mm (seed 0)."""
    cams = ring(dtype=torch.float32)
    X = cloud(4, 250, dtype=torch.float32)
    uv, visible = observe(cams, X, noise_px=0.5)
    tracks = triangulate(cams, uv, visible)
    err = (tracks.points - X).norm(dim=-1)
    rms = err.square().mean().sqrt().item()
    print(f"RMS 3-D error at 0.5 px: {rms * 1000:.3f} mm, noise estimate {tracks.pixel_noise_px:.3f} px")
    assert tracks.present.all() and not tracks.dropped.any()
    assert 0.5e-3 < rms < 1.3e-3
    assert abs(tracks.pixel_noise_px - 0.5) < 0.05
    # sigma is the worst-direction standard deviation: errors beyond 4.5 sigma (3-D) are rare
    z = err / tracks.sigma
    assert (z > 4.5).float().mean().item() < 0.01
    assert 0.8 < z.median().item() < 2.0
    # the covariance is the error's: e^T Sigma^-1 e is chi-square with 3 degrees of freedom
    cov = tracks.covariance.double()
    assert torch.allclose(cov, cov.transpose(-1, -2), atol=1e-12)
    assert torch.allclose(torch.linalg.eigvalsh(cov)[..., -1].sqrt(), tracks.sigma.double(), rtol=1e-4)
    e = (tracks.points - X).double()
    m = torch.einsum("fni,fnij,fnj->fn", e, torch.linalg.inv(cov), e)
    print(f"Mahalanobis^2 mean {m.mean().item():.3f} (3), median {m.median().item():.3f} (2.366)")
    assert 2.7 < m.mean().item() < 3.35 and 2.15 < m.median().item() < 2.65  # 3.22, 2.52 measured (1000 points)


@pytest.mark.parametrize("views", [2, 3, 8])
def test_noise_estimate_is_unbiased_however_many_views(views):
    """Studentised residuals: with two views a point leaves one residual degree of freedom of four
    components; the mean-leverage rescaling that ignores this read 0.34 px for 0.5 px."""
    cams = ring(C=8)
    X = cloud(2, 1500, seed=21)
    uv, visible = observe(cams, X, noise_px=0.5, seed=22)
    g = torch.Generator().manual_seed(23)
    keep = torch.rand(visible.shape, generator=g).argsort(1) < views  # (F, C, N): exactly `views` cameras
    tracks = triangulate(cams, uv, visible & keep)
    assert tracks.views.sum(1).eq(views).all()
    assert abs(tracks.pixel_noise_px - 0.5) < 0.015


def test_wrong_click_is_dropped_and_point_retriangulated(device):
    cams = ring(device=device)
    X = cloud(2, 30, seed=1, device=device)
    uv, visible = observe(cams, X, noise_px=0.3, seed=2)
    uv[1, 3, 7, 0] += 30.0  # a wrong click in camera 3
    uv[0, 5, 12] += torch.tensor([-12.0, 20.0], dtype=uv.dtype, device=device)
    tracks = triangulate(cams, uv, visible)
    expected = torch.zeros_like(visible)
    expected[1, 3, 7] = expected[0, 5, 12] = True
    assert torch.equal(tracks.dropped, expected)
    assert not tracks.views[1, 3, 7] and not tracks.views[0, 5, 12]
    assert tracks.views.sum().item() == visible.sum().item() - 2
    err = (tracks.points - X).norm(dim=-1)
    assert err[1, 7].item() < 2e-3 and err[0, 12].item() < 2e-3
    assert tracks.reprojection_error[1, 7].item() < 1.0
    # without the outlier test the wrong click pulls the point off by centimetres
    plain = triangulate(cams, uv, visible, TriangulationConfig(max_outlier_rounds=0))
    assert (plain.points[1, 7] - X[1, 7]).norm().item() > 5e-3


def test_two_wrong_clicks_on_one_point():
    cams = ring(C=8)
    X = cloud(1, 10, seed=8)
    uv, visible = observe(cams, X, noise_px=0.2, seed=9)
    uv[0, 1, 4, 1] += 25.0
    uv[0, 6, 4, 0] -= 40.0
    tracks = triangulate(cams, uv, visible)
    assert tracks.dropped[0, :, 4].nonzero().squeeze(1).tolist() == [1, 6]
    assert (tracks.points[0, 4] - X[0, 4]).norm().item() < 2e-3
    one = triangulate(cams, uv, visible, TriangulationConfig(max_outlier_rounds=1))
    assert one.dropped[0, :, 4].sum().item() == 1


def test_points_with_gaps_are_missing_not_errors():
    cams = ring(C=6)
    X = cloud(4, 6, seed=10)
    uv, visible = observe(cams, X)
    visible[:, :, 0] = False  # never seen
    visible[:, 1:, 1] = False  # one view only
    visible[:, 2:, 2] = False  # exactly two views
    visible[1:3, :, 3] = False  # missing in frames 1 and 2
    visible[2, 1:, 4] = False  # one view in frame 2
    uv = torch.where(visible[..., None], uv, float("nan"))
    tracks = triangulate(cams, uv, visible)
    expect = torch.ones(4, 6, dtype=torch.bool)
    expect[:, :2] = False
    expect[1:3, 3] = False
    expect[2, 4] = False
    assert torch.equal(tracks.present, expect)
    assert torch.isnan(tracks.points[~expect]).all() and torch.isnan(tracks.sigma[~expect]).all()
    assert not tracks.rejected.any()
    assert not tracks.views[:, :, :2].any()
    err = (tracks.points - X).norm(dim=-1)[expect]
    assert err.max().item() < 1e-9
    assert (tracks.sigma[:, 2] > tracks.sigma[:, 5]).all()  # two views: less certain than six


def test_point_behind_a_camera_is_rejected():
    cams = ring(C=4)
    centre = cams.centres()[0]
    behind = centre + 0.5 * (centre - torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64))
    X = torch.stack([torch.tensor([0.1, 0.0, 0.5], dtype=torch.float64), behind])[None]  # (1, 2, 3)
    uv, z = cams.project(X)
    assert z[0, 0, 1] < 0
    visible = torch.ones(1, 4, 2, dtype=torch.bool)
    tracks = triangulate(cams, uv, visible)
    assert tracks.present[0].tolist() == [True, False]
    assert tracks.rejected[0].tolist() == [False, True]
    assert torch.isnan(tracks.points[0, 1]).all()


def test_bad_inputs_raise_clear_errors():
    cams = ring(C=3)
    X = cloud(2, 4)
    uv, visible = observe(cams, X)
    with pytest.raises(ShapeError, match=r"uv: expected shape \(F, 3, N, 2\), got \(2, 3, 4\)"):
        triangulate(cams, uv[..., 0], visible)
    with pytest.raises(ShapeError, match=r"uv: expected shape"):
        triangulate(cams, uv[:, :2], visible[:, :2])
    with pytest.raises(ShapeError, match=r"visible: expected shape \(2, 3, 4\), got \(2, 3, 3\)"):
        triangulate(cams, uv, visible[..., :3])
    with pytest.raises(ShapeError, match="visible: expected dtype torch.bool"):
        triangulate(cams, uv, visible.float())
    with pytest.raises(ShapeError, match="uv: expected a floating-point tensor"):
        triangulate(cams, uv.long(), visible)
    bad = uv.clone()
    bad[1, 2, 3, 0] = float("nan")
    with pytest.raises(ShapeError, match="finite pixels wherever visible.*frame 1, camera 2, point 3"):
        triangulate(cams, bad, visible)
    hidden = visible.clone()
    hidden[1, 2, 3] = False
    assert triangulate(cams, bad, hidden).present[1, 3]  # NaN where not visible is fine
    with pytest.raises(ShapeError, match="cameras: expected a torchseg.Cameras"):
        triangulate(cams.K, uv, visible)
    with pytest.raises(ShapeError, match="point_ids: expected 4 ids, got 2"):
        triangulate(cams, uv, visible, point_ids=("a", "b"))
    with pytest.raises(ConfigError, match="min_views: expected an integer >= 2, got 1"):
        TriangulationConfig(min_views=1)
    with pytest.raises(ConfigError, match="outlier_px"):
        TriangulationConfig(outlier_px=-1.0)
    with pytest.raises(ConfigError, match="pixel_noise_px"):
        TriangulationConfig(pixel_noise_px=0.0)


def test_empty_and_tiny_inputs():
    cams = ring(C=3)
    for F, N in ((0, 5), (3, 0), (0, 0)):
        uv = torch.zeros(F, 3, N, 2, dtype=torch.float64)
        tracks = triangulate(cams, uv, torch.zeros(F, 3, N, dtype=torch.bool))
        assert tracks.points.shape == (F, N, 3) and tracks.views.shape == (F, 3, N)
        assert tracks.sigma.shape == (F, N) and not tracks.present.any()
    X = cloud(1, 1)
    uv, visible = observe(cams, X)
    one = triangulate(cams, uv, visible, point_ids=["p"])
    assert one.point_ids == ("p",) and (one.points - X).abs().max() < 1e-9


def test_small_chunks_give_the_same_result():
    cams = ring(C=6)
    X = cloud(3, 50, seed=11)
    uv, visible = observe(cams, X, noise_px=0.5, seed=12)
    uv[2, 4, 9, 1] += 30.0
    full = triangulate(cams, uv, visible)
    chunked = triangulate(cams, uv, visible, TriangulationConfig(chunk_bytes=1))
    for field in ("points", "present", "views", "dropped", "reprojection_error", "sigma", "covariance"):
        a, b = getattr(full, field), getattr(chunked, field)
        assert torch.allclose(a.double(), b.double(), atol=1e-10, equal_nan=True), field


def test_gradient_through_triangulation():
    cams = ring(C=4)
    X = cloud(1, 2, seed=13)
    uv, visible = observe(cams, X, noise_px=0.5, seed=14)
    uv = uv.clone().requires_grad_(True)
    cfg = TriangulationConfig(max_outlier_rounds=0)
    assert torch.autograd.gradcheck(lambda u: triangulate(cams, u, visible, cfg).points, (uv,))


def test_tracks_from_points3d_and_scene_tracks():
    X = cloud(3, 4)
    X[1, 2] = float("nan")
    tracks = tracks_from_points3d(X, sigma=0.002, point_ids=list("abcd"))
    assert tracks.present.sum().item() == 11 and not tracks.present[1, 2]
    assert tracks.views.shape == (3, 0, 4) and torch.isnan(tracks.reprojection_error).all()
    assert tracks.sigma[0, 0].item() == 0.002 and torch.isnan(tracks.sigma[1, 2])
    assert torch.equal(tracks.covariance[0, 0], 0.002**2 * torch.eye(3, dtype=torch.float64))
    assert torch.isnan(tracks.covariance[1, 2]).all()
    assert tracks.covariances() is tracks.covariance
    assert torch.equal(dataclasses.replace(tracks, covariance=None).covariances()[0, 3], tracks.covariance[0, 3])
    per_point = tracks_from_points3d(X, sigma=torch.full((3, 4), 0.001, dtype=torch.float64))
    assert per_point.sigma[2, 3].item() == 0.001
    partial = X.clone()
    partial[0, 1, 2] = float("nan")
    with pytest.raises(ShapeError, match="all three coordinates or none"):
        tracks_from_points3d(partial)
    with pytest.raises(ShapeError, match=r"sigma: expected shape \(3, 4\)"):
        tracks_from_points3d(X, sigma=torch.zeros(4))
    with pytest.raises(ShapeError, match="sigma: expected values >= 0"):
        tracks_from_points3d(X, sigma=-1.0)

    syn = make_scene("arm", "small", frames=3)
    triangulated = scene_tracks(syn.scene)
    assert (triangulated.points - syn.truth.points3d).norm(dim=-1).max() < 1e-4
    given = scene_tracks(dataclasses.replace(syn.scene, points3d=syn.truth.points3d),
                         TriangulationConfig(points3d_sigma_m=0.001))
    assert torch.equal(given.points, syn.truth.points3d) and given.point_ids == syn.scene.point_ids
    assert given.sigma.unique().tolist() == [pytest.approx(0.001)]


def test_tracks_to_device_and_checks(device):
    tracks = tracks_from_points3d(cloud(2, 3)).to(device, torch.float32)
    assert tracks.points.device.type == device.type and tracks.points.dtype == torch.float32
    assert tracks.present.dtype == torch.bool
    with pytest.raises(ShapeError, match="present: expected dtype torch.bool"):
        dataclasses.replace(tracks, present=tracks.present.float())
    with pytest.raises(ShapeError, match=r"sigma: expected shape \(2, 3\)"):
        dataclasses.replace(tracks, sigma=tracks.sigma[:1])
    assert tracks.covariance.device.type == device.type and tracks.covariance.dtype == torch.float32
    with pytest.raises(ShapeError, match=r"covariance: expected shape \(2, 3, 3, 3\)"):
        dataclasses.replace(tracks, covariance=tracks.covariance[..., 0])
    assert isinstance(tracks, Tracks)


@pytest.mark.parametrize("preset", ["arm", "arm_hand", "chain", "humanoid"])
def test_presets_against_true_points(preset):
    syn = make_scene(preset, "small", noise_px=0.0)
    sc = syn.scene
    tracks = triangulate(sc.cameras, sc.uv, sc.visible, point_ids=sc.point_ids)
    expect = sc.visible.sum(1) >= 2
    assert torch.equal(tracks.present, expect)
    err = (tracks.points - syn.truth.points3d).norm(dim=-1)[expect]
    assert err.max().item() < 1e-4
    assert not tracks.dropped.any()
