"""The segmentation past the paper's labels: the tie-break of contested voxels, the resolution
(segments that rebuild every frame's hull, ``segmentation._resolve``) and the placement of points."""

import warnings

import pytest
import torch

from torchseg import segmentation
from torchseg.grid import VoxelGrid
from torchseg.motion import RigidMotion, axis_angle_to_matrix
from torchseg.motion_search import MotionSearchConfig
from torchseg.segmentation import CoverageFit, SegmentationConfig
from torchseg.triangulation import tracks_from_points3d


def _reference_energy(points, motions, hulls, grid, segment, voxel, q, ignore=None):
    """1/(2T) sum_k |D_k - H_k|^2 with D_k splatted point by point and corner by corner (over the cells
    ``ignore`` (T, X, Y, Z) leaves in, where given)."""
    T = hulls.shape[0]
    total = q.new_zeros(())
    for t in range(T):
        cover = [q.new_zeros(()) for _ in range(hulls[t].numel())]
        outside = q.new_zeros(())
        for p in range(q.shape[0]):
            s, v = int(segment[p]), int(voxel[p])
            x = motions.R[s, t] @ points[v] + motions.t[s, t]
            idx = (x - grid.origin_tensor(x.device, x.dtype)) / grid.voxel_size
            base = torch.floor(idx)
            for corner in range(8):
                bits = torch.tensor([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1], dtype=x.dtype)
                ijk = (base + bits).long()
                w = torch.where(bits.bool(), idx - base, 1 - idx + base).prod()
                if all(0 <= int(ijk[a]) < grid.shape[a] for a in range(3)):
                    cover[(int(ijk[0]) * grid.shape[1] + int(ijk[1])) * grid.shape[2] + int(ijk[2])] += w * q[p]
                else:
                    outside = outside + w * q[p]
        h = hulls[t].reshape(-1).to(q.dtype)
        left_out = ignore[t].reshape(-1) if ignore is not None else torch.zeros(h.shape, dtype=torch.bool)
        total = total + sum((c - h[i]) ** 2 for i, c in enumerate(cover) if not left_out[i]) + 2 * outside
    return total / (2 * T)


def _random_problem(seed=0, V=12, S=3, T=2):
    g = torch.Generator().manual_seed(seed)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, (5, 4, 6))
    points = grid.index_to_world(torch.rand(V, 3, generator=g, dtype=torch.float64) * torch.tensor([4.0, 3.0, 5.0]))
    R = axis_angle_to_matrix(torch.randn(S, T, 3, generator=g, dtype=torch.float64) * 0.3)
    t = torch.randn(S, T, 3, generator=g, dtype=torch.float64) * 0.05
    hulls = torch.rand(T, *grid.shape, generator=g) > 0.5
    allowed = torch.rand(S, V, generator=g) > 0.4
    allowed[0] = True
    segment, voxel = allowed.nonzero().unbind(1)
    q = torch.rand(segment.shape[0], generator=g, dtype=torch.float64)
    return points, RigidMotion(R, t), hulls, grid, segment, voxel, q


@pytest.mark.parametrize("seed", [0, 1])
def test_coverage_gradient_is_the_gradient_of_the_energy(seed):
    points, motions, hulls, grid, segment, voxel, q = _random_problem(seed)
    q_ref = q.clone().requires_grad_(True)
    # the 2 * outside term above: mass beyond the grid has a residual of 1 (energy linear in it)
    _reference_energy(points, motions, hulls, grid, segment, voxel, q_ref).backward()
    fit = CoverageFit(points, motions, hulls, grid, segment, voxel)
    assert torch.allclose(fit.gradient(q), q_ref.grad, atol=1e-10)
    # corners recomputed chunk by chunk (a tiny memory budget) give the same gradient
    small = CoverageFit(points, motions, hulls, grid, segment, voxel, chunk_bytes=2048)
    assert all(local is None for *_, local in small._frame) and len(small.chunks) > 1
    assert torch.allclose(small.gradient(q), q_ref.grad, atol=1e-10)
    # a budget for one frame's corners: the first kept, the second recomputed, the same gradient
    one = segment.shape[0] * 8 * (8 + points.element_size())
    mixed = CoverageFit(points, motions, hulls, grid, segment, voxel, chunk_bytes=one)
    assert [local is None for *_, local in mixed._frame] == [False, True]
    assert torch.allclose(mixed.gradient(q), q_ref.grad, atol=1e-10)


@pytest.mark.parametrize("chunk_bytes", [256 * 2**20, 2048])
def test_coverage_leaves_out_the_ignored_cells(chunk_bytes):
    """Cells left out (the hull's noisy surface) cost nothing either way: the gradient is the energy's over
    the other cells, with fixed pairs and with corners recomputed too."""
    points, motions, hulls, grid, segment, voxel, q = _random_problem(3)
    ignore = torch.rand(hulls.shape, generator=torch.Generator().manual_seed(4)) < 0.3
    q_ref = q.clone().requires_grad_(True)
    _reference_energy(points, motions, hulls, grid, segment, voxel, q_ref, ignore).backward()
    fit = CoverageFit(points, motions, hulls, grid, segment, voxel, chunk_bytes, ignore=ignore)
    assert torch.allclose(fit.gradient(q), q_ref.grad, atol=1e-10)
    everything = CoverageFit(points, motions, hulls, grid, segment, voxel, chunk_bytes).gradient(q)
    assert not torch.allclose(everything, q_ref.grad, atol=1e-6)  # the left-out cells did count before
    single = torch.bincount(voxel, minlength=points.shape[0])[voxel] == 1
    fixed = CoverageFit(points, motions, hulls, grid, segment, voxel, chunk_bytes, fixed=single, ignore=ignore)
    q1 = torch.where(single, torch.ones_like(q), q)
    q1_ref = q1.clone().requires_grad_(True)
    _reference_energy(points, motions, hulls, grid, segment, voxel, q1_ref, ignore).backward()
    assert torch.allclose(fixed.gradient(q1)[~single], q1_ref.grad[~single], atol=1e-10)


@pytest.mark.parametrize("chunk_bytes", [256 * 2**20, 2048])
def test_coverage_with_fixed_pairs_gives_the_same_gradient(chunk_bytes):
    """Pairs of voxels only one segment may take keep weight 1: taking their splat off the targets
    once changes nothing for the others, and their own entries are 0."""
    points, motions, hulls, grid, segment, voxel, q = _random_problem(2)
    single = torch.bincount(voxel, minlength=points.shape[0])[voxel] == 1
    assert bool(single.any()) and not bool(single.all())
    q = torch.where(single, torch.ones_like(q), q)
    full = CoverageFit(points, motions, hulls, grid, segment, voxel, chunk_bytes).gradient(q)
    fast = CoverageFit(points, motions, hulls, grid, segment, voxel, chunk_bytes, fixed=single).gradient(q)
    assert torch.allclose(fast[~single], full[~single], atol=1e-12) and bool((fast[single] == 0).all())


