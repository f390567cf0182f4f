import math

import numpy as np
import pytest
import torch

from torchseg.errors import ConfigError, ShapeError, TorchsegWarning
from torchseg.grid import VoxelGrid
from torchseg.hull import Views
from torchseg.motion import RigidMotion, axis_angle_to_matrix, kabsch, motion_error, rotation_angle
from torchseg.motion_search import (
    MotionSearchConfig,
    estimate_motion,
    refine_motion,
    refine_subvoxel,
    region_near_points,
    robust_kabsch,
    score_motion,
    search_free,
    so3_grid,
    track_motions,
)
from torchseg.motion_search.scorer import _Scorer

DEG = math.pi / 180


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    # the searches run many small ops; on a shared machine intra-op threads only wait on
    # each other (10x slower under load), and single-threaded results are the same
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _random_motion(g, dtype=torch.float64):
    R = axis_angle_to_matrix(torch.randn(3, generator=g, dtype=dtype) * 1.5)
    return RigidMotion(R, torch.randn(3, generator=g, dtype=dtype) * 0.3)


# robust Kabsch -------------------------------------------------------------------------


def test_robust_kabsch_recovers_a_random_motion_noise_free(device):
    g = torch.Generator().manual_seed(0)
    for P in (3, 4, 9):
        truth = _random_motion(g)
        src = torch.randn(P, 3, generator=g, dtype=torch.float64) * 0.2
        motion, inliers = robust_kabsch(src.to(device), truth.apply(src).to(device))
        assert bool(inliers.all())
        assert torch.linalg.det(motion.R).item() == pytest.approx(1.0, abs=1e-9)  # never a reflection
        rot, trans = motion_error(motion.to("cpu"), truth)
        assert float(rot) < 1e-6 and float(trans) < 1e-6


def test_robust_kabsch_survives_one_wrong_point():
    g = torch.Generator().manual_seed(1)
    truth = _random_motion(g)
    src = torch.randn(6, 3, generator=g, dtype=torch.float64) * 0.2
    dst = truth.apply(src) + torch.randn(6, 3, generator=g, dtype=torch.float64) * 1e-4
    dst[2] += torch.tensor([0.15, -0.1, 0.05], dtype=torch.float64)  # a mislabelled point
    plain_rot, _ = motion_error(kabsch(src, dst), truth)
    motion, inliers = robust_kabsch(src, dst, inlier_distance=0.02)
    rot, trans = motion_error(motion, truth)
    assert inliers.tolist() == [True, True, False, True, True, True]
    assert float(plain_rot) > 5 * DEG  # the outlier does spoil plain Kabsch
    assert float(rot) < 0.1 * DEG and float(trans) < 1e-3


def test_robust_kabsch_says_when_it_falls_back_to_the_plain_fit():
    """Points that agree with no 3-point fit: the plain fit of all of them, said in a TorchsegWarning."""
    g = torch.Generator().manual_seed(2)
    src = torch.randn(6, 3, generator=g, dtype=torch.float64) * 0.2
    dst = torch.randn(6, 3, generator=g, dtype=torch.float64) * 0.2  # unrelated to src
    with pytest.warns(TorchsegWarning, match="robust_kabsch: no 3-point fit has 3 of the 6 points"):
        motion, inliers = robust_kabsch(src, dst, inlier_distance=0.001)
    assert bool(inliers.all())
    torch.testing.assert_close(motion.R, kabsch(src, dst).R)


def test_robust_kabsch_bad_inputs():
    with pytest.raises(ShapeError, match="at least 3 points"):
        robust_kabsch(torch.zeros(2, 3), torch.zeros(2, 3))
    with pytest.raises(ShapeError, match=r"target: expected shape \(P, 3\), got \(4, 2\)"):
        robust_kabsch(torch.zeros(4, 3), torch.zeros(4, 2))


# SO(3) grid and regions ------------------------------------------------------------------


def test_so3_grid_is_uniform_and_covers():
    grid = so3_grid(4096, dtype=torch.float64)
    assert grid.shape == (4096, 3, 3)
    eye = torch.eye(3, dtype=torch.float64)
    torch.testing.assert_close(grid @ grid.transpose(-1, -2), eye.expand(4096, 3, 3), rtol=0, atol=1e-9)
    assert bool((torch.linalg.det(grid) > 0).all())
    g = torch.Generator().manual_seed(2)
    probes = so3_grid(1, dtype=torch.float64)[0] @ axis_angle_to_matrix(
        torch.randn(300, 3, generator=g, dtype=torch.float64) * 2)
    nearest = rotation_angle(probes[:, None].transpose(-1, -2) @ grid[None]).min(-1).values
    # cells of 8 pi^2 / 4096 rad^3: a ball of the same volume has a radius of about 12 degrees
    assert float(nearest.max()) < 20 * DEG and float(nearest.mean()) < 12 * DEG
    with pytest.raises(ShapeError):
        so3_grid(0)


