import math
import warnings

import numpy as np
import pytest
import torch

from torchseg.cameras import Cameras, look_at
from torchseg.errors import ConfigError, SceneError, ShapeError
from torchseg.grid import VoxelGrid
from torchseg.hull import (
    OUTSIDE_IMAGE,
    HullConfig,
    Views,
    _carve_coarse_to_fine,
    _Rig,
    carve,
    carve_dense,
    occupancy_fractions,
    scene_grid,
    visual_hull_fractions,
    visual_hulls,
    working_bounds,
)

DIST = (-0.25, 0.08, 0.002, -0.003, 0.01)
RULE_ID = "k{max_disagreeing_views}-{outside_image}-m{min_views}"
RULES = [dict(max_disagreeing_views=k, outside_image=o, min_views=m)
         for k in (0, 1) for o in OUTSIDE_IMAGE for m in (1, 2, 3)]


def ring_cameras(C=4, size=(64, 48), focal=60.0, dist=None, dtype=torch.float32, radius=1.5, target=(0, 0, 0)):
    a = torch.arange(C, dtype=torch.float64) * 2 * math.pi / C + 0.3
    eye = torch.stack([radius * torch.cos(a), radius * torch.sin(a), 0.4 + 0.2 * torch.sin(2 * a)], -1)
    R, t = look_at(eye, torch.tensor([target], dtype=torch.float64).expand(C, 3), torch.tensor([0.0, 0, 1]))
    W, H = size
    K = torch.tensor([[focal, 0, (W - 1) / 2], [0, focal, (H - 1) / 2], [0, 0, 1]], dtype=torch.float64)
    d = torch.zeros(C, 5, dtype=torch.float64) if dist is None else torch.tensor(dist, dtype=torch.float64).expand(C, 5)
    return Cameras(tuple(f"c{i}" for i in range(C)), K.expand(C, 3, 3).clone().to(dtype), R.to(dtype),
                   t.to(dtype), d.clone().to(dtype), ((W, H),) * C)


def blob_silhouettes(cameras, centre=(0.02, -0.01, 0.03), radii=(0.16, 0.1, 0.22), speckle=0.0, seed=0, points=20000):
    """Silhouettes (C, H, W) of points dense inside an ellipsoid, optionally with random flipped pixels."""
    g = torch.Generator().manual_seed(seed)
    p = torch.randn(points, 3, generator=g, dtype=torch.float64)
    p = p / p.norm(dim=-1, keepdim=True) * torch.rand(points, 1, generator=g, dtype=torch.float64) ** (1 / 3)
    p = p * torch.tensor(radii, dtype=torch.float64) + torch.tensor(centre, dtype=torch.float64)
    uv, z = cameras.to(dtype=torch.float64).project(p)
    H, W = cameras.image_size
    sil = torch.zeros(len(cameras), H, W, dtype=torch.bool)
    r = uv.round().long()
    for c, (w, h) in enumerate(cameras.resolution):
        ok = (z[c] > 0) & (r[c, :, 0] >= 0) & (r[c, :, 0] < w) & (r[c, :, 1] >= 0) & (r[c, :, 1] < h)
        sil[c, r[c, ok, 1], r[c, ok, 0]] = True
    if speckle:
        sil ^= torch.rand(sil.shape, generator=g) < speckle
    return sil


def reference_votes(cameras, silhouettes, grid):
    """Voxel by voxel, camera by camera, in plain numpy float64 (OpenCV k1, k2, p1, p2, k3 model).

    Returns, per voxel (X, Y, Z), how many cameras see it and how many of those say outside.
    """
    K, R, t, D = (getattr(cameras, n).double().numpy() for n in ("K", "R", "t", "dist"))
    sil = silhouettes.numpy()
    seen_count = np.zeros(grid.shape, dtype=int)
    out_count = np.zeros(grid.shape, dtype=int)
    for i, j, k in np.ndindex(*grid.shape):
        P = np.array(grid.origin) + grid.voxel_size * np.array([i, j, k], dtype=float)
        for c in range(len(cameras)):
            x, y, z = R[c] @ P + t[c]
            if z <= 0:
                continue
            x, y = x / z, y / z
            k1, k2, p1, p2, k3 = D[c][:5]
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
            xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            u = np.rint(K[c, 0, 0] * xd + K[c, 0, 2])
            v = np.rint(K[c, 1, 1] * yd + K[c, 1, 2])
            w, h = cameras.resolution[c]
            if 0 <= u <= w - 1 and 0 <= v <= h - 1:
                seen_count[i, j, k] += 1
                out_count[i, j, k] += not sil[c, int(v), int(u)]
    return seen_count, out_count


def reference_rule(seen, out, C, max_disagreeing_views=0, outside_image="abstain", min_views=2):
    enough = seen == C if outside_image == "empty" else True
    return enough & (seen >= min_views) & (out <= max_disagreeing_views)


def awkward_rig(dtype):
    """Three cameras: two that see parts of the grid (principal point off-centre, narrow), one inside the grid's box."""
    ring = ring_cameras(C=2, dist=DIST, dtype=torch.float64)
    eye = torch.tensor([[0.05, 0.03, 0.02]], dtype=torch.float64)
    R, t = look_at(eye, torch.tensor([[1.0, 0.2, 0.1]], dtype=torch.float64), torch.tensor([0.0, 0, 1]))
    K = torch.tensor([[[90.0, 0, 5.0], [0, 90.0, 23.5], [0, 0, 1]], [[400.0, 0, 31.5], [0, 400.0, 23.5], [0, 0, 1]],
                      [[40.0, 0, 20.0], [0, 40.0, 15.0], [0, 0, 1]]], dtype=torch.float64)
    cams = Cameras(("off-centre", "narrow", "inner"), K, torch.cat([ring.R, R]),
                   torch.cat([ring.t, t]), torch.cat([ring.dist, torch.tensor([[0.05, 0, 0, 0, 0]])]).double(),
                   ((64, 48), (64, 48), (40, 30)))
    return cams.to(dtype=dtype)


