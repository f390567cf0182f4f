import math
import warnings

import numpy as np
import pytest
import torch

from torchseg.errors import ConfigError, ShapeError
from torchseg.motion import axis_angle_to_matrix
from torchseg.scoring import OccupancyTarget, score_rigid_motions

ORIGIN = (0.1, -0.2, 0.3)
VS = 0.02


def _scene(seed=0, shape=(12, 9, 15), V=300, K=40, dtype=torch.float64, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    occ = torch.rand(shape, generator=g) < 0.5
    origin = torch.tensor(ORIGIN, dtype=dtype)
    extent = torch.tensor(shape, dtype=dtype) * VS
    # points spill a few voxels past every face so that "outside the grid" is exercised
    points = origin + (torch.rand(V, 3, generator=g, dtype=dtype) * 1.4 - 0.2) * extent
    R = axis_angle_to_matrix(torch.randn(K, 3, generator=g, dtype=dtype) * 0.3)
    c = points.mean(0)
    t = c - R @ c + torch.randn(K, 3, generator=g, dtype=dtype) * 2 * VS
    return occ.to(device), origin.to(device), points.to(device), R.to(device), t.to(device)


def _loop_scores(points, R, t, occ, origin, weights=None, values=None):
    """What a user writes first: one candidate at a time, numpy over the points."""
    P, occ_np, o = points.cpu().numpy(), occ.cpu().numpy().astype(float), origin.cpu().numpy()
    w = np.ones(len(P)) if weights is None else weights.cpu().numpy()
    shape = np.array(occ_np.shape)
    out = []
    for Rk, tk in zip(R.cpu().numpy(), t.cpu().numpy(), strict=True):
        idx = np.floor((P @ Rk.T + tk - o) / VS + 0.5).astype(int)
        inside = ((idx >= 0) & (idx < shape)).all(1)
        s = np.zeros(len(P))
        s[inside] = occ_np[idx[inside, 0], idx[inside, 1], idx[inside, 2]]
        if values is None:
            out.append((w * s).sum() / w.sum())
        else:
            out.append(1 - (w * (s - values.cpu().numpy()) ** 2).sum() / w.sum())
    return torch.tensor(out, dtype=torch.float64)


def _trilinear_loop(points, occ, origin):
    """Trilinear interpolation with zero outside the grid, corner by corner, in numpy."""
    u = ((points - origin) / VS).cpu().numpy()
    occ_np = occ.cpu().numpy().astype(float)
    out = np.zeros(len(u))
    base = np.floor(u).astype(int)
    frac = u - base
    for corner in np.ndindex(2, 2, 2):
        idx = base + np.array(corner)
        w = np.prod(np.where(np.array(corner), frac, 1 - frac), axis=1)
        ok = ((idx >= 0) & (idx < np.array(occ_np.shape))).all(1)
        out[ok] += w[ok] * occ_np[idx[ok, 0], idx[ok, 1], idx[ok, 2]]
    return torch.from_numpy(out)


def test_nearest_equals_loop(device):
    occ, origin, points, R, t = _scene(device=device)
    got = score_rigid_motions(points, R, t, occ, origin, VS)
    assert got.shape == (40,) and got.dtype == torch.float64 and got.device.type == device.type
    torch.testing.assert_close(got.cpu(), _loop_scores(points, R, t, occ, origin), rtol=0, atol=1e-12)
    assert float(got.min()) > 0 and float(got.std()) > 0.01  # scores that differ between candidates


def test_nearest_weighted_and_values_equal_loop(device):
    occ, origin, points, R, t = _scene(seed=1, device=device)
    g = torch.Generator().manual_seed(5)
    w = torch.rand(points.shape[0], generator=g, dtype=torch.float64).to(device)
    v = (torch.rand(points.shape[0], generator=g, dtype=torch.float64) < 0.7).double().to(device)
    got = score_rigid_motions(points, R, t, occ, origin, VS, weights=w)
    torch.testing.assert_close(got.cpu(), _loop_scores(points, R, t, occ, origin, w), rtol=0, atol=1e-12)
    got = score_rigid_motions(points, R, t, occ, origin, VS, weights=w, values=v)
    torch.testing.assert_close(got.cpu(), _loop_scores(points, R, t, occ, origin, w, v), rtol=0, atol=1e-12)


def test_nearest_float32_matches_loop_up_to_rounding_ties():
    # float32 may put a point exactly on a cell face on the other side than float64 does
    occ, origin, points, R, t = _scene(seed=2, V=2000, K=30)
    got = score_rigid_motions(points.float(), R.float(), t.float(), occ, origin.float(), VS)
    assert got.dtype == torch.float32
    diff = (got.double() - _loop_scores(points, R, t, occ, origin)).abs()
    assert float(diff.max()) <= 2 / 2000 + 1e-6


def test_chunking_does_not_change_scores():
    occ, origin, points, R, t = _scene(seed=3)
    ref = score_rigid_motions(points, R, t, occ, origin, VS)
    # a mean over other chunks sums in another order: equal up to float64 rounding, not bit for bit
    for kwargs in ({"block_evaluations": 1}, {"block_evaluations": 777}, {"chunk_bytes": 1}):
        # the same voxels are read; only the weighted sum's order may follow the block's shape
        torch.testing.assert_close(score_rigid_motions(points, R, t, occ, origin, VS, **kwargs), ref, rtol=0,
                                   atol=1e-13)
    tri = score_rigid_motions(points, R, t, occ, origin, VS, mode="trilinear")
    small = score_rigid_motions(points, R, t, occ, origin, VS, mode="trilinear", chunk_bytes=1)
    torch.testing.assert_close(small, tri, rtol=0, atol=1e-14)


def test_trilinear_matches_corner_loop(device):
    occ, origin, points, R, t = _scene(seed=4, K=5, device=device)
    got = score_rigid_motions(points, R, t, occ, origin, VS, mode="trilinear")
    expected = torch.stack([_trilinear_loop(points @ R[k].T + t[k], occ, origin).mean() for k in range(5)])
    torch.testing.assert_close(got.cpu(), expected, rtol=0, atol=1e-12)


def test_trilinear_align_corners_convention():
    # voxel centres at origin + VS * index, so align_corners=True: a centre samples exactly
    # its voxel, a midpoint averages two, half a voxel past the last centre gives half
    occ = torch.zeros(3, 1, 4, dtype=torch.bool)  # a size-1 axis must work too
    occ[2, 0, 3] = True
    occ[1, 0, 3] = True
    origin = torch.tensor(ORIGIN, dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64)[None]

    def at(index):
        p = origin + VS * torch.tensor([index], dtype=torch.float64)
        return float(score_rigid_motions(p, eye, torch.zeros(1, 3, dtype=torch.float64), occ, origin, VS,
                                         mode="trilinear")[0])

    assert at([2, 0, 3]) == pytest.approx(1.0, abs=1e-12)
    assert at([0, 0, 3]) == pytest.approx(0.0, abs=1e-12)
    assert at([1.5, 0, 3]) == pytest.approx(1.0, abs=1e-12)
    assert at([0.5, 0, 3]) == pytest.approx(0.5, abs=1e-12)
    assert at([2, 0, 3.5]) == pytest.approx(0.5, abs=1e-12)  # half a voxel past the last centre
    assert at([2.5, 0, 3]) == pytest.approx(0.5, abs=1e-12)
    assert at([2, 0.25, 3]) == pytest.approx(0.75, abs=1e-12)  # off the single-voxel axis
    assert at([3, 0, 3]) == pytest.approx(0.0, abs=1e-12)
    assert at([2, 0, 4.2]) == pytest.approx(0.0, abs=1e-12)


def test_nearest_cell_faces_and_outside():
    occ = torch.zeros(3, 3, 3, dtype=torch.bool)
    occ[2, 2, 2] = True
    origin = torch.zeros(3, dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64)[None]

    def at(index):
        p = VS * torch.tensor([index], dtype=torch.float64)
        return float(score_rigid_motions(p, eye, torch.zeros(1, 3, dtype=torch.float64), occ, origin, VS)[0])

    assert at([2, 2, 2]) == 1.0
    assert at([2.49, 1.5, 2.2]) == 1.0  # cell [i - 1/2, i + 1/2): the lower face belongs to i
    assert at([2.51, 2, 2]) == 0.0  # beyond the last cell: outside the grid
    assert at([2, 1.49, 2]) == 0.0


def test_trilinear_agrees_with_nearest_at_lattice_motions():
    occ, origin, _, _, _ = _scene(seed=5)
    idx = torch.stack(torch.meshgrid(*[torch.arange(n) for n in occ.shape], indexing="ij"), -1).reshape(-1, 3)
    points = origin + VS * idx.double()
    shifts = torch.tensor([[0, 0, 0], [1, 0, 0], [0, -2, 1], [3, 1, -1]], dtype=torch.float64) * VS
    R = torch.eye(3, dtype=torch.float64).expand(4, 3, 3)
    near = score_rigid_motions(points, R, shifts, occ, origin, VS)
    tri = score_rigid_motions(points, R, shifts, occ, origin, VS, mode="trilinear")
    torch.testing.assert_close(tri, near, rtol=0, atol=1e-12)
    assert float(near[0]) == pytest.approx(float(occ.double().mean()), abs=1e-12)


def test_trilinear_gradcheck():
    occ, origin, points, R, t = _scene(seed=6, V=25, K=3)
    soft = torch.rand(occ.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    R = R.clone().requires_grad_(True)
    t = t.clone().requires_grad_(True)
    w = torch.rand(25, generator=torch.Generator().manual_seed(2), dtype=torch.float64)

    def f(R, t):
        return score_rigid_motions(points, R, t, soft, origin, VS, mode="trilinear", weights=w)

    assert torch.autograd.gradcheck(f, (R, t), eps=1e-7, atol=1e-5)
    v = torch.rand(25, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    assert torch.autograd.gradcheck(
        lambda R, t: score_rigid_motions(points, R, t, soft, origin, VS, mode="trilinear", values=v), (R, t),
        eps=1e-7, atol=1e-5)


def test_float_occupancy_nearest_gathers_values():
    occ = torch.tensor([[[0.25, 0.75]]], dtype=torch.float64)  # (1, 1, 2)
    origin = torch.zeros(3, dtype=torch.float64)
    p = torch.tensor([[0, 0, 0], [0, 0, VS]], dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64)[None]
    got = score_rigid_motions(p, eye, torch.zeros(1, 3, dtype=torch.float64), occ, origin, VS)
    assert float(got[0]) == pytest.approx(0.5)


def test_sample_matches_scores():
    occ, origin, points, _, _ = _scene(seed=7, V=40)
    target = OccupancyTarget(occ, origin, VS, dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64)[None]
    zero = torch.zeros(1, 3, dtype=torch.float64)
    for mode in ("nearest", "trilinear"):
        one_by_one = torch.stack([score_rigid_motions(points[i:i + 1], eye, zero, occ, origin, VS, mode=mode)[0]
                                  for i in range(40)])  # 40 points: a reference, not a hot path
        torch.testing.assert_close(target.sample(points, mode), one_by_one, rtol=0, atol=1e-12)


def test_empty_and_tiny_inputs():
    occ, origin, points, R, t = _scene(seed=8, K=4)
    empty = score_rigid_motions(points[:0], R, t, occ, origin, VS)
    assert empty.shape == (4,) and float(empty.abs().sum()) == 0
    none = score_rigid_motions(points, R[:0], t[:0], occ, origin, VS)
    assert none.shape == (0,)
    zeros = torch.zeros(points.shape[0], dtype=torch.float64)
    zero_w = score_rigid_motions(points, R, t, occ, origin, VS, weights=zeros)
    assert float(zero_w.abs().sum()) == 0
    one = score_rigid_motions(points[:1], R[:1], t[:1], occ, origin, VS)
    torch.testing.assert_close(one, _loop_scores(points[:1], R[:1], t[:1], occ, origin), rtol=0, atol=0)
    tiny = torch.ones(1, 1, 1, dtype=torch.bool)
    at_centre = score_rigid_motions(origin[None], R[:1] * 0 + torch.eye(3, dtype=torch.float64),
                                    torch.zeros(1, 3, dtype=torch.float64), tiny, origin, VS, mode="trilinear")
    assert float(at_centre[0]) == pytest.approx(1.0)


def test_inputs_not_modified():
    occ, origin, points, R, t = _scene(seed=9)
    copies = [x.clone() for x in (occ, origin, points, R, t)]
    score_rigid_motions(points, R, t, occ, origin, VS)
    score_rigid_motions(points, R, t, occ, origin, VS, mode="trilinear")
    for a, b in zip(copies, (occ, origin, points, R, t), strict=True):
        assert torch.equal(a, b)


def test_bad_inputs_raise():
    occ, origin, points, R, t = _scene(seed=10, K=3)
    with pytest.raises(ShapeError, match=r"R: expected shape \(K, 3, 3\), got \(3, 3, 4\)"):
        score_rigid_motions(points, torch.zeros(3, 3, 4, dtype=torch.float64), t, occ, origin, VS)
    with pytest.raises(ShapeError, match="same K"):
        score_rigid_motions(points, R, t[:2], occ, origin, VS)
    with pytest.raises(ShapeError, match=r"points: expected shape \(V, 3\)"):
        score_rigid_motions(points[:, :2], R, t, occ, origin, VS)
    with pytest.raises(ShapeError, match=r"occupancy: expected shape \(X, Y, Z\), got \(12, 9\)"):
        score_rigid_motions(points, R, t, occ[..., 0], origin, VS)
    with pytest.raises(ShapeError, match=r"weights: expected shape"):
        score_rigid_motions(points, R, t, occ, origin, VS, weights=torch.ones(5, dtype=torch.float64))
    with pytest.raises(ShapeError, match="non-negative"):
        score_rigid_motions(points, R, t, occ, origin, VS, weights=-torch.ones(points.shape[0], dtype=torch.float64))
    with pytest.raises(ShapeError, match=r"values in \[0, 1\]"):
        score_rigid_motions(points, R, t, occ, origin, VS, values=torch.full((points.shape[0],), 2.0,
                                                                             dtype=torch.float64))
    with pytest.raises(ShapeError, match=r"float values in \[0, 1\]"):
        score_rigid_motions(points, R, t, occ.double() * 3, origin, VS)
    with pytest.raises(ShapeError, match="dtype bool or floating"):
        score_rigid_motions(points, R, t, occ.long(), origin, VS)
    with pytest.raises(ShapeError, match="voxel_size"):
        score_rigid_motions(points, R, t, occ, origin, 0.0)
    with pytest.raises(ShapeError, match=r"origin: expected shape \(3\), got \(2,\)"):
        score_rigid_motions(points, R, t, occ, origin[:2], VS)
    bad = points.clone()
    bad[3, 1] = math.nan
    with pytest.raises(ShapeError, match="non-finite"):
        score_rigid_motions(bad, R, t, occ, origin, VS)
    with pytest.raises(ConfigError, match=r"mode: expected one of \('nearest', 'trilinear'\), got 'cubic'"):
        score_rigid_motions(points, R, t, occ, origin, VS, mode="cubic")
    with pytest.raises(ConfigError, match="backend"):
        score_rigid_motions(points, R, t, occ, origin, VS, backend="numba")


@pytest.mark.slow
def test_compiled_backend_equals_eager():
    # pays one torch.compile (about 10-30 s, cached on disk across runs); skipped where it cannot compile
    occ, origin, points, R, t = _scene(seed=11, V=333, K=70)
    eager = score_rigid_motions(points.float(), R.float(), t.float(), occ, origin.float(), VS)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        compiled = score_rigid_motions(points.float(), R.float(), t.float(), occ, origin.float(), VS,
                                       backend="compiled")
    if any("torch.compile failed" in str(r.message) for r in record):
        pytest.skip("torch.compile is not usable here")
    torch.testing.assert_close(compiled, eager, rtol=0, atol=1e-6)
    args = (points.float(), R.float(), t.float(), occ, origin.float(), VS)
    v = (torch.arange(333) % 3 == 0).float()
    torch.testing.assert_close(score_rigid_motions(*args, values=v, backend="compiled"),
                               score_rigid_motions(*args, values=v), rtol=0, atol=1e-6)


def test_cached_target_is_shared_until_the_tensor_changes():
    from torchseg.scoring import OccupancyTarget

    occ = torch.zeros(4, 5, 6)
    a = OccupancyTarget.cached(occ, (0.0, 0.0, 0.0), 0.1)
    assert OccupancyTarget.cached(occ, (0.0, 0.0, 0.0), 0.1) is a
    assert OccupancyTarget.cached(occ, (0.0, 0.0, 0.0), 0.2) is not a  # another grid
    assert OccupancyTarget.cached(occ.clone(), (0.0, 0.0, 0.0), 0.1) is not a  # another tensor
    occ[1, 2, 3] = 1.0  # an in-place change
    b = OccupancyTarget.cached(occ, (0.0, 0.0, 0.0), 0.1)
    assert b is not a and float(b.sample(torch.tensor([[0.1, 0.2, 0.3]]))[0]) == 1.0


def _regions(seed=12, sizes=(300, 57, 1, 180), K=20, dtype=torch.float64):
    """Regions of several sizes over one occupancy, each with its own K candidates."""
    occ, origin, _, _, _ = _scene(seed=seed, dtype=dtype)
    g = torch.Generator().manual_seed(seed + 100)
    regions, Rs, ts = [], [], []
    for i, V in enumerate(sizes):
        _, _, points, R, t = _scene(seed=seed + 1 + i, V=max(V, 1), K=K, dtype=dtype)  # V = 0: an empty region
        regions.append(points[:V])
        Rs.append(R)
        ts.append(t + torch.randn(K, 3, generator=g, dtype=dtype) * VS)
    return occ, origin, regions, torch.stack(Rs), torch.stack(ts)


def _padded(regions, fill=math.nan):
    V = max(p.shape[0] for p in regions)
    points = torch.full((len(regions), V, 3), fill, dtype=regions[0].dtype)
    mask = torch.zeros(len(regions), V, dtype=torch.bool)
    for b, p in enumerate(regions):
        points[b, :len(p)] = p
        mask[b, :len(p)] = True
    return points, mask


@pytest.mark.parametrize("mode", ["nearest", "trilinear"])
def test_batch_of_regions_equals_the_per_region_loop(device, mode):
    occ, origin, regions, R, t = _regions()
    occ, origin, R, t = occ.to(device), origin.to(device), R.to(device), t.to(device)
    regions = [p.to(device) for p in regions]
    loop = torch.stack([score_rigid_motions(p, R[b], t[b], occ, origin, VS, mode=mode)
                        for b, p in enumerate(regions)])  # (B, K)
    listed = score_rigid_motions(regions, R, t, occ, origin, VS, mode=mode)
    assert listed.shape == (4, 20) and listed.dtype == torch.float64 and listed.device.type == device.type
    torch.testing.assert_close(listed, loop, rtol=0, atol=1e-12)
    points, mask = _padded([p.cpu() for p in regions])  # NaN where padded: the mask hides it
    masked = score_rigid_motions(points.to(device), R, t, occ, origin, VS, mode=mode, mask=mask.to(device))
    torch.testing.assert_close(masked, loop, rtol=0, atol=1e-12)
    assert float(loop.std(1).min()) > 0.01  # every region's candidates score differently
    if mode == "nearest":
        torch.testing.assert_close(loop[0].cpu(), _loop_scores(regions[0], R[0], t[0], occ, origin), rtol=0,
                                   atol=1e-12)


@pytest.mark.parametrize("mode", ["nearest", "trilinear"])
def test_batch_weights_and_values_equal_the_loop(mode):
    occ, origin, regions, R, t = _regions(seed=20, sizes=(120, 40, 75))
    g = torch.Generator().manual_seed(21)
    w = [torch.rand(len(p), generator=g, dtype=torch.float64) for p in regions]
    v = [(torch.rand(len(p), generator=g, dtype=torch.float64) < 0.6).double() for p in regions]
    loop = torch.stack([score_rigid_motions(p, R[b], t[b], occ, origin, VS, mode=mode, weights=w[b], values=v[b])
                        for b, p in enumerate(regions)])
    got = score_rigid_motions(regions, R, t, occ, origin, VS, mode=mode, weights=w, values=v)
    torch.testing.assert_close(got, loop, rtol=0, atol=1e-12)
    points, mask = _padded(regions, fill=0.0)
    wp, vp = _padded([x[:, None].expand(-1, 3) for x in w], 0.0)[0][..., 0], _padded(
        [x[:, None].expand(-1, 3) for x in v], 0.0)[0][..., 0]
    got = score_rigid_motions(points, R, t, occ, origin, VS, mode=mode, weights=wp, values=vp, mask=mask)
    torch.testing.assert_close(got, loop, rtol=0, atol=1e-12)
    small = score_rigid_motions(regions, R, t, occ, origin, VS, mode=mode, weights=w, values=v, chunk_bytes=1,
                                block_evaluations=1)
    torch.testing.assert_close(small, loop, rtol=0, atol=1e-12)


def test_batch_float32_matches_loop_up_to_rounding_ties():
    occ, origin, regions, R, t = _regions(seed=30, sizes=(900, 400), dtype=torch.float64)
    loop = torch.stack([score_rigid_motions(p, R[b], t[b], occ, origin, VS) for b, p in enumerate(regions)])
    got = score_rigid_motions([p.float() for p in regions], R.float(), t.float(), occ, origin.float(), VS)
    assert got.dtype == torch.float32
    # float32 may put a point exactly on a cell face on the other side than float64 does
    assert float((got.double() - loop).abs().max()) <= 2 / 400 + 1e-6
    tri = score_rigid_motions([p.float() for p in regions], R.float(), t.float(), occ, origin.float(), VS,
                              mode="trilinear")
    tri_loop = torch.stack([score_rigid_motions(p, R[b], t[b], occ, origin, VS, mode="trilinear")
                            for b, p in enumerate(regions)])
    torch.testing.assert_close(tri.double(), tri_loop, rtol=0, atol=1e-4)


def test_batch_trilinear_gradients_equal_the_loop():
    occ, origin, regions, R, t = _regions(seed=40, sizes=(30, 12), K=3)
    soft = torch.rand(occ.shape, generator=torch.Generator().manual_seed(41), dtype=torch.float64)
    R1, t1 = R.clone().requires_grad_(True), t.clone().requires_grad_(True)
    score_rigid_motions(regions, R1, t1, soft, origin, VS, mode="trilinear").square().sum().backward()
    R2, t2 = R.clone().requires_grad_(True), t.clone().requires_grad_(True)
    sum(score_rigid_motions(p, R2[b], t2[b], soft, origin, VS, mode="trilinear").square().sum()
        for b, p in enumerate(regions)).backward()
    torch.testing.assert_close(R1.grad, R2.grad, rtol=0, atol=1e-10)
    torch.testing.assert_close(t1.grad, t2.grad, rtol=0, atol=1e-10)
    assert float(t1.grad.abs().max()) > 0


def test_batch_empty_regions_and_bad_inputs():
    occ, origin, regions, R, t = _regions(seed=50, sizes=(40, 0, 25), K=5)
    got = score_rigid_motions(regions, R, t, occ, origin, VS)
    assert got.shape == (3, 5) and float(got[1].abs().sum()) == 0 and float(got[0].sum()) > 0
    none = score_rigid_motions(regions, R[:, :0], t[:, :0], occ, origin, VS)
    assert none.shape == (3, 0)
    zero_w = score_rigid_motions(regions, R, t, occ, origin, VS,
                                 weights=[torch.zeros(len(p), dtype=torch.float64) for p in regions])
    assert float(zero_w.abs().sum()) == 0
    with pytest.raises(ShapeError, match=r"R: expected shape \(3, K, 3, 3\), got \(2, 5, 3, 3\)"):
        score_rigid_motions(regions, R[:2], t, occ, origin, VS)
    with pytest.raises(ShapeError, match="same K"):
        score_rigid_motions(regions, R, t[:, :4], occ, origin, VS)
    with pytest.raises(ShapeError, match=r"points\[1\]: expected shape \(V, 3\)"):
        score_rigid_motions([regions[0], regions[1][:, :2]], R[:2], t[:2], occ, origin, VS)
    points, mask = _padded(regions)
    with pytest.raises(ShapeError, match="non-finite"):
        score_rigid_motions(points, R, t, occ, origin, VS)  # NaN padding needs its mask
    with pytest.raises(ShapeError, match=r"mask: expected shape \(3, 40\), got \(3, 39\)"):
        score_rigid_motions(points, R, t, occ, origin, VS, mask=mask[:, :39])
    with pytest.raises(ShapeError, match="mask: only for a batch"):
        score_rigid_motions(regions[0], R[0], t[0], occ, origin, VS, mask=mask[0])
    with pytest.raises(ShapeError, match="weights: expected a list of 3"):
        score_rigid_motions(regions, R, t, occ, origin, VS, weights=torch.ones(3, 40, dtype=torch.float64))
    with pytest.raises(ConfigError, match="mode"):
        score_rigid_motions(regions, R, t, occ, origin, VS, mode="cubic")


class _NoSync:
    """Counts tensor -> Python conversions (host syncs on a device) while active."""

    NAMES = ("item", "__bool__", "__int__", "__float__", "__index__", "tolist", "numpy")

    def __init__(self, monkeypatch):
        self.calls = []
        for name in self.NAMES:
            original = getattr(torch.Tensor, name)
            monkeypatch.setattr(torch.Tensor, name, self._counted(name, original))

    def _counted(self, name, original):
        def counted(tensor, *args, **kwargs):
            self.calls.append(name)
            return original(tensor, *args, **kwargs)
        return counted


@pytest.mark.parametrize("mode", ["nearest", "trilinear"])
def test_score_makes_no_host_sync(monkeypatch, mode):
    occ, origin, points, R, t = _scene(V=200, K=30)
    weights = torch.rand(points.shape[0], dtype=points.dtype)
    region = OccupancyTarget(occ, origin, VS, dtype=points.dtype).region(points, weights, values=None)
    empty = OccupancyTarget(occ, origin, VS, dtype=points.dtype).region(points, torch.zeros_like(weights))
    expected = score_rigid_motions(points, R, t, occ, origin, VS, mode, weights)
    counter = _NoSync(monkeypatch)
    scores = region.score(R, t, mode, block_evaluations=1000)  # several blocks
    zero = empty.score(R, t, mode)
    assert counter.calls == []
    monkeypatch.undo()
    assert torch.allclose(scores, expected, atol=1e-12) and torch.equal(zero, torch.zeros_like(zero))


def test_nonfinite_candidates_are_refused_at_the_entry():
    occ, origin, points, R, t = _scene(V=50, K=5)
    bad = t.clone()
    bad[2, 1] = math.inf
    with pytest.raises(ShapeError, match=r"t: expected finite values, got a non-finite value at index \[2, 1\]"):
        score_rigid_motions(points, R, bad, occ, origin, VS)
    with pytest.raises(ShapeError, match=r"R: expected finite values"):
        score_rigid_motions(points.expand(2, -1, -1), R.expand(2, -1, -1, -1).clone().fill_(math.nan),
                            t.expand(2, -1, -1), occ, origin, VS)


def test_one_rounding_rule_for_the_voxel_a_point_lands_in():
    from torchseg.grid import VoxelGrid, nearest_index

    # halves round up, not to even as torch.round does: 0.5 -> 1, 1.5 -> 2, 2.5 -> 3, -0.5 -> 0
    u = torch.tensor([[0.5, 1.5, 2.5], [-0.5, 0.49, 1.51]], dtype=torch.float64)
    assert nearest_index(u).tolist() == [[1.0, 2.0, 3.0], [0.0, 0.0, 2.0]]
    assert torch.round(u).tolist() == [[0.0, 2.0, 2.0], [-0.0, 0.0, 2.0]]
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.25, (4, 4, 4))  # a binary step: the halves are exact
    points = grid.index_to_world(u.abs())
    assert grid.voxel_of(points).tolist() == [[1, 2, 3], [1, 0, 2]]
    # the scorer's nearest lookup lands in the same voxels
    occ = torch.zeros(4, 4, 4)
    ijk = grid.voxel_of(points)
    occ[ijk.unbind(-1)] = torch.tensor([0.25, 0.5])
    target = OccupancyTarget(occ, grid.origin, grid.voxel_size, dtype=torch.float64)
    assert target.sample(points, "nearest").tolist() == [0.25, 0.5]