def _sliding_bars(frames=4):
    """Two 8 x 4 x 4 voxel bars end to end along x: A stays, B slides away along x by 2 voxels a frame."""
    voxel = 0.02
    grid = VoxelGrid((0.0, 0.0, 0.0), voxel, (16 + 2 * frames + 4, 8, 8))
    ref_hull = torch.zeros(grid.shape, dtype=torch.bool)
    ref_hull[2:18, 2:6, 2:6] = True
    centres = grid.centres()
    hulls = torch.zeros(frames, *grid.shape, dtype=torch.bool)
    motions = []
    for f in range(frames):
        hulls[f, 2:10, 2:6, 2:6] = True
        hulls[f, 10 + 2 * f : 18 + 2 * f, 2:6, 2:6] = True
        motions.append(torch.tensor([2 * f * voxel, 0.0, 0.0]))
    truth = torch.zeros(grid.shape, dtype=torch.long)
    truth[2:10][ref_hull[2:10]] = 1
    truth[10:18][ref_hull[10:18]] = 2
    # three points inside each bar, moving with it
    a = torch.tensor([[0.08, 0.07, 0.07], [0.12, 0.09, 0.07], [0.10, 0.07, 0.09]])
    pts = torch.stack([torch.cat([a, a + torch.tensor([0.16, 0, 0]) + m]) for m in motions])
    return grid, ref_hull, hulls, torch.stack(motions), truth, pts, centres


def _bars_state():
    """The state after folding the sliding bars with their true motions (masks set by the tests)."""
    grid, ref_hull, hulls, shifts, truth, pts, _ = _sliding_bars()
    state = segmentation.start(ref_hull, grid, tracks_from_points3d(pts.double()), 0, ((0, 1, 2), (3, 4, 5)))
    eye = torch.eye(3, dtype=torch.float64)
    for f in range(1, hulls.shape[0]):
        state.hulls[f] = hulls[f]
        state.folded.append(f)
        for seg, shift in zip(state.segments, (torch.zeros(3), shifts[f])):
            seg.motions[f] = RigidMotion(eye, shift.double())
            seg.scores[f] = 1.0
    return state, ref_hull, hulls, truth


def test_resolution_rebuilds_the_hull_where_every_voxel_is_claimed_twice():
    """Masks that could not separate the bars (both claim every voxel): the resolution still can,
    since a voxel given to the wrong bar lands where the other bar is, or in the gap between them."""
    state, ref_hull, hulls, truth = _bars_state()
    state.masks[:] = True
    seg = segmentation.finish(state, hulls.shape[0], SegmentationConfig())
    assert seg.ambiguous_voxels == int(ref_hull.sum())  # the paper's labels: all ambiguous
    assert torch.equal(seg.resolved[ref_hull].long(), truth[ref_hull])
    assert float(seg.confidence[ref_hull].min()) > 0.5
    assert torch.equal(seg.resolved == -1, ~ref_hull)


def test_finish_drops_a_segment_without_points_whose_volume_went_back():
    """A segment without points grown from a bar's volume before the bar's points formed their cluster (it moves as
    the bar does) keeps none of that volume once the bar claims it too: ``finish`` drops it, as every fold does,
    rather than leave it to split the bar with the resolution (procedural chain seed 35 with 30 % of its observations
    dropped kept such a segment, 1191 of its first link's voxels: the refinement after the last fold had given
    them back). One that holds a region of its own (where the bar's own segment has a wrong motion) is kept."""
    from torchseg.segmentation.growth import _add_segment
    from torchseg.segmentation.masks import _update_masks

    config = SegmentationConfig()
    for wrong_bar in (False, True):
        state, ref_hull, hulls, truth = _bars_state()
        bar = state.segments[1]
        idx = state.hull_index
        ghost = _add_segment(state, (), origin=truth[idx[:, 0], idx[:, 1], idx[:, 2]] == 2)  # bar B's voxels
        for f in state.folded[1:]:
            state.targets[f] = segmentation.tolerance_table(hulls[f], 1)
            ghost.motions[f], ghost.scores[f] = bar.motions[f], 1.0
            if wrong_bar:
                bar.motions[f] = RigidMotion(torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64))
        _update_masks(state, config)
        seg = segmentation.finish(state, hulls.shape[0], config)
        assert (ghost.id in seg.segment_ids) == wrong_bar
        if not wrong_bar:
            assert seg.segment_ids == (1, 2) and torch.equal(seg.resolved[ref_hull].long(), truth[ref_hull])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_resolution_under_noisy_hulls_leaves_their_surface_out(seed):
    """Masks a voxel off: half of every frame's surface voxels carved at random. Fitted there, the coverage
    term hands a bar's carved surface to the other bar (5-8 % of the voxels wrong); with the capture's
    tolerance at 2 voxels (the noise ``choose_tolerance`` measures) the surface is left out, and every voxel
    goes to its own bar (at least 99 % asserted). The flat settle is off here, to see the band alone: it gives
    most of the voxels the fit hands over back, since they are flat (the other bar's motion rebuilds them as well)."""
    from torchseg.grid import dilate
    from torchseg.segmentation.resolution import _noise_band, _resolve

    g = torch.Generator().manual_seed(seed)
    right = {}
    for tolerance in (1, 2):
        state, ref_hull, hulls, truth = _bars_state()
        for f in state.folded[1:]:
            surface = hulls[f] & dilate(~hulls[f], 1)
            state.hulls[f] = hulls[f] & ~(surface & (torch.rand(hulls[f].shape, generator=g) < 0.5))
        state.masks[:] = True
        state.tolerance = tolerance
        got, _ = _resolve(state, SegmentationConfig(resolution_flat_margin=0.0))
        idx = state.hull_index
        right[tolerance] = float(((got + 1) == truth[idx[:, 0], idx[:, 1], idx[:, 2]]).double().mean())
    assert right[2] >= 0.99 and right[1] < 0.97, right  # measured 1.0 and 0.92-0.95 (a near tie may flip a voxel)
    assert _noise_band(state, state.folded[1:]).shape == (len(state.folded) - 1, *ref_hull.shape)
    state.tolerance = 1
    assert _noise_band(state, state.folded[1:]) is None  # the grid's margin alone: every cell counts


def test_least_tolerance_is_the_larger_of_the_voxel_margin_and_the_physical_one():
    """``tolerance_m`` (2 cm) to the nearest whole voxel, at least ``tolerance_voxels``: 2 voxels at 1 cm,
    1 at 2 cm (and at 3 cm: never under the grid's margin), 4 at 5 mm, 3 at 7 mm; 0 m leaves the voxel margin."""
    config = SegmentationConfig()
    got = {v: config.least_tolerance(v) for v in (0.03, 0.02, 0.013, 0.01, 0.007, 0.005)}
    assert got == {0.03: 1, 0.02: 1, 0.013: 2, 0.01: 2, 0.007: 3, 0.005: 4}
    assert SegmentationConfig(tolerance_m=0).least_tolerance(0.005) == 1
    assert SegmentationConfig(tolerance_voxels=3).least_tolerance(0.01) == 3