# projection ----------------------------------------------------------------------------


@pytest.mark.parametrize("dist", [None, DIST])
def test_projection_matches_cameras_project(dist, dtype):
    cams = ring_cameras(C=5, dist=dist, dtype=dtype)
    X = torch.rand(300, 3, dtype=dtype) - 0.5
    u, v, z = _Rig(cams, VoxelGrid((0, 0, 0), 0.1, (2, 2, 2)), HullConfig()).project(X)
    uv, depth = cams.project(X)
    tol = 1e-9 if dtype == torch.float64 else 2e-3
    torch.testing.assert_close(torch.stack([u, v], -1), uv, atol=tol, rtol=0)
    torch.testing.assert_close(z, depth, atol=tol * 1e-2, rtol=0)


def test_projection_is_independent_of_the_batch():
    cams = ring_cameras(C=8, dist=DIST)
    rig = _Rig(cams, VoxelGrid((0, 0, 0), 0.1, (2, 2, 2)), HullConfig())
    X = torch.rand(5003, 3) - 0.5
    full = torch.stack(rig.project(X))
    for start, n in ((0, 1), (17, 333), (4000, 1003)):
        assert torch.equal(torch.stack(rig.project(X[start:start + n])), full[:, :, start:start + n])


# the exact rule against the per-voxel reference ----------------------------------------------------------


@pytest.fixture(scope="module")
def reference_scene():
    cams = awkward_rig(torch.float64)
    grid = VoxelGrid((-0.22, -0.17, -0.12), 0.05, (10, 8, 6))
    sil = torch.stack([blob_silhouettes(cams, seed=0, speckle=0.02), blob_silhouettes(cams, seed=1, speckle=0.3)])
    sil[:, 2, 30:, :] = True  # padding beyond the 40x30 camera's image: must never be read
    sil[:, 2, :, 40:] = True
    votes = [reference_votes(cams, s, grid) for s in sil]
    return cams, grid, sil, votes


@pytest.mark.parametrize("rule", RULES, ids=lambda r: RULE_ID.format(**r))
def test_matches_per_voxel_reference(rule, reference_scene):
    cams, grid, sil, votes = reference_scene
    config = HullConfig(**rule)
    want = np.stack([reference_rule(seen, out, len(cams), **rule) for seen, out in votes])
    dense = carve_dense(cams, sil, grid, config)
    fine = carve(cams, sil, grid, replace_factor(config, 3))
    assert dense.shape == fine.shape == (2, 10, 8, 6)
    np.testing.assert_array_equal(dense.numpy(), want)
    np.testing.assert_array_equal(fine.numpy(), want)
    assert 0 < want.sum() < want.size  # the rule does something here


def test_reference_scene_is_awkward(reference_scene):
    """The reference test's rig has voxels behind a camera, off an image and seen by 0..3 cameras."""
    cams, grid, _, votes = reference_scene
    seen, out = votes[0]
    assert set(np.unique(seen)) == {0, 1, 2, 3}
    assert set(np.unique(out)) >= {0, 1, 2}
    depth = cams.to_camera(grid.centres(dtype=torch.float64).reshape(-1, 3))[..., 2]
    assert bool((depth[2] < 0).any()) and bool((depth[2] > 0).any())


def replace_factor(config, factor):
    from dataclasses import replace

    return replace(config, coarse_factor=factor)


# coarse to fine == dense --------------------------------------------------------------------


@pytest.fixture(scope="module")
def ring_scene():
    """Five distorted ring cameras, three frames: clean, lightly and heavily speckled silhouettes."""
    cams = ring_cameras(C=5, dist=DIST)
    return cams, torch.stack([blob_silhouettes(cams, seed=s, speckle=p) for s, p in ((0, 0), (1, 0.01), (2, 0.2))])


@pytest.mark.parametrize("shape,factor,budget", [
    ((20, 16, 18), 4, 2**16), ((17, 13, 11), 4, 2**28), ((9, 23, 5), 3, 2**20), ((11, 11, 11), 5, 2**28),
    ((3, 2, 7), 4, 2**28),
])
@pytest.mark.parametrize("rule", [RULES[1], RULES[5], RULES[10]],
                         ids=lambda r: RULE_ID.format(**r))
def test_coarse_to_fine_equals_dense(shape, factor, budget, rule, device, ring_scene):
    cams, sil = (x.to(device) for x in ring_scene)
    size = 0.6 / max(shape)
    grid = VoxelGrid((-0.3, -0.25, -0.28), size, shape)
    config = HullConfig(coarse_factor=factor, chunk_bytes=budget, **rule)  # 2**16: many chunks, slabs, frame batches
    dense = carve_dense(cams, sil, grid, config)
    fine, refined = _carve_coarse_to_fine(cams, sil, grid, config)
    assert fine.device == sil.device and fine.dtype == torch.bool
    assert torch.equal(fine, dense)
    assert refined <= len(sil) * grid.numel  # one pass per frame batch at most


def test_coarse_to_fine_equals_dense_near_and_behind_cameras():
    cams = awkward_rig(torch.float32)
    grid = VoxelGrid((-0.3, -0.25, -0.2), 0.017, (37, 29, 26))
    sil = torch.stack([blob_silhouettes(cams, seed=s, speckle=p) for s, p in ((0, 0.0), (3, 0.05))])
    for rule in RULES[::3]:
        config = HullConfig(coarse_factor=4, **rule)
        assert torch.equal(carve(cams, sil, grid, config), carve_dense(cams, sil, grid, config)), rule