def test_region_near_points_matches_brute_force():
    g = torch.Generator().manual_seed(3)
    hull = torch.rand(500, 3, generator=g)
    pts = torch.rand(4, 3, generator=g)
    pts[1] = math.nan  # a missing point is ignored
    got = region_near_points(hull, pts, 0.2, chunk_bytes=64)
    h, p = hull.numpy(), pts.numpy()
    expected = [any(np.linalg.norm(x - q) <= 0.2 for q in p if not np.isnan(q).any()) for x in h]
    assert got.tolist() == expected and 0 < sum(expected) < 500
    assert not bool(region_near_points(hull, pts[1:2], 0.5).any())
    assert region_near_points(hull[:0], pts, 0.5).shape == (0,)
    with pytest.raises(ShapeError, match="radius"):
        region_near_points(hull, pts, -1.0)


# an exactly known object -------------------------------------------------------------------

TOY_GRID = VoxelGrid((-0.2, -0.2, -0.2), 0.01, (41, 41, 41))
# an L-shaped block with a stub: no symmetry; faces kept off the voxel lattice
TOY_BOXES = torch.tensor([[[-0.10, -0.03, -0.025], [0.10, 0.03, 0.025]],
                          [[0.04, 0.03, -0.025], [0.10, 0.11, 0.025]],
                          [[-0.10, -0.03, 0.025], [-0.05, 0.02, 0.07]]]) + torch.tensor([0.0031, 0.0047, 0.0023])
TOY_POINTS = torch.tensor([[0.1031, 0.0047, 0.0273], [-0.0669, -0.0253, 0.0023], [0.0731, 0.1147, 0.0023]])