def test_resolution_keeps_to_the_segments_that_claim_a_voxel():
    state, ref_hull, hulls, truth = _bars_state()
    # bar B's mask is all of the hull, bar A's only its first half: the rest of A can only be B,
    # whatever the coverage says
    idx = state.hull_index
    state.masks[0] = idx[:, 0] < 6
    state.masks[1] = True
    seg = segmentation.finish(state, hulls.shape[0], SegmentationConfig())
    resolved = seg.resolved[idx[:, 0], idx[:, 1], idx[:, 2]]
    assert torch.equal(resolved[idx[:, 0] >= 6], torch.full_like(resolved[idx[:, 0] >= 6], 2))
    # where one segment alone may take a voxel the assignment is forced: full confidence there
    conf = seg.confidence[idx[:, 0], idx[:, 1], idx[:, 2]]
    torch.testing.assert_close(conf[idx[:, 0] >= 6], torch.ones_like(conf[idx[:, 0] >= 6]), rtol=0, atol=1e-6)


def test_resolution_config_is_validated():
    from torchseg.errors import ConfigError

    for bad in ({"resolution_iterations": -1}, {"resolution_step": float("nan")}, {"resolution_smoothness": -0.1},
                {"resolution_proximity": -1.0}, {"resolution_proximity_margin": float("inf")}):
        with pytest.raises(ConfigError, match="segmentation.resolution"):
            SegmentationConfig(**bad)
    for bad in ({"strict_share": -0.5}, {"placement_distance": float("inf")}, {"placement_ratio": 0.5}):
        with pytest.raises(ConfigError, match=f"segmentation.{next(iter(bad))}"):
            SegmentationConfig(**bad)


@pytest.mark.parametrize("fractions", [False, True])
def test_tie_break_gives_contested_voxels_to_the_segments_that_keep_them_inside(fractions):
    """Both masks claim every voxel. Bar B slides 2, 4, 6 voxels: B's motion keeps A's voxels x <= 3
    inside in every frame (on A itself) and A's motion (none) keeps B's voxels x >= 16 inside (on
    B's last position), the rest of each bar passes only its own segment's strict test. Those
    far pieces are not connected to the other segment's seeds once the rest goes: each bar
    ends with its own voxels."""
    state, ref_hull, hulls, truth = _bars_state()
    if fractions:  # bool hulls as fractions: 0 / 1, the strict test samples them trilinearly
        state.occupancy = {f: hulls[f].double() for f in range(hulls.shape[0])}
    state.masks[:] = True
    S, T = len(state.segments), len(state.folded) - 1
    core = segmentation._cores(state, SegmentationConfig())
    accepted = torch.ones(S, T, dtype=torch.bool)
    out = segmentation._tie_break(state, state.masks, core, accepted, SegmentationConfig())
    x = state.hull_index[:, 0]
    assert torch.equal(out[0], x <= 9) and torch.equal(out[1], x >= 10)
    strict = segmentation._consistent_rows(state, SegmentationConfig(), strict=True).all(1)
    assert torch.equal(strict[0], (x <= 9) | (x >= 16)) and torch.equal(strict[1], (x <= 3) | (x >= 10))
    # frames a segment rejected do not count against it: B, rejecting them all, passes everywhere,
    # so the voxels both pass (all of A) stay contested
    accepted[1] = False
    out = segmentation._tie_break(state, state.masks, core, accepted, SegmentationConfig())
    assert torch.equal(out[0], x <= 9) and bool(out[1].all())
    # off: every voxel both masks claim stays claimed by both, so the labels leave all of it ambiguous,
    # where the tie-break on gives each bar its own voxels (test_tie_break_leaves_the_resolution_its_candidates)
    off = SegmentationConfig(strict_share=0)
    state.exclusive = segmentation._tie_break(state, state.masks, core, torch.ones(S, T, dtype=torch.bool), off)
    seg = segmentation.finish(state, hulls.shape[0], off)
    assert seg.ambiguous_voxels == int(ref_hull.sum())


def test_tie_break_leaves_the_resolution_its_candidates():
    state, ref_hull, hulls, truth = _bars_state()
    state.masks[:] = True
    core = segmentation._cores(state, SegmentationConfig())
    state.exclusive = segmentation._tie_break(state, state.masks, core, torch.ones(2, 3, dtype=torch.bool),
                                              SegmentationConfig())
    seg = segmentation.finish(state, hulls.shape[0], SegmentationConfig())
    assert seg.ambiguous_voxels == 0 and torch.equal(seg.labels[ref_hull].long(), truth[ref_hull])
    assert torch.equal(seg.membership.sum(0)[ref_hull] >= 2, seg.labels[ref_hull] == -2)
    # the resolution chose among the candidate masks (both, everywhere), and still rebuilds the hulls
    assert torch.equal(seg.resolved[ref_hull].long(), truth[ref_hull])
    state.masks[0] = False
    state.exclusive = None
    seg = segmentation.finish(state, hulls.shape[0], SegmentationConfig())
    assert bool((seg.resolved[ref_hull] == 2).all())


def test_points_no_cluster_took_are_placed_by_the_motions():
    """Point 6 rides on bar B, point 7 moves half as far as B (equally far from both motions),
    point 8 drifts off both: 6 joins B, 7 and 8 stay unplaced; point 9, missing in the
    reference frame, is placed from its first present frame."""
    grid, ref_hull, hulls, shifts, truth, pts, _ = _sliding_bars()
    F = pts.shape[0]
    b = torch.tensor([0.26, 0.08, 0.08])
    extra = torch.stack([
        b + shifts,
        torch.tensor([0.19, 0.08, 0.08]) + shifts / 2,
        torch.tensor([0.05, 0.08, 0.08]) + torch.tensor([0.0, 0.05, 0.0]) * torch.arange(F)[:, None],
        b + shifts,
    ], 1)
    extra[0, 3] = float("nan")
    tracks = tracks_from_points3d(torch.cat([pts, extra], 1).double())
    state = segmentation.start(ref_hull, grid, tracks, 0, ((0, 1, 2), (3, 4, 5)))
    eye = torch.eye(3, dtype=torch.float64)
    for f in range(1, F):
        state.hulls[f] = hulls[f]
        state.folded.append(f)
        for seg, shift in zip(state.segments, (torch.zeros(3), shifts[f])):
            seg.motions[f] = RigidMotion(eye, shift.double())
            seg.scores[f] = 1.0
    seg = segmentation.finish(state, F, SegmentationConfig())
    assert seg.segment_points == ((0, 1, 2), (3, 4, 5, 6, 9))
    never = segmentation.finish(state, F, SegmentationConfig(placement_distance=0))
    assert never.segment_points == ((0, 1, 2), (3, 4, 5))


def test_refine_history_refines_every_frame_against_the_final_voxels():
    """Bar B with one point: its motions, turned 4 degrees about that point in every frame, come
    back to the truth once refined against B's own voxels; "never" leaves them."""
    from torchseg.motion import rotation_angle

    grid, ref_hull, hulls, shifts, truth, pts, _ = _sliding_bars()
    tracks = tracks_from_points3d(pts.double())
    state = segmentation.start(ref_hull, grid, tracks, 0, ((0, 1, 2), (3,)))
    eye = torch.eye(3, dtype=torch.float64)
    turn = axis_angle_to_matrix(torch.tensor([0.0, 0.0, 4.0 * torch.pi / 180], dtype=torch.float64))
    p = pts[0, 3].double()
    for f in range(1, hulls.shape[0]):
        state.hulls[f] = hulls[f]
        state.targets[f] = segmentation.tolerance_table(hulls[f], 1)
        state.folded.append(f)
        a, b = state.segments
        a.motions[f] = RigidMotion(eye, torch.zeros(3, dtype=torch.float64))
        b.motions[f] = RigidMotion(turn, shifts[f].double() + p - turn @ p)  # about the point, moved
        a.scores[f] = b.scores[f] = 1.0
    config = SegmentationConfig()
    segmentation._update_masks(state, config)
    before = {f: state.segments[1].motions[f] for f in state.folded[1:]}
    segmentation.refine_history(state, SegmentationConfig(refine_motions="never"), MotionSearchConfig())
    assert all(state.segments[1].motions[f] is before[f] for f in before)
    segmentation.refine_history(state, config, MotionSearchConfig())
    for f in state.folded[1:]:
        m = state.segments[1].motions[f]
        assert float(rotation_angle(m.R)) < 0.5 * torch.pi / 180
        assert float((m.apply(p[None])[0] - (p + shifts[f].double())).norm()) < 1e-6  # still about its point