@pytest.mark.parametrize("factor", [2, 3])
@pytest.mark.parametrize("rule", RULES[::2], ids=[RULE_ID.format(**r) for r in RULES[::2]])
def test_levels_match_per_voxel_reference_with_distortion_and_an_absent_view(rule, factor, reference_scene,
                                                                             monkeypatch):
    """Many levels on a small grid (one top cell of 16 or 24 voxels, halved down to the factor): each frame's
    hull is the per-voxel numpy reference's over the cameras that vote there."""
    import torchseg.hull as hull

    monkeypatch.setattr(hull, "_TOP_CELLS", 1)
    cams, grid, sil, votes = reference_scene
    absent = torch.tensor([[False, False, False], [False, True, False]])  # "narrow" abstains in frame 1
    config = HullConfig(coarse_factor=factor, **rule)
    got, refined = _carve_coarse_to_fine(cams, sil, grid, config, absent)
    want = [reference_rule(*votes[0], len(cams), **rule)]
    seen, out = reference_votes(cams.select([0, 2]), sil[1, [0, 2]], grid)
    want.append(reference_rule(seen, out, 2, **rule))
    np.testing.assert_array_equal(got.numpy(), np.stack(want))
    assert torch.equal(got, carve_dense(cams, sil, grid, config, absent))
    assert 0 < refined <= 2 * grid.numel  # voxels of 3-5 px on 64x48 images: few cells settle whole


@pytest.mark.parametrize("factor,budget", [(2, 2**28), (3, 2**18), (4, 2**20)])
@pytest.mark.parametrize("top", [2, 16])
def test_levels_equal_dense_on_moving_surfaces(factor, budget, top, device, ring_scene, monkeypatch):
    """Each frame refines its own cells (blobs apart, speckled, one view absent per frame), down several levels,
    with chunked writes and frame batches: equal to dense carving."""
    import torchseg.hull as hull

    monkeypatch.setattr(hull, "_TOP_CELLS", top)
    cams, _ = ring_scene
    sil = torch.stack([blob_silhouettes(cams, centre=c, radii=(0.1, 0.08, 0.14), seed=i, speckle=p)
                       for i, (c, p) in enumerate([((-0.1, 0.0, 0.0), 0.0), ((0.1, 0.05, -0.05), 0.005),
                                                   ((0.0, -0.1, 0.08), 0.0)])]).to(device)
    absent = torch.zeros(3, 5, dtype=torch.bool, device=device)
    absent[1, 2] = absent[2, 0] = True
    grid = VoxelGrid((-0.3, -0.25, -0.28), 0.6 / 37, (37, 29, 26))
    for rule in (RULES[1], RULES[4], RULES[10]):
        config = HullConfig(coarse_factor=factor, chunk_bytes=budget, **rule)
        got, refined = _carve_coarse_to_fine(cams.to(device), sil, grid, config, absent)
        assert torch.equal(got, carve_dense(cams.to(device), sil, grid, config, absent)), rule
        assert bool(got.any()) and refined < 0.5 * 3 * grid.numel


def test_refinement_grows_with_the_surface():
    cams = ring_cameras(C=6, size=(320, 240), focal=300.0)
    sil = blob_silhouettes(cams, radii=(0.2, 0.2, 0.2), centre=(0, 0, 0), points=100000)
    counts = []
    for n in (24, 48):
        grid = VoxelGrid((-0.3, -0.3, -0.3), 0.6 / (n - 1), (n, n, n))
        occ, refined = _carve_coarse_to_fine(cams, sil, grid, HullConfig())
        assert torch.equal(occ, carve_dense(cams, sil, grid))
        counts.append(refined)
    assert counts[1] < 0.25 * 48**3  # most of the volume is settled by whole cells
    assert counts[1] / counts[0] < 5.0  # 8x the voxels, ~4x the surface


@pytest.mark.parametrize("lo,hi,factor", [
    ((2, 1, 3), (9, 7, 8), 3), ((-4, 0, 5), (6, 40, 9), 2), ((0, 0, 0), (1, 1, 1), 4),
])
def test_views_carve_box_is_the_finer_hull_cropped(lo, hi, factor, ring_scene):
    cams, sil = ring_scene
    grid = VoxelGrid((-0.3, -0.25, -0.28), 0.05, (12, 10, 11))
    views = Views(cams, sil, HullConfig(max_disagreeing_views=1))
    box, occupancy = views.carve_box(1, grid, lo, hi, factor)
    whole = carve(cams, sil[1], grid.subdivide(factor), HullConfig(max_disagreeing_views=1))
    first = [min(max(x, 0), n - 1) for x, n in zip(lo, grid.shape)]  # clamped to the grid
    last = [min(max(y, x + 1), n) for x, y, n in zip(first, hi, grid.shape)]
    crop = tuple(slice(x * factor, y * factor) for x, y in zip(first, last))
    assert box.voxel_size == pytest.approx(grid.voxel_size / factor)
    assert occupancy.shape == box.shape == whole[crop].shape
    assert torch.allclose(box.centres(), grid.subdivide(factor).centres()[crop], atol=1e-6)
    assert torch.equal(occupancy, whole[crop])
    if factor == 3:
        assert 0 < int(occupancy.sum()) < occupancy.numel()  # the box cuts the blob's surface


def test_views_bad_inputs(ring_scene):
    cams, sil = ring_scene
    with pytest.raises(ShapeError, match="silhouettes: expected shape \\(F, C, H, W\\)"):
        Views(cams, sil[0])
    with pytest.raises(ShapeError, match="silhouettes"):
        Views(cams, sil.float())
    with pytest.raises(ConfigError, match="config"):
        Views(cams, sil, config={"voxel_size": 0.01})
    views = Views(cams, sil)
    assert views.frames == 3
    grid = VoxelGrid((0, 0, 0), 0.1, (2, 2, 2))
    with pytest.raises(ShapeError, match="frame: expected 0 <= frame < 3"):
        views.carve_box(3, grid, (0, 0, 0), (1, 1, 1), 2)
    with pytest.raises(ConfigError, match="factor"):
        views.carve_box(0, grid, (0, 0, 0), (1, 1, 1), 0)