def _toy(frames=5, fractional=True):
    """Hulls (F, X, Y, Z) of the toy object turning 20 degrees per frame, its motions (F,) and points (F, 3, 3).

    Fractional hulls hold the share of 4^3 sub-samples inside each voxel (anti-aliased);
    bool hulls test voxel centres.
    """
    omega = torch.tensor([0.3, -0.5, 0.8])
    omega = omega / omega.norm() * 20 * DEG
    k = torch.arange(frames, dtype=torch.float32)
    truth = RigidMotion(axis_angle_to_matrix(omega * k[:, None]), torch.tensor([0.01, -0.005, 0.008]) * k[:, None])
    n = 4 if fractional else 1
    offsets = (torch.stack(torch.meshgrid(*[torch.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3) + 0.5) / n - 0.5
    samples = (TOY_GRID.centres().reshape(-1, 1, 3) + offsets * TOY_GRID.voxel_size).reshape(-1, 3)
    back = truth.inverse().apply(samples)  # (F, N, 3)
    inside = ((back[..., None, :] >= TOY_BOXES[:, 0]) & (back[..., None, :] <= TOY_BOXES[:, 1])).all(-1).any(-1)
    hulls = inside.reshape(frames, -1, n**3).float().mean(-1).reshape(frames, *TOY_GRID.shape)
    points = truth.apply(TOY_POINTS.expand(frames, 3, 3))
    return (hulls if fractional else hulls > 0.5), truth, points


TOY_CONFIG = MotionSearchConfig(local_radius_deg=25.0, translation_radius=1.0)


@pytest.fixture(scope="module")
def toy():
    return _toy()


@pytest.mark.parametrize("count", [3, 2, 1, 0])
def test_toy_tracks_20_degrees_per_frame(toy, count):
    hulls, truth, points = toy
    region = TOY_GRID.centres()[hulls[0] >= 0.5]
    guesses = RigidMotion.identity(5) if count == 0 else None  # 0 points: start from a resting neighbour
    # 0 points: a coarser 6-D start (a subsample of the band) keeps the test fast
    config = TOY_CONFIG if count else MotionSearchConfig(local_radius_deg=25.0, translation_radius=2.0,
                                                         coarse_max_points=256)
    motions, scores = track_motions(points[0, :count], points[:, :count], region, hulls, TOY_GRID, 0,
                                    guesses, config)
    rot, trans = motion_error(motions, truth, region.mean(0))
    assert float(rotation_angle(truth.R[1] @ truth.R[0].T)) == pytest.approx(20 * DEG, abs=1e-4)
    assert float(rot.max()) < 1 * DEG and float(trans.max()) < 5e-3
    assert float(scores.min()) > 0.9


def test_free_search_screen_lands_where_the_exhaustive_coarse_search_does(toy):
    """The 6-D search scores its candidates on a quarter of the coarse points first and only the best
    ``screen_keep`` on all of them: from a resting start, every frame's motion as with every candidate
    on all the coarse points, and on the truth."""
    hulls, truth, _ = toy
    region = TOY_GRID.centres()[hulls[0] >= 0.5]
    screened = MotionSearchConfig(local_radius_deg=25.0, translation_radius=2.0)
    exhaustive = MotionSearchConfig(local_radius_deg=25.0, translation_radius=2.0, screen_keep=10**9)
    start = RigidMotion.identity()
    for k in range(1, 3):
        scorer = _Scorer.build(region, hulls[k], TOY_GRID, screened, ref_hull=hulls[0])
        assert scorer.screen.count * 3 < scorer.sub.count  # the screen is a subsample
        found = [search_free(_Scorer.build(region, hulls[k], TOY_GRID, c, ref_hull=hulls[0]), start, c)
                 for c in (screened, exhaustive)]
        assert torch.allclose(found[0].R, found[1].R, atol=1e-5) and torch.allclose(found[0].t, found[1].t, atol=1e-6)
        rot, trans = motion_error(found[0], truth[k], region.mean(0))
        assert float(rot) < 1 * DEG and float(trans) < 5e-3
        start = found[0]


def test_toy_binary_hull_limit_is_a_few_degrees():
    # centre-sampled (aliased) hulls bias the optimum; the searches stay within a few degrees
    hulls, truth, points = _toy(frames=3, fractional=False)
    region = TOY_GRID.centres()[hulls[0]]
    motions, _ = track_motions(points[0, :2], points[:, :2], region, hulls, TOY_GRID, 0, None, TOY_CONFIG)
    rot, trans = motion_error(motions, truth, region.mean(0))
    assert float(rot.max()) < 4 * DEG and float(trans.max()) < 5e-3


def test_toy_from_the_middle_frame_and_without_a_shell(toy):
    hulls, truth, points = toy
    region = TOY_GRID.centres()[hulls[2] >= 0.5]
    motions, _ = track_motions(points[2, :2], points[:, :2], region, hulls, TOY_GRID, 2, None, TOY_CONFIG)
    expected = truth.compose(truth[2].inverse())  # frame_k_from_frame_2
    rot, trans = motion_error(motions, expected, region.mean(0))
    assert float(rot[2]) < 1e-6 and float(rot.max()) < 1 * DEG and float(trans.max()) < 5e-3
    # without the reference hull only the region itself is scored
    m, score = estimate_motion(points[2, :2], points[3, :2], region, hulls[3], TOY_GRID, motions[2], TOY_CONFIG)
    rot, _ = motion_error(m, expected[3], region.mean(0))
    assert float(rot) < 3 * DEG and 0.9 < score <= 1


def test_refine_motion_improves_a_perturbed_motion(toy):
    hulls, truth, points = toy
    region = TOY_GRID.centres()[hulls[0] >= 0.5]
    off = RigidMotion(axis_angle_to_matrix(torch.tensor([2.0, -1.5, 1.0]) * DEG), torch.tensor([0.004, -0.003, 0.002]))
    start = off.compose(truth[3])
    before = motion_error(start, truth[3], region.mean(0))
    for count in (0, 1, 2):
        m, score = refine_motion(region, hulls[3], TOY_GRID, start, TOY_CONFIG, ref_hull=hulls[0],
                                 ref_points=points[0, :count], cur_points=points[3, :count])
        rot, trans = motion_error(m, truth[3], region.mean(0))
        assert float(rot) < min(0.5 * DEG, float(before[0]) / 4) and float(trans) < 2e-3
        assert score > 0.95
    # with three or more points the motion is theirs (the caller's Kabsch fit): the volume does not move it
    m, _ = refine_motion(region, hulls[3], TOY_GRID, start, TOY_CONFIG, ref_hull=hulls[0],
                         ref_points=points[0], cur_points=points[3])
    rot, trans = motion_error(m, start, region.mean(0))
    assert float(rot) < 1e-6 and float(trans) < 1e-9 and float(before[0]) > 1 * DEG


def test_three_points_with_one_wrong_are_resolved_by_the_region(toy):
    hulls, truth, points = toy
    region = TOY_GRID.centres()[hulls[0] >= 0.5]
    cur = points[1].clone()
    cur[2] += torch.tensor([0.05, 0.04, -0.03])
    m, _ = estimate_motion(points[0], cur, region, hulls[1], TOY_GRID, truth[0], TOY_CONFIG, hulls[0])
    rot, trans = motion_error(m, truth[1], region.mean(0))
    assert float(rot) < 1 * DEG and float(trans) < 5e-3
    missing = points[1].clone()
    missing[0] = math.nan  # NaN rows are missing: two points are left
    m, _ = estimate_motion(points[0], missing, region, hulls[1], TOY_GRID, truth[0], TOY_CONFIG, hulls[0])
    rot, _ = motion_error(m, truth[1], region.mean(0))
    assert float(rot) < 1 * DEG


def test_collinear_points_fall_back_to_the_axis_search(toy):
    hulls, truth, points = toy
    region = TOY_GRID.centres()[hulls[0] >= 0.5]
    a, b = TOY_POINTS[0], TOY_POINTS[1]
    line = torch.stack([a, (2 * a + b) / 3, b])  # three points on one line leave the angle about it free
    m, _ = estimate_motion(line, truth[1].apply(line), region, hulls[1], TOY_GRID, truth[0], TOY_CONFIG, hulls[0])
    rot, trans = motion_error(m, truth[1], region.mean(0))
    assert float(rot) < 1 * DEG and float(trans) < 5e-3


# the presets ---------------------------------------------------------------------------------


def _carved(preset, size="small", fractions=False):
    """The preset, its grid and its hulls: (F, X, Y, Z) bool, or anti-aliased fractions (float)."""
    pytest.importorskip("torchseg.synthetic")
    from torchseg.hull import HullConfig, carve, occupancy_fractions, scene_grid
    from torchseg.synthetic import make_scene

    syn = make_scene(preset, size=size, seed=0)
    grid = scene_grid(syn.scene, HullConfig(voxel_size=syn.voxel_size))
    carver = occupancy_fractions if fractions else carve
    return syn, grid, carver(syn.scene.cameras, syn.scene.silhouettes, grid)


@pytest.fixture(scope="module")
def arm():
    return _carved("arm")


@pytest.fixture(scope="module")
def arm_hand():
    return _carved("arm_hand")


@pytest.fixture(scope="module")
def arm_hand_fractions():
    return _carved("arm_hand", fractions=True)


def _track(data, segment, count, region_kind, guesses=None, finer=False):
    """Degrees (F-1,) and mm (F-1,) of the searched motions; finer: also on hulls carved finer (``views``)."""
    syn, grid, hulls = data
    truth = syn.truth
    s = truth.segment_names.index(segment)
    centres = grid.centres()
    occupied = hulls[0] >= 0.5 if hulls.is_floating_point() else hulls[0]
    own = centres[(truth.labels(grid) == s + 1) & occupied]
    points = truth.points3d[:, (truth.point_segment == s).nonzero().squeeze(1)[:count]]
    if region_kind == "segment":
        region = own
    else:
        hull_points = centres[occupied]
        region = hull_points[region_near_points(hull_points, points[0], MotionSearchConfig().region_radius)]
    views = Views(syn.scene.cameras, syn.scene.silhouettes) if finer else None
    motions, _ = track_motions(points[0], points, region, hulls, grid, 0, guesses, views=views)
    rot, trans = motion_error(motions, truth.motions[s], own.mean(0))
    return rot[1:] / DEG, trans[1:] * 1000


# Measured on the presets at size "small" (2 cm voxels, 8 cameras), the best overlap sits a
# degree or a few off the truth in some frames: the arm's segments are ellipsoids of
# revolution about 5 voxels across, so the roll about the long axis rests on a lever of
# 2-5 cm (1 degree moves the volume by under 1 mm, 1/20 voxel), and the neighbouring
# segment moves through the band at the joint (the toy above shows the searches reach
# 0.1 degrees on anti-aliased hulls of a shape without symmetry). Bounds: the measured
# worst frame with some margin; the mean error bounds the typical frame.
@pytest.mark.parametrize("preset", ["arm", "arm_hand"])
@pytest.mark.parametrize("segment", ["upper_arm", "forearm"])
@pytest.mark.parametrize("region_kind", ["segment", "near"])
def test_preset_two_point_search(preset, segment, region_kind, request):
    rot, trans = _track(request.getfixturevalue(preset), segment, 2, region_kind)
    assert float(trans.max()) < 5.0
    assert float(rot.max()) < 4.5 and float(rot.mean()) < 2.0


@pytest.mark.parametrize("preset", ["arm", "arm_hand"])
@pytest.mark.parametrize("segment", ["upper_arm", "forearm"])
@pytest.mark.parametrize("region_kind", ["segment", "near"])
def test_preset_one_point_search(preset, segment, region_kind, request):
    rot, trans = _track(request.getfixturevalue(preset), segment, 1, region_kind)
    if region_kind == "segment":
        assert float(trans.max()) < 5.0 and float(rot.max()) < 4.5 and float(rot.mean()) < 2.5
    else:  # a ball of hull around one point pins the rotation least
        assert float(trans.max()) < 10.0 and float(rot.max()) < 7.0 and float(rot.mean()) < 4.5


@pytest.mark.parametrize("segment,count,region_kind,max_deg", [
    ("upper_arm", 2, "segment", 2.0), ("forearm", 2, "near", 4.0), ("forearm", 1, "segment", 3.5),
    ("upper_arm", 1, "near", 5.0),
])
def test_preset_search_on_fractions(arm_hand_fractions, segment, count, region_kind, max_deg):
    # measured on fractions (4^3 sub-samples) at 2 cm, the region tracked: 1.24, 3.25, 2.49, 3.13 degrees
    # (bool hulls: 1.24, 3.14, 3.32, 4.50); the fine stages score the fractions as given
    rot, trans = _track(arm_hand_fractions, segment, count, region_kind)
    assert float(rot.max()) < max_deg and float(trans.max()) < 5.0


# the grid's voxels limit the searches above; hulls carved 3x finer around the segment (``refine_subvoxel``)
# take the presets' 1-2 point searches to a degree or two at 2 cm (measured on fractions, max / mean degrees:
# upper arm 2 points 0.32 / 0.20 and 0.58 / 0.19 near them, 1 point 0.80 / 0.33 and 2.12 / 1.05; forearm 1.28 /
# 0.46, 1.32 / 0.49, 2.02 / 0.97, 2.29 / 0.99; on the grid alone 1.24-4.84 at worst, 1.00-2.68 on average)
@pytest.mark.parametrize("segment", ["upper_arm", "forearm"])
@pytest.mark.parametrize("count,max_deg,mean_deg", [(2, 1.6, 0.7), (1, 2.7, 1.3)])
@pytest.mark.parametrize("region_kind", ["segment", "near"])
def test_preset_search_on_finer_hulls(arm_hand_fractions, segment, count, max_deg, mean_deg, region_kind):
    rot, trans = _track(arm_hand_fractions, segment, count, region_kind, finer=True)
    coarse, _ = _track(arm_hand_fractions, segment, count, region_kind)
    assert float(rot.max()) < max_deg and float(rot.mean()) < mean_deg and float(trans.max()) < 3.0
    assert float(rot.mean()) < 0.8 * float(coarse.mean())


def _hand_without_points(data):
    syn = data[0]
    forearm = syn.truth.motions[syn.truth.segment_names.index("forearm")]
    hand = syn.truth.motions[syn.truth.segment_names.index("hand")]
    guess_rot, _ = motion_error(forearm, hand)
    assert float(guess_rot.max()) > 40 * DEG  # the wrist turns far from the neighbour's motion
    return _track(data, "hand", 0, "segment", guesses=forearm)


def test_preset_hand_without_points(arm_hand, arm_hand_fractions):
    rot, trans = _hand_without_points(arm_hand)  # measured: 10.1 degrees at worst, 5.5 on average, 12.7 mm
    assert float(rot.max()) < 12.0 and float(rot.mean()) < 7.0 and float(trans.max()) < 15.0
    rot, trans = _hand_without_points(arm_hand_fractions)  # measured: 5.8, 3.3 on average, 5.0 mm
    assert float(rot.max()) < 7.0 and float(rot.mean()) < 4.0 and float(trans.max()) < 7.0


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["arm", "arm_hand"])
def test_preset_searches_at_full_size(preset):
    # the presets as generated: 1 cm voxels, fractions, the region tracked over the frames, then every frame
    # refined on hulls carved 3x finer around the region. Measured max / mean degrees on arm_hand (arm), upper arm
    # and forearm: 2 points 0.14 / 0.07 and 0.36 / 0.20 (0.30 / 0.12) with the segment, 0.26 / 0.11 and 0.41 / 0.26
    # (0.31 / 0.13) near the points; 1 point 0.19 / 0.12 and 0.77 / 0.45 (0.48 / 0.25), 0.60 / 0.27 and 0.73 / 0.48
    # (0.48 / 0.23); at most 0.81 mm. On the grid alone: 0.52-0.97 with the segment, 0.98-1.49 near the points.
    data = _carved(preset, size="full", fractions=True)
    for segment in ("upper_arm", "forearm"):
        for count in (2, 1):
            for region_kind in ("segment", "near"):
                rot, trans = _track(data, segment, count, region_kind, finer=True)
                assert float(rot.max()) < 1.0 and float(rot.mean()) < 0.6, (segment, count, region_kind)
                assert float(trans.max()) < 2.0, (segment, count, region_kind)
    if preset == "arm_hand":
        rot, trans = _hand_without_points(data)  # measured 3.0 / 1.7 degrees, 2.2 mm
        assert float(rot.max()) < 4.0 and float(rot.mean()) < 2.5 and float(trans.max()) < 5.0


def test_tracked_region_sheds_the_neighbour(monkeypatch):
    """The hull near the forearm's point holds part of the upper arm and hand; tracking the region
    drops most of those voxels and keeps the forearm's own, and every frame is refined against
    that one final region."""
    import torchseg.motion_search.tracking as ms

    syn, grid, hulls = _carved("arm_hand", fractions=True)
    truth = syn.truth
    s = truth.segment_names.index("forearm")
    centres = grid.centres()
    occupied = hulls[0] >= 0.5
    points = truth.points3d[:, (truth.point_segment == s).nonzero().squeeze(1)[:1]]
    near = region_near_points(centres[occupied], points[0], MotionSearchConfig().region_radius)
    region, own = centres[occupied][near], (truth.labels(grid)[occupied] == s + 1)[near]
    refined = []
    real = ms.refine_motion
    monkeypatch.setattr(ms, "refine_motion", lambda region, *a, **k: refined.append(region) or real(region, *a, **k))
    motions, _ = track_motions(points[0], points, region, hulls, grid, 0)
    assert len(refined) == hulls.shape[0] - 1 and all(torch.equal(r, refined[0]) for r in refined)
    final = refined[0]
    kept = (torch.cdist(region, final).min(1).values < 1e-9)  # which region voxels are left
    # measured at 2 cm: 77 of the 87 own voxels kept, none of the 9 others
    assert int((kept & own).sum()) >= 0.8 * int(own.sum()) and int((~own).sum()) > 0
    assert int((kept & ~own).sum()) <= 0.25 * int((~own).sum())
    monkeypatch.undo()
    off, _ = track_motions(points[0], points, region, hulls, grid, 0, config=MotionSearchConfig(track_region=False))
    assert not torch.equal(off.R, motions.R)


# bad inputs ----------------------------------------------------------------------------------


def test_bad_inputs_raise(toy):
    hulls, truth, points = toy
    region = TOY_GRID.centres()[hulls[0] >= 0.5]
    target = hulls[1] >= 0.5
    with pytest.raises(ShapeError, match=r"cur_points: expected shape \(3, 3\), got \(2, 3\)"):
        estimate_motion(points[0], points[1, :2], region, target, TOY_GRID)
    with pytest.raises(ShapeError, match=r"region: expected shape \(V, 3\)"):
        estimate_motion(points[0], points[1], region[:, :2], target, TOY_GRID)
    with pytest.raises(ShapeError, match=r"target: expected shape \(41, 41, 41\), got \(41, 41\)"):
        estimate_motion(points[0], points[1], region, target[0], TOY_GRID)
    with pytest.raises(ShapeError, match="dtype bool"):
        estimate_motion(points[0], points[1], region, target.long(), TOY_GRID)
    with pytest.raises(ShapeError, match="VoxelGrid"):
        estimate_motion(points[0], points[1], region, target, (41, 41, 41))
    with pytest.raises(ShapeError, match="init: expected a RigidMotion"):
        estimate_motion(points[0], points[1], region, target, TOY_GRID, init=torch.eye(4))
    with pytest.raises(ShapeError, match="batch shape"):
        estimate_motion(points[0], points[1], region, target, TOY_GRID, init=RigidMotion.identity(2, 2))
    with pytest.raises(ConfigError, match="MotionSearchConfig"):
        estimate_motion(points[0], points[1], region, target, TOY_GRID, config={"score_mode": "nearest"})
    with pytest.raises(ShapeError, match="both or neither"):
        refine_motion(region, target, TOY_GRID, truth[1], ref_points=points[0])
    with pytest.raises(ShapeError, match=r"targets: expected 5 frames like points"):
        track_motions(points[0], points, region, hulls[:3], TOY_GRID)
    with pytest.raises(ShapeError, match="reference_frame"):
        track_motions(points[0], points, region, hulls, TOY_GRID, reference_frame=5)
    with pytest.raises(ShapeError, match=r"guesses: expected a RigidMotion of batch shape \(5,\)"):
        track_motions(points[0], points, region, hulls, TOY_GRID, guesses=RigidMotion.identity(2))


@pytest.fixture(scope="module")
def arm_views():
    syn, grid, hulls = _carved("arm", fractions=True)
    return syn, grid, hulls, Views(syn.scene.cameras, syn.scene.silhouettes)


def test_refine_subvoxel_turns_only_the_frames_it_should(arm_views):
    syn, grid, hulls, views = arm_views
    truth = syn.truth
    own = grid.centres()[(truth.labels(grid) == 2) & (hulls[0] >= 0.5)]  # the forearm
    start = truth.motions[1]
    # 2 degrees off the truth about the forearm's first point in every frame
    pts = truth.points3d[:, (truth.point_segment == 1).nonzero().squeeze(1)]  # (F, 4, 3)
    off = axis_angle_to_matrix(torch.tensor([0.0, 2 * DEG, 0.0]))
    pivot = pts[:, 0]
    perturbed = RigidMotion(off @ start.R, (off @ (start.t - pivot)[..., None]).squeeze(-1) + pivot)
    points = pts[:, :1].clone()
    points[3] = float("nan")  # no point in frame 3: kept
    refined = refine_subvoxel(own, perturbed, views, grid, 0, MotionSearchConfig(), points[0], points)
    err_before, _ = motion_error(perturbed, start, own.mean(0))
    err, trans = motion_error(refined, start, own.mean(0))
    moved = [k for k in range(1, len(err)) if k != 3]
    assert float(err_before[moved].min()) > 1.9 * DEG
    # measured at 2 cm with one point: 0.47-1.20 degrees, 0.78 on average
    assert float(err[moved].max()) < 1.5 * DEG and float(err[moved].mean()) < 0.9 * DEG
    assert float(trans[moved].max()) < 0.003
    assert torch.equal(refined.R[3], perturbed.R[3]) and torch.equal(refined.R[0], perturbed.R[0])
    # the point stays where it is seen
    moved_point = refined.apply(points[0].expand(len(err), 1, 3))[:, 0]
    assert float((moved_point[moved] - points[moved, 0]).norm(dim=-1).max()) < 1e-5
    # 3 points present or none given: nothing to refine; factor 1: off
    same = refine_subvoxel(own, perturbed, views, grid, 0, MotionSearchConfig(), pts[0, :3], pts[:, :3])
    assert torch.equal(same.R, perturbed.R)
    assert torch.equal(refine_subvoxel(own, perturbed, views, grid).R, perturbed.R)
    off1 = refine_subvoxel(own, perturbed, views, grid, 0, MotionSearchConfig(subvoxel_factor=1), points[0], points)
    assert torch.equal(off1.R, perturbed.R)
    # only the frames asked for
    some = refine_subvoxel(own, perturbed, views, grid, 0, MotionSearchConfig(), points[0], points, frames=[2])
    assert not torch.equal(some.R[2], perturbed.R[2]) and torch.equal(some.R[5], perturbed.R[5])
    assert torch.allclose(some.R[2], refined.R[2])
    # a cap on the scored points subsamples them evenly: still refined, a little less exactly
    few = refine_subvoxel(own, perturbed, views, grid, 0, MotionSearchConfig(subvoxel_max_points=1000), points[0],
                          points)  # of a few thousand
    err_few, _ = motion_error(few, start, own.mean(0))  # measured: 0.73 degrees on average (200 points: 1.52)
    assert float(err_few[moved].mean()) < 0.5 * float(err_before[moved].mean())
    # the score of the result as estimate_motion scores it
    assert 0.9 < score_motion(own, hulls[2], grid, refined[2], ref_hull=hulls[0]) <= 1.0


def test_refine_subvoxel_bad_inputs(arm_views):
    syn, grid, hulls, views = arm_views
    region = grid.centres()[hulls[0] >= 0.5]
    motions = syn.truth.motions[1]
    with pytest.raises(ShapeError, match="views: expected a torchseg.hull.Views"):
        refine_subvoxel(region, motions, (syn.scene.cameras, syn.scene.silhouettes), grid)
    with pytest.raises(ShapeError, match="views: expected the silhouettes of 5 frames like motions, got 11"):
        refine_subvoxel(region, motions[:5], views, grid)
    with pytest.raises(ShapeError, match=r"motions: expected a RigidMotion of batch shape \(F,\)"):
        refine_subvoxel(region, motions[0], views, grid)
    with pytest.raises(ShapeError, match="region"):
        refine_subvoxel(region[:, :2], motions, views, grid)
    with pytest.raises(ShapeError, match="points"):
        refine_subvoxel(region, motions, views, grid, 0, MotionSearchConfig(), region[:1], region[:2, None])
    points = syn.truth.points3d[:, :1]
    with pytest.raises(ShapeError, match="views: expected a torchseg.hull.Views of 11 frames like points, got 3"):
        track_motions(points[0], points, region, hulls, grid,
                      views=Views(syn.scene.cameras, syn.scene.silhouettes[:3]))


def test_config_validation():
    with pytest.raises(ConfigError, match=r"motion.score_mode: expected one of \['nearest', 'trilinear'\]"):
        MotionSearchConfig(score_mode="linear")
    with pytest.raises(ConfigError, match="motion.backend"):
        MotionSearchConfig(backend="jit")
    with pytest.raises(ConfigError, match="motion.axis_fine_step_deg"):
        MotionSearchConfig(axis_fine_step_deg=0)
    with pytest.raises(ConfigError, match="motion.so3_grid_size"):
        MotionSearchConfig(so3_grid_size=0)
    with pytest.raises(ConfigError, match="motion.shell_voxels"):
        MotionSearchConfig(shell_voxels=-1)
    with pytest.raises(ConfigError, match="motion.track_region: expected true or false"):
        MotionSearchConfig(track_region="yes")
    for bad in (0, 1.5, True):
        with pytest.raises(ConfigError, match="motion.subvoxel_factor: expected an integer >= 1"):
            MotionSearchConfig(subvoxel_factor=bad)
    with pytest.raises(ConfigError, match="motion.subvoxel_max_points: expected an integer >= 1"):
        MotionSearchConfig(subvoxel_max_points=0)
    for bad in (0, float("nan"), -1):
        with pytest.raises(ConfigError, match="motion.subvoxel_margin: expected a positive number"):
            MotionSearchConfig(subvoxel_margin=bad)


def test_empty_region_scores_zero(toy):
    hulls, truth, points = toy
    m, score = estimate_motion(points[0, :2], points[1, :2], torch.zeros(0, 3), hulls[1] >= 0.5, TOY_GRID,
                               truth[0], TOY_CONFIG)
    assert score == 0.0 and m.batch_shape == ()


def test_inputs_not_modified(toy):
    hulls, truth, points = toy
    region = TOY_GRID.centres()[hulls[0] >= 0.5]
    copies = [x.clone() for x in (points, region, hulls)]
    estimate_motion(points[0, :1], points[1, :1], region, hulls[1], TOY_GRID, truth[0], TOY_CONFIG, hulls[0])
    for a, b in zip(copies, (points, region, hulls), strict=True):
        assert torch.equal(a, b)


def test_axis_search_scores_the_whole_circle_in_one_batch(toy, monkeypatch):
    import torchseg.motion_search as ms

    hulls, truth, points = toy
    region = TOY_GRID.centres()[hulls[0] >= 0.5]
    calls = []
    original = ms._Scorer.coarse

    def counting(self, motion):
        calls.append(motion.batch_shape[0])
        return original(self, motion)

    monkeypatch.setattr(ms._Scorer, "coarse", counting)
    estimate_motion(points[0, :2], points[1, :2], region, hulls[1], TOY_GRID, truth[0], TOY_CONFIG, hulls[0])
    assert calls == [181]  # 2-degree steps round the full circle


def test_distinct_starts_equal_the_greedy_loop():
    from torchseg.motion_search import _distinct_best

    g = torch.Generator().manual_seed(3)
    for trial in range(20):
        K = int(torch.randint(1, 60, (1,), generator=g))
        scores = torch.randint(0, 5, (K,), generator=g).double()  # many ties
        params = torch.rand(K, 2, generator=g, dtype=torch.float64)
        separation, count = [0.05, 0.3, 2.0][trial % 3], 1 + trial % 4
        order = torch.argsort(scores, descending=True, stable=True)[: count * 16]
        chosen = [0]
        for _ in range(count - 1):  # the greedy loop, one host decision per pick
            ok = [all(float((params[order[j]] - params[order[c]]).norm()) >= separation for c in chosen)
                  for j in range(len(order))]
            if not any(ok):
                break
            chosen.append(ok.index(True))
        assert _distinct_best(scores, params, separation, count).tolist() == order[chosen].tolist()


def test_align_takes_v_to_w_without_branches():
    from torchseg.motion_search import _align

    g = torch.Generator().manual_seed(4)
    v = torch.nn.functional.normalize(torch.randn(3, generator=g, dtype=torch.float64), dim=0)
    w = torch.nn.functional.normalize(torch.randn(3, generator=g, dtype=torch.float64), dim=0)
    R = _align(v, w)
    torch.testing.assert_close(R @ v, w)
    angle = math.acos(float(v @ w))
    assert float(rotation_angle(R)) == pytest.approx(angle, abs=1e-9)  # the smallest rotation
    assert torch.equal(_align(v, v.clone()), torch.eye(3, dtype=torch.float64))
    half = _align(v, -v)
    torch.testing.assert_close(half @ v, -v)
    torch.testing.assert_close(half @ half, torch.eye(3, dtype=torch.float64))


def test_stencil_moves_queued_between_syncs_change_nothing(toy, monkeypatch):
    """On a device the stencils test "did the centre win" every few moves: the same motions, fewer syncs."""
    import torchseg.motion_search.stencils as stencils

    hulls, truth, points = toy
    region = TOY_GRID.centres()[hulls[0] >= 0.5]
    off = RigidMotion(axis_angle_to_matrix(torch.tensor([2.0, -1.5, 1.0]) * DEG), torch.tensor([0.004, -0.003, 0.002]))
    start = off.compose(truth[3])
    results = {}
    for per_sync in (1, 2, 5):
        monkeypatch.setitem(stencils._MOVES_PER_SYNC, "cpu", per_sync)
        results[per_sync] = [refine_motion(region, hulls[3], TOY_GRID, start, TOY_CONFIG, ref_hull=hulls[0],
                                           ref_points=points[0, :count], cur_points=points[3, :count])[0]
                             for count in (0, 1)]  # the 6-D and the rotation stencil
    for per_sync in (2, 5):
        for a, b in zip(results[1], results[per_sync]):
            assert torch.equal(a.R, b.R) and torch.equal(a.t, b.t)
    assert float(motion_error(results[1][0], truth[3], region.mean(0))[0]) < 0.5 * DEG