def _noisy_still_bar(seed, frames=12, sigma=0.002, points=None):
    """Bar A of the sliding bars, still, with 4 points (or ``points`` (P, 3)) clicked with ``sigma`` (m) of noise in
    every frame, the reference too; each frame's motion the closed-form fit from the reference clicks to its own."""
    from torchseg.motion_search import robust_kabsch

    grid, ref_hull, hulls, *_ = _sliding_bars(frames)
    g = torch.Generator().manual_seed(seed)
    true = points if points is not None else torch.tensor(
        [[0.06, 0.05, 0.05], [0.16, 0.05, 0.05], [0.06, 0.11, 0.05], [0.07, 0.05, 0.11]], dtype=torch.float64)
    pts = true + sigma * torch.randn(frames, *true.shape, generator=g, dtype=torch.float64)
    state = segmentation.start(ref_hull, grid, tracks_from_points3d(pts), 0, (tuple(range(true.shape[0])),))
    seg = state.segments[0]
    for f in range(1, frames):
        state.hulls[f] = ref_hull
        state.folded.append(f)
        seg.motions[f], _ = robust_kabsch(pts[0], pts[f])
        seg.scores[f] = 1.0
    return state, seg, pts


def test_closed_form_fits_are_redone_to_the_points_body_positions():
    """A still bar whose 4 points are clicked 2 mm off in every frame, one of them missing in each frame after
    the reference: each frame's fit from the reference clicks of its 3 rests on them alone; refitted to the
    points' body positions (averaged over the frames) the 3 carry the pose of all 4, and over 16 captures the
    mean rotation error falls (4.08 -> 3.79 degrees measured). With every point in every frame the reference
    pose's own error, which every frame shares, is all there is, and the refit leaves the error as it was."""
    import math

    from torchseg.motion import rotation_angle
    from torchseg.motion_search import robust_kabsch

    errors = {True: ([], []), False: ([], [])}
    for occluded in (True, False):
        for seed in range(16):
            state, seg, pts = _noisy_still_bar(seed)
            frames = state.folded[1:]
            if occluded:
                g = torch.Generator().manual_seed(100 + seed)
                for f in frames:
                    k = int(torch.randint(4, (1,), generator=g))
                    state.tracks.points[f, k] = math.nan
                    state.tracks.present[f, k] = False
                    seen = state.tracks.present[f]
                    seg.motions[f], _ = robust_kabsch(pts[0][seen], pts[f][seen])
            before, after = errors[occluded]
            before.append(torch.stack([rotation_angle(seg.motions[f].R) for f in frames]))
            assert segmentation.motions._refit_to_body(state, seg, SegmentationConfig(), MotionSearchConfig())
            after.append(torch.stack([rotation_angle(seg.motions[f].R) for f in frames]))
            assert all(0 < seg.scores[f] <= 1 for f in frames)
            assert torch.equal(seg.motions[0].R, torch.eye(3, dtype=seg.motions[0].R.dtype))  # the reference stays
    ratio = {k: float(torch.cat(a).mean() / torch.cat(b).mean()) for k, (b, a) in errors.items()}
    assert ratio[True] < 0.96 and abs(ratio[False] - 1) < 0.01, ratio


def test_body_refit_leaves_out_a_wrong_click_and_collinear_points():
    """One click 5 cm off in one frame (its fit from the other 3 points, as the robust fit gives it): left out
    of the body positions and of that frame's refit: the other frames' motions stay within a degree of the same
    capture's without it, and that frame's within the noise of 3 points of the truth (6.3 degrees from the
    reference clicks of those 3; with the wrong click kept, 18.8); points on a line (a rotation about it
    unseen): no frame is refitted."""
    from torchseg.motion import rotation_angle
    from torchseg.motion_search import robust_kabsch

    clean, seg_clean, _ = _noisy_still_bar(0)
    assert segmentation.motions._refit_to_body(clean, seg_clean, SegmentationConfig(), MotionSearchConfig())
    state, seg, pts = _noisy_still_bar(0)
    state.tracks.points[5, 2] += torch.tensor([0.05, 0.0, 0.0], dtype=state.tracks.points.dtype)
    seg.motions[5], inliers = robust_kabsch(pts[0], state.tracks.points[5].double())
    assert inliers.tolist() == [True, True, False, True]
    assert segmentation.motions._refit_to_body(state, seg, SegmentationConfig(), MotionSearchConfig())
    for f in state.folded[1:]:  # frame 5 on 3 points, the others as without it
        a, b = seg.motions[f], seg_clean.motions[f]
        off = float(rotation_angle(a.R.transpose(-1, -2) @ b.R) if f != 5 else rotation_angle(a.R))
        assert off < (1.0 if f != 5 else 10.0) * torch.pi / 180, (f, off)
    line = torch.tensor([[0.06, 0.07, 0.07], [0.10, 0.07, 0.07], [0.14, 0.07, 0.07]], dtype=torch.float64)
    state, seg, _ = _noisy_still_bar(1, points=line, sigma=0.0005)
    before = dict(seg.motions)
    assert not segmentation.motions._refit_to_body(state, seg, SegmentationConfig(), MotionSearchConfig())
    assert all(seg.motions[f] is before[f] for f in before)