def test_factor_one_is_dense():
    cams = ring_cameras(C=3, dist=DIST)
    grid = VoxelGrid((-0.3, -0.25, -0.28), 0.05, (9, 8, 7))
    sil = blob_silhouettes(cams)
    assert torch.equal(carve(cams, sil, grid, HullConfig(coarse_factor=1)), carve_dense(cams, sil, grid))


# anti-aliased fractions --------------------------------------------------------------------


def pooled(occupancy, s):
    """(F, sX, sY, sZ) bool -> (F, X, Y, Z) float32 share of each s^3 block that is occupied."""
    F, X, Y, Z = occupancy.shape[0], *(n // s for n in occupancy.shape[1:])
    blocks = occupancy.reshape(F, X, s, Y, s, Z, s)
    return blocks.sum((2, 4, 6), dtype=torch.int32).to(torch.float32) / s**3


@pytest.mark.parametrize("rule", [RULES[1], RULES[8]], ids=lambda r: RULE_ID.format(**r))
def test_fractions_match_per_subvoxel_reference(rule, reference_scene):
    cams, grid, sil, _ = reference_scene
    s = 2
    fine = grid.subdivide(s)
    want = torch.from_numpy(np.stack([reference_rule(*reference_votes(cams, x, fine), len(cams), **rule)
                                      for x in sil]))
    got = occupancy_fractions(cams, sil, grid, HullConfig(**rule), supersample=s)
    assert got.dtype == torch.float32 and got.shape == (2, 10, 8, 6)
    assert torch.equal(got, pooled(want, s))
    assert bool(((got > 0) & (got < 1)).any())  # partial voxels exist here


@pytest.mark.parametrize("shape,s,budget", [((9, 8, 7), 3, 2**16), ((6, 5, 4), 4, 2**28), ((5, 7, 3), 1, 2**20)])
def test_fractions_equal_dense_carving_pooled(shape, s, budget, device, ring_scene):
    cams, sil = (x.to(device) for x in ring_scene)
    grid = VoxelGrid((-0.3, -0.25, -0.28), 0.6 / max(shape), shape)
    config = HullConfig(chunk_bytes=budget, supersample=s)  # 2**16: many chunks, slabs and frame batches
    got = occupancy_fractions(cams, sil, grid, config)
    assert got.device == sil.device
    assert torch.equal(got, pooled(carve_dense(cams, sil, grid.subdivide(s), config), s))
    if s == 1:
        assert torch.equal(got, carve(cams, sil, grid, config).float())


@pytest.mark.parametrize("s", [2, 4])
def test_fractions_near_given_hulls_equal_dense_carving_pooled_in_the_band(s, ring_scene):
    """With the binary hulls given, each frame's surface band (settled camera by camera) is the dense carving of
    the subdivided grid pooled, with distortion and a view absent in one frame; the rest is the binary hull."""
    cams, sil = ring_scene
    grid = VoxelGrid((-0.3, -0.25, -0.28), 0.6 / 14, (14, 12, 13))
    absent = torch.zeros(3, 5, dtype=torch.bool)
    absent[1, 3] = True
    config = HullConfig(supersample=s, max_disagreeing_views=1)
    hulls = carve(cams, sil, grid, config, absent)
    got = occupancy_fractions(cams, sil, grid, config, hulls=hulls, absent=absent)
    want = pooled(carve_dense(cams, sil, grid.subdivide(s), config, absent), s)
    h = hulls[:, None].float()
    pool = torch.nn.functional.max_pool3d
    band = ((pool(h, 3, 1, 1) > 0) & ~(-pool(-h, 3, 1, 1) > 0))[:, 0]
    assert torch.equal(got[band], want[band]) and torch.equal(got[~band], hulls[~band].float())
    assert 0 < int(((got > 0) & (got < 1)).sum()) < int(band.sum())


def test_fractions_approach_the_true_occupancy_of_a_ball():
    # a ball seen by 8 cameras: its visual hull is nearly the ball, whose per-voxel occupancy is known
    cams = ring_cameras(C=8, size=(320, 240), focal=300.0)
    radius = 0.2
    sil = blob_silhouettes(cams, radii=(radius,) * 3, centre=(0, 0, 0), points=200000)
    grid = VoxelGrid((-0.25, -0.25, -0.25), 0.05, (11, 11, 11))
    n = 8
    offsets = (torch.stack(torch.meshgrid(*[torch.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3) + 0.5) / n - 0.5
    samples = grid.centres().reshape(-1, 1, 3) + offsets * grid.voxel_size
    truth = (samples.norm(dim=-1) <= radius).float().mean(-1).reshape(grid.shape)
    band = (truth > 0) & (truth < 1)
    fractions = occupancy_fractions(cams, sil, grid, supersample=4)
    centres = carve(cams, sil, grid).float()
    error = (fractions - truth)[band].abs().mean()
    aliased = (centres - truth)[band].abs().mean()
    assert float(error) < 0.1 and float(error) < 0.4 * float(aliased)
    volume = float(fractions.sum()) * grid.voxel_size**3
    assert volume == pytest.approx(4 / 3 * math.pi * radius**3, rel=0.06)  # measured +4.2%: the hull bulges
    # subdividing only near the binary hull's surface gives the same on a body thicker than two voxels
    near = occupancy_fractions(cams, sil, grid, supersample=4, hulls=carve(cams, sil, grid))
    assert torch.equal(near, fractions)


def test_fractions_shapes_and_bad_inputs(reference_scene):
    cams, grid, sil, _ = reference_scene
    H, W = cams.image_size
    single = occupancy_fractions(cams, sil[0], grid, supersample=2)
    assert single.shape == grid.shape and torch.equal(single, occupancy_fractions(cams, sil, grid, supersample=2)[0])
    assert occupancy_fractions(cams, torch.zeros(0, 3, H, W, dtype=torch.bool), grid).shape == (0, 10, 8, 6)
    one = VoxelGrid((0, 0, 0), 0.05, (1, 1, 1))
    assert occupancy_fractions(cams, sil, one).shape == (2, 1, 1, 1)
    with pytest.raises(ConfigError, match="supersample: expected an integer >= 1, got 0"):
        occupancy_fractions(cams, sil, grid, supersample=0)
    with pytest.raises(ShapeError, match="hulls"):
        occupancy_fractions(cams, sil, grid, hulls=torch.zeros(grid.shape, dtype=torch.bool))
    with pytest.raises(ShapeError, match="VoxelGrid"):
        occupancy_fractions(cams, sil, (grid.origin, 0.05, grid.shape))
    with pytest.raises(ShapeError, match="torch.bool, got torch.uint8"):
        occupancy_fractions(cams, sil.to(torch.uint8), grid)
    with pytest.raises(ShapeError, match="Scene"):
        visual_hull_fractions(None, grid)


# degenerate inputs -------------------------------------------------------------------------


@pytest.mark.parametrize("carver", [carve, carve_dense])
def test_empty_and_full_silhouettes(carver, reference_scene):
    cams, grid, _, votes = reference_scene
    seen = votes[0][0]  # the cameras that see a voxel do not depend on the silhouettes
    H, W = cams.image_size
    empty = torch.zeros(3, H, W, dtype=torch.bool)
    assert not bool(carver(cams, empty, grid, HullConfig(min_views=1)).any())
    full = torch.ones(3, H, W, dtype=torch.bool)
    for m in (1, 2, 3):
        occ = carver(cams, full, grid, HullConfig(min_views=m, coarse_factor=3))
        np.testing.assert_array_equal(occ.numpy(), seen >= m)
        assert occ.any()


def test_zero_frames_and_single_voxel():
    cams = ring_cameras(C=3)
    H, W = cams.image_size
    grid = VoxelGrid((0, 0, 0), 0.05, (5, 4, 3))
    assert carve(cams, torch.zeros(0, 3, H, W, dtype=torch.bool), grid).shape == (0, 5, 4, 3)
    assert carve_dense(cams, torch.zeros(0, 3, H, W, dtype=torch.bool), grid).shape == (0, 5, 4, 3)
    one = VoxelGrid((0, 0, 0), 0.05, (1, 1, 1))
    sil = blob_silhouettes(cams)
    assert carve(cams, sil, one).tolist() == [[[True]]] == carve_dense(cams, sil, one).tolist()


def test_inputs_not_modified():
    cams = ring_cameras(C=3, dist=DIST)
    sil = blob_silhouettes(cams, speckle=0.1)
    before = sil.clone()
    K = cams.K.clone()
    carve(cams, sil, VoxelGrid((-0.3, -0.25, -0.28), 0.05, (9, 8, 7)))
    assert torch.equal(sil, before) and torch.equal(cams.K, K)


def test_bad_inputs():
    cams = ring_cameras(C=3)
    H, W = cams.image_size
    grid = VoxelGrid((0, 0, 0), 0.05, (5, 4, 3))
    good = torch.zeros(3, H, W, dtype=torch.bool)
    for carver in (carve, carve_dense):
        with pytest.raises(ShapeError, match=r"expected shape .*\(3, 48, 64\).*got \(2, 48, 64\)"):
            carver(cams, good[:2], grid)
        with pytest.raises(ShapeError, match="got \\(3, 48, 63\\)"):
            carver(cams, good[..., :63], grid)
        with pytest.raises(ShapeError, match="got \\(48, 64\\)"):
            carver(cams, good[0], grid)
        with pytest.raises(ShapeError, match="torch.bool, got torch.uint8"):
            carver(cams, good.to(torch.uint8), grid)
        with pytest.raises(ShapeError, match="VoxelGrid"):
            carver(cams, good, ((0, 0, 0), 0.05, (5, 4, 3)))
        with pytest.raises(ConfigError, match="HullConfig"):
            carver(cams, good, grid, {"min_views": 2})
        with pytest.raises(ShapeError, match="Cameras"):
            carver(None, good, grid)


@pytest.mark.parametrize("field,value,match", [
    ("outside_image", "carve", r"\['abstain', 'empty'\], got 'carve'"),
    ("max_disagreeing_views", -1, ">= 0, got -1"),
    ("min_views", 0, ">= 1, got 0"),
    ("coarse_factor", 0, ">= 1, got 0"),
    ("coarse_factor", 2.0, "integer >= 1, got 2.0"),
    ("voxel_size", 0.0, "finite number > 0, got 0.0"),
    ("missing_silhouettes", "skip", r"\[.abstain., .error.\], got .skip."),
    ("disagreement", 0.0, "> 0 and <= 1, got 0.0"),
    ("max_grid_bytes", 10, ">= 1024, got 10"),
    ("coarse_margin_px", -0.5, ">= 0, got -0.5"),
    ("chunk_bytes", 1000, ">= 65536, got 1000"),
    ("supersample", 0, ">= 1, got 0"),
    ("fractions", "yes", "true or false, got 'yes'"),
])
def test_bad_config(field, value, match):
    with pytest.raises(ConfigError, match=match):
        HullConfig(**{field: value})


# working bounds ------------------------------------------------------------------------------


def test_working_bounds_holds_the_object():
    cams = ring_cameras(C=6, size=(160, 120), focal=150.0, dist=DIST, radius=2.0, target=(0.1, 0, 0.3))
    centre, radii = np.array([0.1, 0.05, 0.35]), np.array([0.15, 0.1, 0.3])
    sil = torch.stack([blob_silhouettes(cams, centre=tuple(centre), radii=tuple(radii))] * 2)
    margin = 0.05
    lo, hi = working_bounds(cams, sil, margin=margin)
    lo, hi = np.array(lo), np.array(hi)
    assert np.all(lo <= centre - radii - margin + 1e-9) and np.all(hi >= centre + radii + margin - 1e-9)
    # the hull of an ellipsoid from 6 views plus one search voxel is not much larger than the ellipsoid
    assert np.all(lo >= centre - 1.6 * radii - margin - 0.05) and np.all(hi <= centre + 1.6 * radii + margin + 0.05)
    points = torch.tensor([[[0.0, 0.0, 1.5], [float("nan")] * 3]])
    lo2, hi2 = working_bounds(cams, sil, points=points, margin=margin)
    assert hi2[2] == pytest.approx(1.5 + margin) and lo2 == pytest.approx(tuple(lo))


def test_working_bounds_degenerate():
    cams = ring_cameras(C=4)
    H, W = cams.image_size
    with pytest.warns(UserWarning, match="no camera sees the object"):
        lo, hi = working_bounds(cams, torch.zeros(4, H, W, dtype=torch.bool), margin=0.0, cells=24)
    assert lo[0] <= -1.5 and hi[0] >= 1.5  # the search box spans the ring of cameras
    parallel = Cameras(cams.names, cams.K, cams.R[:1].expand(4, 3, 3), cams.t, cams.dist, cams.resolution)
    with pytest.raises(SceneError, match="parallel"):
        working_bounds(parallel, torch.zeros(4, H, W, dtype=torch.bool))
    with pytest.raises(ConfigError, match="cells"):
        working_bounds(cams, torch.zeros(4, H, W, dtype=torch.bool), cells=0)
    with pytest.raises(ConfigError, match="min_view_fraction"):
        working_bounds(cams, torch.zeros(4, H, W, dtype=torch.bool), min_view_fraction=1.5)
    with pytest.warns(UserWarning, match="reaches the edge of the search box"):  # all object: the view cones
        working_bounds(cams, torch.ones(4, H, W, dtype=torch.bool), cells=24)


# synthetic presets ---------------------------------------------------------------------------

synthetic = pytest.importorskip("torchseg.synthetic")


@pytest.fixture(scope="module", params=["arm", "arm_hand", "humanoid", "chain"])
def preset(request):
    return synthetic.make_scene(request.param, size="small", frames=2)


def test_hull_contains_the_object(preset):
    """Every voxel centre more than one voxel deep inside a segment mesh is in the hull; the hull stays tight."""
    grid = preset.grid()
    hulls = visual_hulls(preset.scene, grid)
    assert hulls.shape == (2, *grid.shape)
    occ = hulls[preset.scene.reference_frame].reshape(-1)
    centres = grid.centres(dtype=torch.float64).reshape(-1, 3)
    inside = preset.truth.contains(centres)  # (S, V)
    deep = torch.zeros(len(centres), dtype=torch.bool)
    for s, mesh in enumerate(preset.truth.meshes):
        index = inside[s].nonzero()[:, 0]
        depth = mesh.nearest.signed_distance(centres[index].numpy())  # positive inside
        deep[index[torch.from_numpy(depth > grid.voxel_size)]] = True
    assert int(deep.sum()) > 20
    assert not bool((deep & ~occ).any()), f"{int((deep & ~occ).sum())} deep voxels carved away"
    ratio = float(occ.sum()) / float(inside.any(0).sum())
    print(f"{preset.preset}: hull / object voxels = {ratio:.3f}")
    assert 0.8 < ratio < 2.0


def test_working_bounds_on_presets(preset):
    """Found without the scene's bounds, the box holds every segment mesh and is not much larger."""
    lo, hi = working_bounds(preset.scene.cameras, preset.scene.silhouettes, margin=0.0)
    truth = np.concatenate([np.asarray(m.bounds) for m in preset.truth.meshes])  # reference frame only
    assert np.all(np.array(lo) <= truth.min(0)) and np.all(np.array(hi) >= truth.max(0))
    given = np.asarray(preset.scene.bounds)  # the preset's working volume, which holds every frame
    assert np.all(np.array(hi) - np.array(lo) < 2.0 * (given[1] - given[0]))


def test_scene_grid():
    from dataclasses import replace

    syn = synthetic.make_scene("chain", size="small", frames=2)
    config = HullConfig(voxel_size=syn.voxel_size)
    assert scene_grid(syn.scene, config) == syn.grid()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        found = scene_grid(replace(syn.scene, bounds=None), config)
    lo, hi = working_bounds(syn.scene.cameras, syn.scene.silhouettes, config=config)
    assert found == VoxelGrid.from_bounds(lo, hi, syn.voxel_size)
    with pytest.raises(ShapeError, match="Scene"):
        scene_grid(syn.scene.cameras)
    with pytest.raises(ShapeError, match="Scene"):
        visual_hulls(syn.scene.silhouettes, syn.grid())


# capture faults ------------------------------------------------------------------------------


@pytest.mark.parametrize("rule", RULES[::2], ids=[RULE_ID.format(**r) for r in RULES[::2]])
def test_an_absent_view_is_a_camera_left_out(rule):
    """A view marked absent in a frame carves exactly as if that camera were not in the rig there,
    on every path: dense, coarse to fine, fractions and boxes."""
    cams = ring_cameras(C=5, dist=DIST)
    grid = VoxelGrid((-0.3, -0.25, -0.3), 0.025, (25, 21, 25))
    sil = torch.stack([blob_silhouettes(cams, seed=s, speckle=0.02) for s in range(3)])  # (3, 5, H, W)
    absent = torch.zeros(3, 5, dtype=torch.bool)
    absent[0, 1] = absent[2, 3] = absent[2, 4] = True
    config = HullConfig(coarse_factor=4, **rule)
    got = carve(cams, sil, grid, config, absent)
    assert torch.equal(got, carve_dense(cams, sil, grid, config, absent))
    for f in range(3):
        keep = (~absent[f]).nonzero()[:, 0].tolist()
        want = carve_dense(cams.select(keep), sil[f, keep], grid, config)
        assert torch.equal(got[f], want), f
    frac = occupancy_fractions(cams, sil, grid, config, supersample=1, absent=absent)
    assert torch.equal(frac, got.float())
    box, occ = Views(cams, sil, config, absent).carve_box(2, grid, (3, 3, 3), (15, 12, 14), 2)
    keep = (~absent[2]).nonzero()[:, 0].tolist()
    assert torch.equal(occ, carve_dense(cams.select(keep), sil[2, keep], box, config))
    assert bool(got[0].any()) and not torch.equal(got[0], carve_dense(cams, sil[0], grid, config))


@pytest.fixture(scope="module")
def arm_small():
    from torchseg.synthetic import make_scene

    syn = make_scene("arm", "small")
    config = HullConfig(voxel_size=syn.voxel_size)
    return syn.scene, scene_grid(syn.scene, config), config


def _iou(a, b):
    return float((a & b).sum()) / float((a | b).sum())


def test_screen_views_leaves_out_a_lost_or_cut_mask_and_warns(arm_small):
    import dataclasses

    from torchseg.errors import TorchsegWarning
    from torchseg.hull import screen_views

    scene, grid, config = arm_small
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a clean scene: nothing is left out, nothing said
        assert screen_views(scene, grid, config).absent is None
    clean = visual_hulls(scene, grid, config)
    sil = scene.silhouettes.clone()
    sil[3, 2] = False  # the segmenter lost the object in one view
    cols = sil[5, 6].any(0).nonzero()[:, 0]
    sil[5, 6, :, int(cols.float().mean()):] = False  # and cut it in half in another
    bad = dataclasses.replace(scene, silhouettes=sil)
    with pytest.raises(SceneError, match=r"empty in 1 of 11 frames \(3\).*\(cam02\)"):  # without the screen
        visual_hulls(bad, grid, config)
    with pytest.warns(TorchsegWarning) as record:
        screened = screen_views(bad, grid, config)
    assert screened.absent.nonzero().tolist() == [[3, 2], [5, 6]]
    messages = [str(w.message) for w in record]
    assert any("'cam02' left out of frame 3" in m and "100%" in m for m in messages)
    hulls = visual_hulls(screened, grid, config)
    for f in (3, 5):  # one view fewer carves a little less, nowhere near the lost or cut limb
        assert _iou(hulls[f], clean[f]) > 0.9 and bool((hulls[f] >= clean[f]).all())
    assert torch.equal(hulls[0], clean[0])


def test_screen_views_refuses_too_many_missing_views_naming_them(arm_small):
    import dataclasses

    from torchseg.hull import screen_views

    scene, grid, config = arm_small
    absent = torch.zeros(scene.frames, len(scene.cameras), dtype=torch.bool)
    absent[4, 1] = absent[4, 7] = True
    missing = dataclasses.replace(scene, absent=absent, silhouettes=scene.silhouettes & ~absent[..., None, None])
    with pytest.raises(SceneError, match=r"2 silhouettes missing in frame 4 .*cam01, cam07.*max_absent_views = 1"):
        screen_views(missing, grid, config)
    with pytest.warns(UserWarning) as record:
        assert screen_views(missing, grid, dataclasses.replace(config, max_absent_views=2)).absent.sum() == 2
    assert sorted(str(w.message).split("'")[1] for w in record) == ["cam01", "cam07"]


def test_empty_hull_and_over_budget_grid_are_refused(arm_small):
    import dataclasses

    scene, grid, config = arm_small
    empty = dataclasses.replace(scene, silhouettes=torch.zeros_like(scene.silhouettes))
    with pytest.raises(SceneError, match=r"empty in 11 of 11 frames .*all of the 8 silhouettes of frame 0 hold no"):
        visual_hulls(empty, grid, config)
    fine = dataclasses.replace(config, voxel_size=0.0002)
    with pytest.raises(ConfigError) as e:
        scene_grid(scene, fine)
    fits = float(str(e.value).split("a voxel_size of ")[1].split(" m")[0])
    assert "GiB" in str(e.value) and fits > 0.0002
    numel = scene_grid(scene, dataclasses.replace(config, voxel_size=fits)).numel
    per_voxel = 1 / 8 + 1  # a bit-packed hull and a one-byte fraction a frame
    assert numel * scene.frames * per_voxel <= config.max_grid_bytes  # the size it names fits
    assert numel * scene.frames * per_voxel > 0.5 * config.max_grid_bytes  # and is not far too coarse


def test_screen_views_leaves_out_a_view_alone_in_rejecting_and_keeps_noisy_masks(arm_small):
    """A mask with its last two fifths cut off rejects less than ``disagreement`` of the hull, but misses much of
    it by more than ``disagreement_margin_px``, which no other view does: left out by ``disagreement_ratio`` (and
    kept with the ratio test off). Every mask's boundary 1 or 2 px off misses the hull by less: nothing is left
    out."""
    import dataclasses

    import torch.nn.functional as F

    from torchseg.errors import TorchsegWarning
    from torchseg.hull import _rejected_share, carve, screen_views

    scene, grid, config = arm_small
    sil = scene.silhouettes.clone()
    cols = sil[4, 1].any(0).nonzero()[:, 0]
    sil[4, 1, :, int(torch.quantile(cols.float(), 0.6)):] = False  # the last two fifths of the object's columns
    cut = dataclasses.replace(scene, silhouettes=sil)
    loose = dataclasses.replace(config, max_disagreeing_views=config.max_disagreeing_views + 1)
    absent = torch.zeros(1, len(scene.cameras), dtype=torch.bool)
    share, deep = (s[0] for s in _rejected_share(cut, grid, carve(scene.cameras, sil[4:5], grid, loose, absent),
                                                  absent, loose, 4))
    assert config.disagreement_floor <= float(share[1]) < config.disagreement  # the absolute test keeps it
    assert float(deep[1]) >= config.disagreement_floor  # but it misses the cut part by more than the margin
    assert bool((deep <= share).all()) and float(deep[torch.arange(len(deep)) != 1].max()) < 0.01
    with pytest.warns(TorchsegWarning, match=r"'cam01' left out of frame 4"):
        assert screen_views(cut, grid, config).absent.nonzero().tolist() == [[4, 1]]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert screen_views(cut, grid, dataclasses.replace(config, disagreement_ratio=0)).absent is None
        x = scene.silhouettes.float().flatten(0, 1)[:, None]
        g = torch.Generator().manual_seed(0)
        for px in (1, 2):
            grown, shrunk = F.max_pool2d(x, 2 * px + 1, 1, px), -F.max_pool2d(-x, 2 * px + 1, 1, px)
            noisy = torch.where(torch.rand(x.shape[0], 1, 1, 1, generator=g) < 0.5, grown, shrunk)
            noisy = dataclasses.replace(scene, silhouettes=(noisy[:, 0] > 0.5).view_as(scene.silhouettes))
            assert screen_views(noisy, grid, config).absent is None


def test_screen_views_leaves_out_a_cut_mask_beside_a_view_that_alone_carves_in_every_frame(arm_small):
    """Every view's masks but camera 0's grown by 3 px: camera 0 alone carves a shell, about a quarter of the hull
    the others agree on, in every frame. A mask of camera 1 cut in half in frame 4 rejects about twice that, not many
    times the frame's next view, but it misses much of the hull by more than ``disagreement_margin_px``, which
    camera 1 never does otherwise: that view alone is left out (procedural seed 36, whose camera 0 alone carves
    20-29 % of every frame, kept such a cut)."""
    import dataclasses

    import torch.nn.functional as F

    from torchseg.errors import TorchsegWarning
    from torchseg.hull import _rejected_share, carve, screen_views

    scene, grid, config = arm_small
    x = scene.silhouettes.float().flatten(0, 1)[:, None]
    sil = (F.max_pool2d(x, 7, 1, 3)[:, 0] > 0).view_as(scene.silhouettes)
    sil[:, 0] = scene.silhouettes[:, 0]
    cols = sil[4, 1].any(0).nonzero()[:, 0]
    sil[4, 1, :, int(torch.quantile(cols.float(), 0.5)):] = False
    cut = dataclasses.replace(scene, silhouettes=sil)
    loose = dataclasses.replace(config, max_disagreeing_views=config.max_disagreeing_views + 1)
    absent = torch.zeros(scene.frames, len(scene.cameras), dtype=torch.bool)
    share, deep = _rejected_share(cut, grid, carve(scene.cameras, sil, grid, loose, absent), absent, loose)
    assert float(share[:, 0].min()) > 0.1 and float(share[4, 1]) < config.disagreement_ratio * float(share[4, 0])
    assert float(deep[4, 1]) > config.disagreement_floor and float(deep[:, 0].max()) < 0.05
    with pytest.warns(TorchsegWarning, match=r"'cam01' left out of frame 4"):
        assert screen_views(cut, grid, config).absent.nonzero().tolist() == [[4, 1]]


def test_dilate_is_the_cube_or_the_ball_around_each_voxel():
    """``grid.dilate`` (ORs of shifted slices) against the definition: a voxel is set when a voxel of the
    mask lies within L-inf (or, with ``ball``, Euclidean) distance ``radius``; beyond is empty. Also on a
    volume one voxel thick along an axis and with a radius past the volume's size."""
    from torchseg.grid import dilate

    g = torch.Generator().manual_seed(2)
    for shape in ((2, 9, 8, 7), (1, 1, 6, 5), (3, 4, 1, 3)):
        mask = torch.rand(*shape, generator=g) > 0.9
        grid = torch.stack(torch.meshgrid(*(torch.arange(n) for n in shape[1:]), indexing="ij"), -1).view(-1, 3)
        for radius, ball in ((1, False), (2, False), (3, False), (9, False), (1, True), (1.5, True), (2.5, True)):
            grown = dilate(mask, radius, ball=ball)
            for b in range(mask.shape[0]):
                on = mask[b].nonzero().float()
                d = torch.cdist(grid.float(), on, p=2 if ball else float("inf"))
                expect = (d <= radius + 1e-6).any(1).view(mask.shape[1:])
                assert torch.equal(grown[b], expect), (shape, radius, ball)


def test_max_filter_is_the_largest_value_in_the_cube_around_each_voxel():
    """``grid.max_filter`` against max pooling with -inf beyond the volume (exact: only comparisons)."""
    from torchseg.grid import max_filter

    g = torch.Generator().manual_seed(3)
    for shape in ((2, 1, 9, 8, 7), (1, 1, 1, 5, 4)):
        volume = torch.randn(*shape, generator=g)
        for r in (1, 2, 3):
            expect = torch.nn.functional.max_pool3d(volume, 2 * r + 1, 1, r)
            assert torch.equal(max_filter(volume, r), expect), (shape, r)