def test_refine_history_with_views_refines_the_point_segments_on_finer_hulls(monkeypatch):
    """With views, the segments with 1 or 2 points (here bar B, not bar A with 3) go through
    ``refine_subvoxel`` over the folded frames, and its motions replace theirs with fresh scores."""
    grid, ref_hull, hulls, shifts, truth, pts, _ = _sliding_bars()
    tracks = tracks_from_points3d(pts.double())
    state = segmentation.start(ref_hull, grid, tracks, 0, ((0, 1, 2), (3,)))
    eye = torch.eye(3, dtype=torch.float64)
    for f in range(1, hulls.shape[0]):
        state.hulls[f] = hulls[f]
        state.targets[f] = segmentation.tolerance_table(hulls[f], 1)
        state.folded.append(f)
        for seg, shift in zip(state.segments, (torch.zeros(3), shifts[f])):
            seg.motions[f] = RigidMotion(eye, shift.double())
            seg.scores[f] = 0.5
    config = SegmentationConfig()
    segmentation._update_masks(state, config)
    calls = []

    def fake(region, motions, views, grid_, ref, motion_config, ref_points, points, frames):
        calls.append((views, region.shape[0], tuple(frames), tuple(ref_points.shape), tuple(points.shape)))
        return RigidMotion(motions.R, motions.t + torch.tensor([0.0, 0.0, 1e-3], dtype=motions.t.dtype))

    monkeypatch.setattr(segmentation.motions, "refine_subvoxel", fake)  # looked up where refine_history calls it
    segmentation.refine_history(state, config, MotionSearchConfig(subvoxel_factor=1), views="views")
    assert calls == []
    a_before = dict(state.segments[0].motions)
    b_before = dict(state.segments[1].motions)
    segmentation.refine_history(state, config, MotionSearchConfig(), views="views")
    F = hulls.shape[0]
    assert len(calls) == 1 and calls[0][0] == "views" and calls[0][2] == tuple(range(1, F))
    assert calls[0][3:] == ((1, 3), (F, 1, 3))
    b = state.segments[1]
    for f in range(1, F):
        a = state.segments[0].motions[f]  # 3 exact points: fixed by them (refitted to the same motion)
        assert torch.allclose(a.R, a_before[f].R, atol=1e-9) and torch.allclose(a.t, a_before[f].t, atol=1e-9)
        assert float((b.motions[f].t - b_before[f].t)[2]) > 0.5e-3  # the finer refinement's motion, kept
        assert 0 < b.scores[f] <= 1 and b.scores[f] != 0.5


def test_resolution_gives_what_the_motions_cannot_tell_apart_to_the_nearer_core():
    """Both bars keep still, so no frame tells their voxels apart: the coverage term is flat, and the
    proximity term gives each voxel well beyond the dead zone to the bar whose points are nearer."""
    state, ref_hull, hulls, truth = _bars_state()
    eye = torch.eye(3, dtype=torch.float64)
    for f in state.folded[1:]:
        state.hulls[f] = ref_hull
        for seg in state.segments:
            seg.motions[f] = RigidMotion(eye, torch.zeros(3, dtype=torch.float64))
    state.masks[:] = True
    config = SegmentationConfig(resolution_proximity=0.02)
    g = segmentation._core_distances(state, config)  # (2, V) voxels
    clear = (g[0] - g[1]).abs() > config.resolution_proximity_margin + 1
    assert int(clear.sum()) > 20
    nearer = torch.where(g[0] < g[1], 1, 2)
    idx = state.hull_index
    seg = segmentation.finish(state, hulls.shape[0], config)
    resolved = seg.resolved[idx[:, 0], idx[:, 1], idx[:, 2]].long()
    assert torch.equal(resolved[clear], nearer[clear])
    # without the term those voxels are a coin toss: both bars explain them equally
    flat = segmentation.finish(state, hulls.shape[0], SegmentationConfig(resolution_proximity=0.0))
    assert float(flat.confidence[idx[:, 0], idx[:, 1], idx[:, 2]][clear].max()) < 0.05


def test_no_surviving_seed_keeps_the_nearest_component_and_says_so():
    """Seeds all rejected: the piece next to them is kept, not a larger piece farther off (another segment's)."""
    from torchseg.errors import TorchsegWarning

    state, ref_hull, hulls, truth = _bars_state()
    x = state.hull_index[:, 0]
    lo, hi = int(x.min()), int(x.max())
    small, large = x <= lo + 1, x >= lo + 6  # two pieces of the bars, the far one larger
    assert int(large.sum()) > int(small.sum()) > 0
    seeds = (x >= lo + 2) & (x <= lo + 3)  # all seeds outside them: 1 voxel from the small piece, 3 from the other
    with pytest.warns(TorchsegWarning, match="no seed voxel of a segment passed.*nearest its seeds"):
        got = segmentation._connected_to(state, small | large, seeds, SegmentationConfig())
    assert torch.equal(got, small)
    # the piece within a voxel of the nearest counts too: both pieces one voxel from the seeds
    seeds = x == lo + 3
    with pytest.warns(TorchsegWarning, match="nearest its seeds"):
        got = segmentation._connected_to(state, (x <= lo + 2) | (x >= lo + 4), seeds, SegmentationConfig())
    assert torch.equal(got, (x <= lo + 2) | (x >= lo + 4))
    assert hi > lo + 6


def test_resolution_frames_are_capped_evenly_in_time_in_fold_order():
    """A long capture's resolution fits at most max_frames folded frames: the first and last in time,
    the rest spread evenly between them, in the order they were folded; frames with a rejected motion
    are left out first; no cap (0) or a short capture keeps them all."""
    from types import SimpleNamespace

    from torchseg.segmentation import _resolution_frames, frame_order

    order = frame_order(40, 10)  # 10, 11, ..., 39, 9, ..., 0
    seg = SimpleNamespace(skipped={12})
    state = SimpleNamespace(folded=order, segments=[seg])
    every = [f for f in order[1:] if f != 12]
    assert _resolution_frames(state, 0) == every and _resolution_frames(state, 100) == every
    capped = _resolution_frames(state, 6)
    assert len(capped) == 6 and min(capped) == 0 and max(capped) == 39 and 12 not in capped
    assert capped == [f for f in every if f in capped]  # fold order kept
    in_time = sorted(every)
    gaps = torch.diff(torch.tensor([in_time.index(f) for f in sorted(capped)]))
    assert int(gaps.max() - gaps.min()) <= 1  # evenly spread over the usable frames (to the rounding of one)


def _bars_folded_through_tolerance(hulls, config, wrong_b=0.0, wrong_both=0.0):
    """The sliding bars with their true motions (bar B's off by ``wrong_b`` metres along y, both bars' by
    ``wrong_both``), masks at the truth, every frame folded through ``choose_tolerance`` with the given hulls."""
    state, ref_hull, _, truth = _bars_state()
    idx = state.hull_index
    lab = truth[idx[:, 0], idx[:, 1], idx[:, 2]]
    state.masks = torch.stack([lab == 1, lab == 2])
    for f in range(1, hulls.shape[0]):
        for seg, off in zip(state.segments, (wrong_both, wrong_b + wrong_both)):
            m = seg.motions[f]
            seg.motions[f] = RigidMotion(m.R, m.t + torch.tensor([0.0, off, 0.0], dtype=m.t.dtype))
        segmentation.choose_tolerance(state, f, hulls[f], config)
    return state


def test_tolerance_grows_with_the_hull_noise_only():
    """Clean hulls keep the least tolerance; hulls eroded by a voxel all round (every mask a pixel in) cut
    the bars' surfaces under their true motions, and the capture's tolerance grows to 2, every folded
    frame's table with it. Off (noise_share 0) or capped (noise_tolerance_voxels 0) it stays 1."""
    from torchseg.grid import dilate

    _, _, hulls, _, _, _, _ = _sliding_bars()
    config = SegmentationConfig()
    clean = _bars_folded_through_tolerance(hulls, config)
    assert clean.tolerance == 1
    assert all(torch.equal(clean.targets[f], segmentation.tolerance_table(hulls[f], 1)) for f in clean.folded[1:])
    eroded = ~dilate(~hulls, 1)
    noisy = _bars_folded_through_tolerance(eroded, config)
    assert noisy.tolerance == 2
    for f in noisy.folded[1:]:
        assert torch.equal(noisy.targets[f], segmentation.tolerance_table(eroded[f], 2))
        assert noisy.noise[f][0] > 0.25 and noisy.noise[f][1] == 0  # the share outside at tolerance 1, 2
    assert _bars_folded_through_tolerance(eroded, SegmentationConfig(noise_share=0)).tolerance == 1
    from torchseg.errors import TorchsegWarning

    with pytest.warns(TorchsegWarning, match=r"tolerance of 2 voxels"):
        segmentation.finish(noisy, hulls.shape[0], config)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        segmentation.warn_if_raised(clean, config)
    assert _bars_folded_through_tolerance(eroded, SegmentationConfig(noise_tolerance_voxels=0)).tolerance == 1
    # a physical margin of two of these voxels is the least: the clean hulls keep it, and nothing is said
    wide = SegmentationConfig(tolerance_m=0.04)
    at_least = _bars_folded_through_tolerance(hulls, wide)
    assert at_least.tolerance == 2
    assert all(torch.equal(at_least.targets[f], segmentation.tolerance_table(hulls[f], 2)) for f in at_least.folded[1:])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        segmentation.warn_if_raised(at_least, wide)


def test_one_wrong_fit_does_not_loosen_the_tolerance():
    """Bar B's point fit 2.5 voxels off in every frame puts most of its voxels outside the clean hull, but
    that is its own error, not the hull's noise: the median over the segments keeps the tolerance at 1."""
    _, _, hulls, _, _, _, _ = _sliding_bars()
    config = SegmentationConfig()
    state = _bars_folded_through_tolerance(hulls, config, wrong_b=0.05)
    assert state.tolerance == 1
    assert all(float(state.noise[f].max()) == 0 for f in state.folded[1:])  # the lower median: bar A's


def test_fits_a_voxel_off_are_not_taken_for_hull_noise():
    """Every fit 1.2 voxels off along y (clicks a pixel off on small segments) puts a face of each bar outside
    the clean hull at tolerance 1, but half a voxel's nudge undoes it: the tolerance stays 1. On hulls eroded
    all round no nudge helps, and it grows."""
    from torchseg.grid import dilate

    _, _, hulls, _, _, _, _ = _sliding_bars()
    config = SegmentationConfig()
    state = _bars_folded_through_tolerance(hulls, config, wrong_both=0.024)
    off = segmentation.lands_inside(state.hull_points, state.segments[0].motions[1][None],
                                    segmentation.tolerance_table(hulls[1], 1), state.grid, 1)[0]
    assert not bool(off[state.masks[0]].all())  # without the nudge bar A's face would be outside
    assert state.tolerance == 1
    assert _bars_folded_through_tolerance(~dilate(~hulls, 1), config, wrong_both=0.024).tolerance == 2


def test_a_changed_tolerance_recomputes_the_rows_of_frames_folded_before():
    """Frame 1 clean, frames 2 and 3 eroded: the tolerance grows at frame 3 (the median frame is noisy
    then), frame 1's table with it, and its cached consistency rows give way to rows at the new tolerance."""
    from torchseg.grid import dilate

    _, _, hulls, _, _, _, _ = _sliding_bars()
    mixed = torch.cat([hulls[:2], ~dilate(~hulls[2:], 1)])
    config = SegmentationConfig()
    state, _, _, truth = _bars_state()
    idx = state.hull_index
    lab = truth[idx[:, 0], idx[:, 1], idx[:, 2]]
    state.masks = torch.stack([lab == 1, lab == 2])
    state.folded = [0]
    tolerances, first_rows = [], None
    for f in range(1, mixed.shape[0]):
        state.folded.append(f)
        segmentation.choose_tolerance(state, f, mixed[f], config)
        tolerances.append(state.tolerance)
        if f == 1:
            first_rows = segmentation._consistent_rows(state, config)[:, 0].clone()
    assert tolerances == [1, 1, 2]
    assert torch.equal(state.targets[1], segmentation.tolerance_table(mixed[1], 2))
    rows = segmentation._consistent_rows(state, config)  # (S, T, V)
    expect = segmentation.lands_inside(state.hull_points, RigidMotion.stack([s.motions[1] for s in state.segments]),
                                       segmentation.tolerance_table(mixed[1], 2), state.grid, 2)
    assert torch.equal(rows[:, 0], expect) and not torch.equal(rows[:, 0], first_rows)  # not the cached rows
    assert first_rows[0, lab == 1].all() and first_rows[1, lab == 2].all()  # each bar inside under its motion


def test_own_voxels_away_from_others_match_a_dilation_per_segment():
    """The one-pass owner filter of the tolerance's witnesses against the obvious reference: each segment's
    sole voxels minus the dilation (``AWAY_VOXELS``) of every voxel another segment claims."""
    from types import SimpleNamespace

    from torchseg.grid import dilate
    from torchseg.segmentation import tolerance

    g = torch.Generator().manual_seed(0)
    for _ in range(3):
        hull = torch.rand(20, 18, 22, generator=g) > 0.3
        idx = hull.nonzero()
        centres = torch.rand(5, 3, generator=g) * torch.tensor([20.0, 18.0, 22.0])
        d = torch.cdist(idx.float(), centres)
        masks = (d <= d.min(1, keepdim=True).values + 2.0).T.contiguous()
        masks &= torch.rand(5, idx.shape[0], generator=g) > 0.05
        state = SimpleNamespace(masks=masks, segments=list(range(5)), hull_index=idx)
        rows = [0, 2, 3]
        claims = masks.sum(0)
        lo = idx.min(0).values
        local = (idx - lo).unbind(1)
        expect = []
        for s in rows:
            others = torch.zeros(*(idx.max(0).values - lo + 1).tolist(), dtype=torch.bool)
            others[local] = claims - masks[s].long() > 0
            expect.append(masks[s] & (claims == 1) & ~dilate(others, tolerance.AWAY_VOXELS)[local])
        got = tolerance._own_interior(state, rows)
        assert torch.equal(got, torch.stack(expect)) and bool(got.any())


def test_tolerance_table_matches_the_window_it_stands_for():
    """The separable table against the obvious reference: ``table[j]`` holds when a hull voxel lies in the
    window ``j - t .. j + t - 1`` along every axis (an occupied centre within L-inf < t of a point in cell j - 1)."""
    g = torch.Generator().manual_seed(1)
    hull = torch.rand(9, 7, 8, generator=g) > 0.93
    for t in (1, 2, 3):
        table = segmentation.tolerance_table(hull, t)
        assert table.shape == tuple(n + 1 for n in hull.shape)
        occupied = hull.nonzero()
        for j in [(0, 0, 0), (3, 2, 4), (9, 7, 8), (5, 1, 0), *(torch.randint(0, 8, (20, 3), generator=g).tolist())]:
            lo, hi = torch.tensor(j) - t, torch.tensor(j) + t - 1
            expect = bool(((occupied >= lo) & (occupied <= hi)).all(1).any())
            assert bool(table[tuple(j)]) == expect, (t, j)


def _reduced_by_definition(state, config, core):
    """The masks' reductions as they are defined, over every folded frame at once (the slow obvious way)."""
    rows = segmentation._consistent_rows(state, config)  # (S, T, V)
    count = core.sum(1)
    share = (rows & core[:, None]).sum(-1) / count.clamp_min(1)[:, None]
    accepted = ~((count[:, None] > 0) & (share < config.min_core_consistency))
    keep = (rows | ~accepted[:, :, None]).all(1)
    strict = (segmentation._consistent_rows(state, config, strict=True) | ~accepted[:, :, None]).all(1)
    return keep, accepted, strict


def test_masks_fold_frames_in_as_the_definition_over_every_frame():
    """The masks' reductions over the accepted frames are kept from fold to fold and only extended by the new
    frame; they match the reduction over every frame at once after each fold, after an early frame's motion
    changes (bar B's frame 1 then fails its core and is no longer accepted), after the tolerance changes every
    frame's tolerant rows (and frame 1 is accepted again), and after a segment is removed."""
    from torchseg.segmentation.consistency import _consistent_in_accepted, _strict_in_accepted
    from torchseg.segmentation.masks import _cores

    _, _, hulls, _, _, _, _ = _sliding_bars(frames=6)
    config = SegmentationConfig()
    state, _, _, truth = _bars_state()
    state.folded = [0]

    def check():
        core = _cores(state, config)
        keep, accepted = _consistent_in_accepted(state, config, core)
        want_keep, want_accepted, want_strict = _reduced_by_definition(state, config, core)
        assert torch.equal(accepted, want_accepted) and torch.equal(keep, want_keep)
        assert torch.equal(_strict_in_accepted(state, config, accepted), want_strict)
        return accepted

    for f in range(1, 4):
        state.hulls[f] = hulls[f]
        state.targets[f] = segmentation.tolerance_table(hulls[f], state.tolerance)
        state.folded.append(f)
        assert check().all()
    check()  # again with nothing new: the kept reductions as they are
    b = state.segments[1]
    eye = torch.eye(3, dtype=torch.float64)
    # bar B's frame 1 two voxels off across the bar: its core falls outside at tolerance 1
    segmentation._set_motion(state, b, 1, RigidMotion(eye, torch.tensor([0.04, 0.04, 0.0], dtype=torch.float64)), 0.0)
    accepted = check()
    assert not bool(accepted[1, 0]) and bool(accepted[1, 1:].all()) and bool(accepted[0].all())
    # at tolerance 2 it keeps its core: frame 1 is accepted again, with the strict rows (not tied to the tolerance)
    # unchanged, so the strict reduction must notice the accepted frames change
    state.tolerance = 2
    for f in state.folded[1:]:
        state.targets[f] = segmentation.tolerance_table(hulls[f], 2)
    for key in [k for k in state.consistency if not k[2]]:
        del state.consistency[key]
    assert check().all()
    removed = state.segments.pop(0)
    state.masks = state.masks[1:]
    from torchseg.segmentation.state import _forget

    _forget(state, removed)
    assert not any(k[0] == removed.id for k in [*state.consistency, *state.reduced])
    check()


def test_tolerance_table_says_whether_an_occupied_centre_lies_within_the_tolerance():
    """``tolerance_table`` against its definition: for a point q off the voxel lattice (in voxel units),
    ``table[floor(q) + 1]`` is set iff some occupied voxel centre j has |j - q| < t on every axis
    (the table covers q in [-1, n) per axis)."""
    g = torch.Generator().manual_seed(4)
    for shape in ((9, 8, 7), (1, 5, 1)):
        hull = torch.rand(*shape, generator=g) > 0.93
        centres = hull.nonzero().float()  # (n, 3)
        q = torch.rand(400, 3, generator=g) * (torch.tensor(shape) + 1) - 1  # [-1, n): the table's cells
        q = q.floor() + 0.05 + 0.9 * (q - q.floor())  # off every cell face
        for t in (1, 2, 3):
            table = segmentation.tolerance_table(hull, t)
            assert table.shape == tuple(n + 1 for n in shape)
            got = table[tuple((q.floor().long() + 1).T)]
            expect = ((centres[None] - q[:, None]).abs() < t).all(-1).any(1)  # (400,)
            assert torch.equal(got, expect), (shape, t)


def test_a_split_off_segment_keeps_its_parents_motion_only_where_its_points_moved_with_it(monkeypatch):
    """``_estimate_or_follow``: a frame where the segment's 1-2 points moved with its guess (the motion of the
    segment it split from) keeps the guess without a search; a frame where they did not is searched afresh, and so
    is a segment with 3 points (its own closed-form fit is exact)."""
    from torchseg.segmentation import motions as seg_motions

    state, ref_hull, hulls, truth = _bars_state()
    bar = state.segments[1]  # bar B slides 2 voxels a frame
    true = {f: bar.motions[f] for f in state.folded[1:]}
    searched = []
    monkeypatch.setattr(seg_motions, "_estimate", lambda st, seg, f, c, m: searched.append(f))
    config, motion_config = SegmentationConfig(), MotionSearchConfig()
    bar.guesses = dict(true)
    assert len(bar.points) == 3
    assert not seg_motions._estimate_or_follow(state, bar, state.folded[1], config, motion_config)
    assert searched == [state.folded[1]]
    searched.clear()
    bar.points = bar.points[:2]
    # the guess is B's own motion: kept in every frame, scored, no search
    bar.guesses = dict(true)
    for f in state.folded[1:]:
        bar.motions[f] = RigidMotion.identity(dtype=torch.float64)
        assert seg_motions._estimate_or_follow(state, bar, f, config, motion_config)
        assert torch.allclose(bar.motions[f].t, true[f].t) and 0.9 < bar.scores[f] <= 1.0
    assert searched == []
    # the guess is bar A's (it stays): B's points are 2f voxels from it, so every frame is searched
    bar.guesses = {f: RigidMotion.identity(dtype=torch.float64) for f in state.folded[1:]}
    kept = [seg_motions._estimate_or_follow(state, bar, f, config, motion_config) for f in state.folded[1:]]
    assert kept == [False] * len(kept) and searched == state.folded[1:]
    # a guess a quarter voxel off still counts as moving with it; no guess at all is searched
    searched.clear()
    f = state.folded[1]
    bar.guesses = {f: RigidMotion(true[f].R, true[f].t + 0.25 * state.grid.voxel_size)}
    assert seg_motions._estimate_or_follow(state, bar, f, config, motion_config)
    bar.guesses = {}
    assert not seg_motions._estimate_or_follow(state, bar, f, config, motion_config) and searched == [f]


def _dumbbell_state(neck: int = 3):
    """Two 7-voxel cubes joined along x by a one-voxel neck of ``neck`` voxels, as a bare state for the resolution's
    flat settle: a grid, the hull's voxels and two segments whose cores are set by the test."""
    from types import SimpleNamespace

    from torchseg.grid import VoxelGrid

    n = 7 + neck + 7
    grid = VoxelGrid.from_bounds((0.0, 0.0, 0.0), (0.01 * (n + 1), 0.08, 0.08), 0.01)
    hull = torch.zeros(grid.shape, dtype=torch.bool)
    assert hull.shape[0] >= n + 1 and min(hull.shape[1:]) >= 8
    hull[1:8, 1:8, 1:8] = True
    hull[8 + neck:8 + neck + 7, 1:8, 1:8] = True
    hull[8:8 + neck, 4, 4] = True
    idx = hull.nonzero()
    state = SimpleNamespace(grid=grid, hull_index=idx, hull_points=grid.index_to_world(idx.double()),
                            ref_hull=hull, segments=[SimpleNamespace(core=None, points=(), origin=None)
                                                     for _ in range(2)])
    return state, idx


def test_flat_voxels_are_settled_at_the_neck_not_halfway_between_the_seeds():
    """Nothing tells the two segments apart (uniform weights, confidence 0 everywhere): the random walk from the
    seeds cuts the dumbbell at its neck, though the second segment's seed sits right past the neck, nearer to
    much of the first cube than the first segment's own seed at the cube's far face (nearest-seed would cut there)."""
    from torchseg.segmentation.resolution import _settle_flat

    state, idx = _dumbbell_state()
    x = idx[:, 0]
    a_seed = (x == 1) & (idx[:, 1] == 4) & (idx[:, 2] == 4)
    b_seed = (x == 11) & (idx[:, 1] == 4) & (idx[:, 2] == 4)  # the second cube's face at the neck
    state.segments[0].core, state.segments[1].core = a_seed, b_seed
    V = idx.shape[0]
    q = torch.full((2, V), 0.5, dtype=torch.float64)
    config = SegmentationConfig(resolution_flat_margin=0.25)
    got = _settle_flat(state, config, q, torch.zeros(V, dtype=torch.long), torch.zeros(V, dtype=torch.float64))
    first_cube, second_cube = x <= 7, x >= 11
    assert bool((got[first_cube] == 0).all()) and bool((got[second_cube] == 1).all())
    # the nearest seed would give the first cube's neck side to the second segment
    pts = state.hull_points
    nearer_b = (pts - pts[b_seed]).norm(dim=1) < (pts - pts[a_seed]).norm(dim=1)
    assert int((nearer_b & first_cube).sum()) > 20
    # off (margin 0): the resolution's own argmax stands
    off = _settle_flat(state, SegmentationConfig(resolution_flat_margin=0.0), q, torch.zeros(V, dtype=torch.long),
                       torch.zeros(V, dtype=torch.float64))
    assert bool((off == 0).all())


def test_flat_settle_keeps_decided_voxels_and_respects_the_margin():
    """Decided voxels (confidence above the margin) keep their segment and seed the walk; a flat voxel only goes to a
    segment whose weight is within the margin of its top one; a flat region no seed reaches keeps its argmax."""
    from torchseg.segmentation.resolution import _settle_flat

    state, idx = _dumbbell_state()
    x = idx[:, 0]
    V = idx.shape[0]
    decided_b = x >= 14  # the second cube's far half: decided for segment 1
    q = torch.full((2, V), 0.5, dtype=torch.float64)
    q[:, decided_b] = torch.tensor([[0.0], [1.0]], dtype=torch.float64)
    resolved = torch.where(decided_b, 1, 0)
    confidence = torch.where(decided_b, 1.0, 0.0).double()
    config = SegmentationConfig(resolution_flat_margin=0.25)
    got = _settle_flat(state, config, q, resolved, confidence)
    assert bool((got[x >= 11] == 1).all())  # the walk from the decided half fills its cube
    # only segment 1 has seeds: the first cube, reachable only through the neck, goes to it too
    assert bool((got[x <= 7] == 1).all())
    # unless segment 1's weight there is below the margin: then it stays with segment 0
    q2 = q.clone()
    q2[:, x <= 7] = torch.tensor([[0.6], [0.3]], dtype=torch.float64)
    conf2 = torch.where(x <= 7, 0.2, confidence)  # still flat (0.2 < 0.25), but 0.3 < 0.6 - 0.25
    got2 = _settle_flat(state, config, q2, resolved, conf2)
    assert bool((got2[x <= 7] == 0).all())


def test_random_walker_matches_a_dense_solve_of_the_laplacian_system():
    """The conjugate-gradient walk against a dense solve of (L_uu + pull I) x = B x_s + pull prior on a random hull."""
    from torchseg.segmentation.resolution import _face_neighbours, _random_walker

    g = torch.Generator().manual_seed(3)
    state, idx = _dumbbell_state()
    V = idx.shape[0]
    unknown = torch.rand(V, generator=g) < 0.8
    seed_label = torch.randint(0, 3, (V,), generator=g)
    prior = torch.rand(3, V, generator=g, dtype=torch.float64)
    neighbours = _face_neighbours(state)
    got = _random_walker(neighbours, unknown, seed_label, prior, pull=1e-2, tolerance=1e-10, iterations=5000)
    # the slow obvious reference: the whole Laplacian, dense
    A = torch.zeros(V, V, dtype=torch.float64)
    for v in range(V):
        for u in neighbours[v].tolist():
            if u >= 0:
                A[v, u] = 1.0
    L = torch.diag(A.sum(1)) - A
    u, s = unknown, ~unknown
    onehot = torch.nn.functional.one_hot(seed_label, 3).double().T  # (3, V)
    rhs = -(L[u][:, s] @ onehot[:, s].T) + 1e-2 * prior[:, u].T  # (W, 3)
    want = torch.linalg.solve(L[u][:, u] + 1e-2 * torch.eye(int(u.sum()), dtype=torch.float64), rhs).T
    torch.testing.assert_close(got, want, atol=1e-6, rtol=0)
    assert float(got.min()) > -1e-6  # probabilities (a maximum principle), up to the pull


def test_body_refit_weighs_each_observation_by_its_uncertainty():
    """A still bar whose 4 points are clicked with 1 mm of noise, one of them with 6 mm, and the tracks say so
    (``Tracks.sigma``): weighed by their inverse variances the fits turn less than with every point weighed alike
    (the same clicks with one sigma for all), over 16 captures (mean rotation error ratio 0.75 measured); tracks
    with no sigma (0, as given 3-D tracks without one) are weighed alike."""
    from torchseg.motion import rotation_angle
    from torchseg.motion_search import robust_kabsch

    errors = {"weighed": [], "alike": []}
    for seed in range(16):
        for kind in errors:
            state, seg, pts = _noisy_still_bar(seed, sigma=0.001)
            g = torch.Generator().manual_seed(200 + seed)
            pts[:, 1] += 0.005 * torch.randn(pts.shape[0], 3, generator=g, dtype=pts.dtype)  # 1 + 5 mm: about 6
            sigma = torch.full(pts.shape[:2], 0.001, dtype=pts.dtype)
            if kind == "weighed":
                sigma[:, 1] = 0.006
            state.tracks = tracks_from_points3d(pts, sigma)
            for f in state.folded[1:]:
                seg.motions[f], _ = robust_kabsch(pts[0], pts[f])
            assert segmentation.motions._refit_to_body(state, seg, SegmentationConfig(), MotionSearchConfig())
            errors[kind].append(torch.stack([rotation_angle(seg.motions[f].R) for f in state.folded[1:]]))
    ratio = float(torch.cat(errors["weighed"]).mean() / torch.cat(errors["alike"]).mean())
    assert ratio < 0.8, ratio
    state, seg, pts = _noisy_still_bar(0)
    weights = segmentation.motions._precisions(state, seg, state.folded)
    assert torch.equal(weights, torch.ones_like(weights))
