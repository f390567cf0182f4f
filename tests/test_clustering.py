import dataclasses
import math

import numpy as np
import pytest
import scipy.linalg
import scipy.stats
import torch
from scipy.sparse.csgraph import connected_components

from torchseg.clustering import (
    ClusteringConfig,
    PointClusters,
    _chi2_quantile_table,
    _fit_scores,
    _gls_score,
    _JointSums,
    _Series,
    cluster_points,
    update_clusters,
)
from torchseg.errors import ConfigError, ShapeError
from torchseg.evaluate import adjusted_rand_index
from torchseg.motion import axis_angle_to_matrix
from torchseg.synthetic import make_scene
from torchseg.triangulation import tracks_from_points3d, triangulate

SEVENTY_DEGREES = math.radians(70)


def hinge(F=8, max_angle=SEVENTY_DEGREES, noise=0.0, joint_point=False, seed=0, dtype=torch.float64):
    """Two rigid sets about a hinge at the origin (z axis): A still, B turning; true labels.

    With ``joint_point`` a B point sits 1 cm from the joint (the last point).
    """
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(6, 3, generator=g, dtype=torch.float64) * torch.tensor([0.25, 0.06, 0.06]) \
        - torch.tensor([0.30, 0.03, 0.03])
    b = torch.rand(6, 3, generator=g, dtype=torch.float64) * torch.tensor([0.25, 0.06, 0.06]) \
        + torch.tensor([0.05, -0.03, -0.03])
    if joint_point:
        b = torch.cat([b, torch.tensor([[0.008, 0.006, 0.0]], dtype=torch.float64)])
    angle = max_angle * torch.linspace(0, 1, F, dtype=torch.float64)
    R = axis_angle_to_matrix(angle[:, None] * torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))  # (F, 3, 3)
    X = torch.cat([a.expand(F, -1, -1), b @ R.transpose(-1, -2)], 1)  # (F, N, 3)
    if noise:
        X = X + noise * torch.randn(X.shape, generator=g, dtype=torch.float64)
    labels = torch.cat([torch.zeros(len(a), dtype=torch.long), torch.ones(len(b), dtype=torch.long)])
    return X.to(dtype), labels


def refines(old, new):
    """Whether every cluster of ``new`` lies inside one cluster of ``old`` (points labelled in both)."""
    for label in new.unique().tolist():
        if label >= 0 and old[(new == label) & (old >= 0)].unique().numel() > 1:
            return False
    return True


def numpy_ratios(X, present, cov, order, config):
    """The pair evidence by the slow obvious loop over pairs and frames (scipy's chi-square quantiles)."""
    N = X.shape[1]
    tail = math.erfc(config.threshold_sigmas / math.sqrt(2))
    floor_var = config.floor_m**2 / (2 * config.threshold_sigmas**2)
    ratio = np.full((N, N), np.nan)
    for i in range(N):
        for j in range(N):
            if i == j:
                continue
            d, w = [], []
            for f in order:
                if not (present[f, i] and present[f, j]):
                    continue
                diff = X[f, i] - X[f, j]
                u = diff / np.linalg.norm(diff)
                d.append(np.linalg.norm(diff))
                w.append(1 / (u @ (cov[f, i] + cov[f, j]) @ u + floor_var))
                if len(d) < 2:
                    continue
                dd, ww = np.array(d), np.array(w)
                chi2 = (ww * (dd - (ww * dd).sum() / ww.sum()) ** 2).sum()
                q = np.sqrt(chi2 / scipy.stats.chi2.isf(tail, len(d) - 1))
                ratio[i, j] = q if np.isnan(ratio[i, j]) else max(ratio[i, j], q)
    return ratio


def test_two_rigid_sets(device):
    X, truth = hinge(noise=0.0005)
    tracks = tracks_from_points3d(X.to(device), sigma=0.0005)
    res = cluster_points(tracks)
    assert res.labels.device.type == device.type
    assert adjusted_rand_index(res.labels.cpu(), truth) == 1.0
    assert res.clusters == (tuple(range(6)), tuple(range(6, 12)))
    assert res.frames == tuple(range(8)) and res.reference_frame == 0
    assert res.max_deviation.shape == (2, 8) and (res.max_ratio <= 1).all()
    assert res.members_present.tolist() == [[6] * 8, [6] * 8]
    assert (res.max_deviation[:, 0] == 0).all()  # the reference frame against itself
    assert not res.ambiguous.any()


def random_covariances(shape, g, low=0.0003, high=0.003):
    """Random anisotropic covariances (*shape, 3, 3): standard deviations in [low, high] (m) along random axes."""
    A = torch.randn(*shape, 3, 3, generator=g, dtype=torch.float64)
    Q, _ = torch.linalg.qr(A)
    sd = low + (high - low) * torch.rand(*shape, 3, generator=g, dtype=torch.float64)
    return Q @ torch.diag_embed(sd.square()) @ Q.transpose(-1, -2)


def test_pair_evidence_matches_a_loop_over_pairs():
    X, _ = hinge(F=6, noise=0.001, seed=1)
    g = torch.Generator().manual_seed(2)
    present = torch.rand(6, 12, generator=g) > 0.25
    present[:, 0] = False  # never seen
    present[0, 3] = False  # missing in the reference frame: anchored in a later frame
    present[:, 5] = False
    present[4, 5] = True  # seen once: no comparison
    X = torch.where(present[..., None], X, float("nan"))
    sigma = 0.0005 + 0.002 * torch.rand(6, 12, generator=g, dtype=torch.float64)
    config = ClusteringConfig(threshold_sigmas=3.0, floor_m=0.002)
    order = [2, 0, 5, 1, 3, 4]
    isotropic = tracks_from_points3d(X, sigma=sigma)
    cov = random_covariances((6, 12), g)
    anisotropic = dataclasses.replace(isotropic, covariance=torch.where(present[..., None, None], cov, float("nan")))
    for tracks in (isotropic, anisotropic):
        res = cluster_points(tracks, frames=order[1:], reference_frame=order[0], config=config)
        ref = numpy_ratios(X.numpy(), present.numpy(), tracks.covariances().numpy(), order, config)
        np.testing.assert_allclose(res.ratio.numpy(), ref, rtol=1e-9, equal_nan=True)
        assert res.labels[0] == -1  # never seen
        # every member pair of a cluster stays rigid; the evidence recomputed per frame agrees
        for s, members in enumerate(res.clusters):
            m = list(members)
            assert np.nan_to_num(ref[np.ix_(m, m)], nan=0).max() <= 1
            for k, f in enumerate(res.frames):
                seen = [i for i in m if present[f, i]]
                assert res.members_present[s, k] == len(seen)
                devs = [abs(np.linalg.norm(X[f, i] - X[f, j]).item() - res.anchor[i, j].item())
                        for i in seen for j in seen if i < j]
                if devs:
                    assert res.max_deviation[s, k].item() == pytest.approx(max(devs), abs=1e-12)
                else:
                    assert math.isnan(res.max_deviation[s, k].item())
    assert not torch.allclose(res.ratio, cluster_points(isotropic, order[1:], order[0], config).ratio, equal_nan=True)


def test_chi_square_quantiles_match_scipy():
    for sigmas in (2.0, 4.0, 6.5):
        q = _chi2_quantile_table(40, sigmas)
        assert q[0] == math.inf and q[1].item() == pytest.approx(sigmas**2, rel=1e-12)  # 1 dof: the k-sigma test
        ref = scipy.stats.chi2.isf(math.erfc(sigmas / math.sqrt(2)), np.arange(1, 41))
        np.testing.assert_allclose(q[1:].numpy(), ref, rtol=1e-12)


def test_evidence_accumulates_over_frames():
    """A distance off by +-2 sigma in every frame: no frame pair is significant, the sequence is."""
    F, s = 20, 0.001
    X = torch.zeros(F, 3, 3, dtype=torch.float64)
    X[:, 1, 0] = 0.3 + 4 * s * (torch.arange(F, dtype=torch.float64) % 2)  # point 1 jitters along the line to point 0
    X[:, 2, 0] = -0.3  # point 2 stays put
    per_point = s / math.sqrt(2)  # two points: distance variance s^2
    config = ClusteringConfig(floor_m=1e-6)
    early = cluster_points(tracks_from_points3d(X[:6], sigma=per_point), config=config)
    assert early.clusters == ((0, 1, 2),)  # six frames are not enough evidence yet
    # no pair of frames alone is significant: a change of 4 s against 4 sigma of sqrt(2) s
    assert early.max_ratio[0].max().item() == pytest.approx(4 * s / (4 * math.sqrt(2) * s), rel=1e-5)
    res = cluster_points(tracks_from_points3d(X, sigma=per_point), config=config)
    chi2 = F * (2 * s) ** 2 / s**2
    expected = math.sqrt(chi2 / scipy.stats.chi2.isf(math.erfc(4 / math.sqrt(2)), F - 1))
    assert res.ratio[0, 1].item() == pytest.approx(expected, rel=1e-6) and expected > 1.2
    assert res.ratio[0, 2].item() == pytest.approx(0.0, abs=1e-6)
    assert res.clusters == ((0, 2), (1,))


def test_distance_uncertainty_is_the_covariance_along_the_pair():
    """Points uncertain sideways (5 mm) but not along their line (0.5 mm): a 6 mm change is significant."""
    X = torch.zeros(4, 2, 3, dtype=torch.float64)
    X[:, 1, 0] = 0.3 + 0.006 * torch.tensor([0.0, 1.0, 1.0, 0.0], dtype=torch.float64)
    cov = torch.diag(torch.tensor([0.0005, 0.005, 0.005], dtype=torch.float64) ** 2).expand(4, 2, 3, 3)
    worst = tracks_from_points3d(X, sigma=0.005)
    config = ClusteringConfig(floor_m=1e-4)
    along = cluster_points(dataclasses.replace(worst, covariance=cov.clone()), config=config)
    assert along.ratio[0, 1].item() > 1 and len(along.clusters) == 2
    assert cluster_points(worst, config=config).ratio[0, 1].item() < 0.2  # worst-direction sigma: 10x too large


def numpy_gls(X, present, cov, p, members, floor_var):
    """The fit of point p to members by the slow obvious route: per frame the full covariance of
    p's distances to the members present, one stacked least-squares problem for the constants."""
    rows, rhs, blocks = [], [], []
    index = {a: k for k, a in enumerate(members)}
    for f in range(X.shape[0]):
        here = [a for a in members if present[f, p] and present[f, a]]
        if not here:
            continue
        u = [(X[f, p] - X[f, a]) / np.linalg.norm(X[f, p] - X[f, a]) for a in here]
        S = np.array([[u[i] @ cov[f, p] @ u[j] + (i == j) * (u[i] @ cov[f, a] @ u[i] + floor_var)
                       for j in range(len(here))] for i, a in enumerate(here)])
        for a in here:
            row = np.zeros(len(members))
            row[index[a]] = 1.0
            rows.append(row)
            rhs.append(np.linalg.norm(X[f, p] - X[f, a]))
        blocks.append(S)
    A, b = np.array(rows), np.array(rhs)
    W = scipy.linalg.block_diag(*blocks)
    used = A.any(0)
    A = A[:, used]
    Wi = np.linalg.inv(W)
    level = np.linalg.solve(A.T @ Wi @ A, A.T @ Wi @ b)
    r = b - A @ level
    chi2, dof = r @ Wi @ r, len(b) - used.sum()
    return (chi2 - dof) / math.sqrt(2 * dof)


def test_fit_scores_match_a_stacked_least_squares_reference():
    X, truth = hinge(F=7, noise=0.001, seed=11)
    g = torch.Generator().manual_seed(12)
    present = torch.rand(7, 12, generator=g) > 0.2
    cov = random_covariances((7, 12), g)
    tracks = dataclasses.replace(tracks_from_points3d(torch.where(present[..., None], X, float("nan")), sigma=0.001),
                                 covariance=torch.where(present[..., None, None], cov, float("nan")))
    config = ClusteringConfig()
    series = _Series.of(tracks, range(7), config)
    labels = truth.clone()
    labels[[3, 9]] = 1 - labels[[3, 9]]  # two points on the wrong side: fits are scored against each set
    fits = torch.ones(12, 2, dtype=torch.bool)
    fits[0, 1] = False  # not a candidate: not scored
    scores = _fit_scores(series, 7, labels, fits, config)
    assert scores[0, 1] == math.inf
    for p in range(12):
        for c in range(2):
            if not fits[p, c]:
                continue
            members = [a for a in range(12) if labels[a] == c and a != p]
            ref = numpy_gls(X.numpy(), present.numpy(), cov.numpy(), p, members, config.floor_variance)
            assert scores[p, c].item() == pytest.approx(ref, rel=1e-8, abs=1e-8)


def test_joint_sums_kept_from_fold_to_fold_match_the_sums_over_every_frame():
    """The joint test extends the sums of earlier folds by the new frames only: at every k, and for a member first
    seen late, the same scores as summed over all k frames at once (float64: the expanded residual form loses
    nothing measurable); a result folded on twice from one earlier state keeps each branch's sums apart."""
    F = 9
    X, truth = hinge(F=F, noise=0.001, seed=21)
    g = torch.Generator().manual_seed(22)
    present = torch.rand(F, 12, generator=g) > 0.25
    present[:5, 7] = False  # a member first seen in frame 5
    cov = random_covariances((F, 12), g)
    tracks = dataclasses.replace(tracks_from_points3d(torch.where(present[..., None], X, float("nan")), sigma=0.001),
                                 covariance=torch.where(present[..., None, None], cov, float("nan")))
    config = ClusteringConfig()
    p = torch.arange(12)
    members = torch.stack([torch.where((truth == truth[i]) & (p != i), p, -1) for i in range(12)])
    sums = _JointSums.following(None, tracks, (), tuple(range(F)), config)
    kept = _Series.of(tracks, range(F), config, sums)
    fresh = _Series.of(tracks, range(F), config)
    for k in (1, 2, 5, 6, 9):
        assert _gls_score(kept, k, p, members) == pytest.approx(_gls_score(fresh, k, p, members), rel=1e-9, abs=1e-9)
        assert {e.k for e in sums.entries.values()} == {k}
    # two branches from one state: each scores as the sums over its own frames
    base = cluster_points(tracks, frames=[1, 2, 3], last=False)
    branches = {last: update_clusters(base, tracks, last, last=True) for last in (4, 8)}
    for last, branch in branches.items():
        whole = cluster_points(tracks, frames=[1, 2, 3, last])
        assert torch.equal(branch.labels, whole.labels) and torch.equal(branch.ambiguous, whole.ambiguous)
        frames = (0, 1, 2, 3, last)
        stored = _Series.of(tracks, frames, config, branch.joint_sums)  # at its own k, read from the sums alone
        assert branch.joint_sums.entries
        for key, entry in list(branch.joint_sums.entries.items()):
            pk, mk = torch.tensor(key[:1]), torch.tensor([key[1:]])
            got = _gls_score(stored, entry.k, pk, mk)
            assert got == pytest.approx(_gls_score(_Series.of(tracks, frames, config), entry.k, pk, mk),
                                        rel=1e-9, abs=1e-9)


def test_fit_scores_are_calibrated_under_correlated_noise():
    """Rigid sets with anisotropic noise: the score is ~N(0, 1). Summing the pair chi-squares as if
    independent ignores the point's noise common to all its distances and spreads wider (measured:
    sd 1.45 against 1.04), so weak points would look misfit by noise alone."""
    T, m, F = 300, 5, 8  # trials, members, frames
    g = torch.Generator().manual_seed(13)
    base = torch.randn(T, m + 1, 3, generator=g, dtype=torch.float64) * 0.04
    base[:, 0] += torch.tensor([0.3, 0.0, 0.0], dtype=torch.float64)  # p off to one side, as past a joint
    cov = random_covariances((F, T * (m + 1)), g, low=0.0005, high=0.004)
    noise = (torch.linalg.cholesky(cov) @ torch.randn(F, T * (m + 1), 3, 1, generator=g, dtype=torch.float64))[..., 0]
    X = base.reshape(-1, 3) + noise  # (F, T * (m + 1), 3): every trial static, far from the others
    X = X + 10.0 * torch.arange(T, dtype=torch.float64).repeat_interleave(m + 1)[:, None]
    tracks = dataclasses.replace(tracks_from_points3d(X, sigma=0.001), covariance=cov)
    config = ClusteringConfig(floor_m=1e-5)
    series = _Series.of(tracks, range(F), config)
    p = torch.arange(T) * (m + 1)
    members = p[:, None] + torch.arange(1, m + 1)
    z = _gls_score(series, F, p, members)
    assert abs(z.mean().item()) < 0.25 and 0.75 < z.std().item() < 1.3
    d, var, _ = series.pairs(slice(None), p[:, None].expand(-1, m), members)  # (F, T, m)
    w = 1 / var
    chi2 = (w * (d - (w * d).sum(0) / w.sum(0)).square()).sum((0, 2))
    naive = (chi2 - m * (F - 1)) / math.sqrt(2 * m * (F - 1))
    print(f"score mean {z.mean().item():.3f} sd {z.std().item():.3f}; independent-pairs sd {naive.std().item():.3f}")
    assert naive.std().item() > 1.3


def test_late_and_fleeting_points():
    X, truth = hinge(F=8, noise=0.0005, seed=7)
    present = torch.ones(8, 12, dtype=torch.bool)
    present[:3, 2] = False  # appears in frame 3
    present[:, 9] = False
    present[4, 9] = True  # seen in frame 4 only
    tracks = tracks_from_points3d(torch.where(present[..., None], X, float("nan")), sigma=0.0005)
    batch = cluster_points(tracks)
    res = cluster_points(tracks, frames=[])
    for f in range(1, 8):
        res = update_clusters(res, tracks, f)
        assert len(res.clusters) == 2
        # one frame cannot tell which of the two segments a point moves with: undecided (-1) until a second
        assert (res.labels[2] >= 0) == (f >= 4) and bool(res.ambiguous[2]) == (f == 3)
        assert res.labels[9] == -1 and bool(res.ambiguous[9]) == (f >= 4)
    assert torch.equal(res.labels, batch.labels) and torch.equal(res.ambiguous, batch.ambiguous)
    others = torch.tensor([i for i in range(12) if i != 9])
    assert adjusted_rand_index(res.labels[others], truth[others]) == 1.0  # point 2 placed by its evidence


def test_point_seen_only_while_the_segments_are_in_one_pose_is_undecided():
    """B turns away and back; a B point seen only in the first and last frames, where B is where it
    started, is rigid with both segments and no evidence can say which: label -1, ambiguous."""
    X, truth = hinge(F=6, noise=0.0005, seed=8)
    angle = torch.tensor([0.0, 30.0, 60.0, 60.0, 30.0, 0.0], dtype=torch.float64).deg2rad()
    R = axis_angle_to_matrix(angle[:, None] * torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    noise = 0.0005 * torch.randn(6, 6, 3, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    X[:, 6:] = X[0, 6:] @ R.transpose(-1, -2) + noise
    present = torch.ones(6, 12, dtype=torch.bool)
    present[1:5, 11] = False
    tracks = tracks_from_points3d(torch.where(present[..., None], X, float("nan")), sigma=0.0005)
    res = cluster_points(tracks)
    assert res.labels[11] == -1 and res.ambiguous[11] and len(res.clusters) == 2
    assert torch.nan_to_num(res.ratio[11], nan=0.0).max() <= 1  # rigid with everything it was seen with
    assert adjusted_rand_index(res.labels[:11], truth[:11]) == 1.0
    present[2, 11] = True  # one frame with the segments apart decides it
    seen = cluster_points(tracks_from_points3d(torch.where(present[..., None], X, float("nan")), sigma=0.0005))
    assert adjusted_rand_index(seen.labels, truth) == 1.0 and not seen.ambiguous[11]


def test_point_near_a_joint_does_not_merge_the_segments():
    X, truth = hinge(F=10, noise=0.0003, joint_point=True, seed=3)
    tracks = tracks_from_points3d(X, sigma=0.0003)
    # a threshold at the noise level of the small humanoid (1.5 cm): the 1 cm point moves less
    res = cluster_points(tracks, config=ClusteringConfig(floor_m=0.015))
    j = X.shape[1] - 1
    rigid = torch.nan_to_num(res.ratio, nan=0.0) <= 1
    assert rigid[j].all()  # the joint point is rigid with both segments...
    n_components, _ = connected_components(rigid.numpy(), directed=False)
    assert n_components == 1  # ...so single linkage would chain them into one cluster
    assert len(res.clusters) == 2
    others = torch.arange(j)
    assert adjusted_rand_index(res.labels[others], truth[others]) == 1.0
    # rigid with both segments and fitting both: while more frames may come, left undecided, not forced into either
    open_ = cluster_points(tracks, config=ClusteringConfig(floor_m=0.015), last=False)
    assert torch.equal(open_.labels[others], res.labels[others])
    assert open_.labels[j] == -1 and open_.ambiguous[j] and open_.ambiguous.sum() == 1
    # after the last frame it joins the cluster the best partition puts it with, one of the two, still ambiguous
    assert res.labels[j] in (0, 1) and res.ambiguous[j] and res.ambiguous.sum() == 1
    assert len(res.clusters) == 2


def test_clusters_stop_changing_once_separated():
    X, truth = hinge(F=12, noise=0.0005, seed=4)
    X[6:, 6:] = X[5, 6:]  # the hinge stops after frame 5
    tracks = tracks_from_points3d(X, sigma=0.0005)
    res = cluster_points(tracks, frames=[])
    history = []
    for f in range(1, 12):
        res = update_clusters(res, tracks, f)
        history.append(res)
    done = next(k for k, r in enumerate(history) if adjusted_rand_index(r.labels, truth) == 1.0)
    assert done < 5
    for r in history[done + 1 :]:
        assert torch.equal(r.labels, history[done].labels) and r.clusters == history[done].clusters
        assert r.parents == (0, 1)
    # evidence kept for unchanged clusters equals evidence computed in one go
    batch = cluster_points(tracks)
    assert torch.equal(batch.labels, history[-1].labels)
    assert torch.allclose(batch.max_deviation, history[-1].max_deviation, equal_nan=True)
    assert torch.equal(batch.members_present, history[-1].members_present)


@pytest.mark.parametrize("preset", ["arm", "arm_hand", "chain", "humanoid"])
def test_sequence_only_splits(preset_tracks, preset):
    """Folded one frame at a time as the pipeline does: each partition of the decided points
    refines the previous one (no two points of different clusters ever share one later in the
    sequence unless one of them passed through the undecided pool), clusters stay mutually
    rigid, and the last partition is cluster_points over all frames."""
    tracks, _ = preset_tracks(preset)
    res = cluster_points(tracks, frames=[])
    assert res.clusters == (tuple(range(tracks.num_points)),)
    splits = 0
    for f in range(1, tracks.frames):
        new = update_clusters(res, tracks, f)
        assert refines(res.labels, new.labels), f
        for members in new.clusters:
            inside = new.ratio[list(members)][:, list(members)]
            assert torch.nan_to_num(inside, nan=0.0).max() <= 1
        # a cluster only changes (splits, or returns points to the pool) once it holds a non-rigid pair
        for members in res.clusters:
            m = list(members)
            if new.labels[m].unique().numel() > 1 or (new.labels[m] < 0).any():
                assert (new.ratio[m][:, m] > 1).any(), (f, members)
                splits += 1
        res = new
    assert splits >= 1
    batch = cluster_points(tracks)
    assert res.clusters == batch.clusters and torch.equal(res.labels, batch.labels)
    assert torch.equal(res.ambiguous, batch.ambiguous)


def test_refinement_check_catches_a_merge():
    """The check the sequence test relies on fails on a merge and passes a split and pool joins."""
    old = torch.tensor([0, 0, 1, 1, -1])
    assert refines(old, torch.tensor([0, 1, 2, 2, 2]))  # a split; the undecided point joins
    assert refines(old, torch.tensor([0, -1, 1, 1, 1]))
    assert not refines(old, torch.tensor([0, 0, 0, 1, 1]))  # point 2 moved into cluster 0


def test_deterministic_and_order_free():
    X, truth = hinge(noise=0.0005, seed=5)
    tracks = tracks_from_points3d(X, sigma=0.0005)
    a, b = cluster_points(tracks), cluster_points(tracks)
    assert torch.equal(a.labels, b.labels) and a.clusters == b.clusters
    perm = torch.randperm(12, generator=torch.Generator().manual_seed(6))
    c = cluster_points(tracks_from_points3d(X[:, perm], sigma=0.0005))
    assert adjusted_rand_index(c.labels, truth[perm]) == 1.0
    one_by_one = cluster_points(tracks, frames=[])
    for f in range(1, 8):
        one_by_one = update_clusters(one_by_one, tracks, [f])
    assert torch.equal(one_by_one.labels, a.labels)
    chunked = cluster_points(tracks, config=ClusteringConfig(chunk_bytes=1))
    assert torch.equal(chunked.labels, a.labels) and torch.allclose(chunked.ratio, a.ratio, equal_nan=True)
    assert torch.allclose(chunked.max_deviation, a.max_deviation, equal_nan=True)
    assert torch.allclose(chunked.max_ratio, a.max_ratio, equal_nan=True)


@pytest.fixture(scope="module")
def preset_tracks():
    cache = {}

    def get(preset, size="small", **kw):
        key = (preset, size, tuple(sorted(kw.items())))
        if key not in cache:
            syn = make_scene(preset, size, occlusion=True, **kw)
            sc = syn.scene
            cache[key] = (triangulate(sc.cameras, sc.uv, sc.visible, point_ids=sc.point_ids), syn.truth)
        return cache[key]

    return get


@pytest.mark.parametrize("preset", ["arm", "arm_hand", "chain", "humanoid"])
def test_presets_recover_true_segments(preset_tracks, preset):
    """The preset's own noise, occlusion on, the CI size. A point is left undecided only where the
    evidence fits two clusters (e.g. a humanoid point near the shoulder whose joint-test ratio is
    under 1 against both the torso and its arm), never for more than a few points; every decided
    point is right."""
    tracks, truth = preset_tracks(preset)
    res = cluster_points(tracks)
    seg = truth.point_segment
    _check_undecided(res, seg, max_share=0.05)
    placed = res.labels >= 0
    assert adjusted_rand_index(res.labels[placed], seg[placed]) == 1.0
    assert len(res.clusters) == len(truth.segment_names)
    assert res.cluster_point_ids()[0][0] == "p0"


@pytest.mark.parametrize("preset", ["arm", "arm_hand"])
def test_arms_at_half_a_pixel(preset_tracks, preset):
    """Above the presets' noise: every decided point is right; on arm_hand two forearm points near
    the wrist stay rigid with the hand's single point over the whole sequence (the hand turns back
    to where it started) and are left undecided rather than guessed."""
    tracks, truth = preset_tracks(preset, noise_px=0.5)
    res = cluster_points(tracks)
    seg = truth.point_segment
    placed = res.labels >= 0
    assert adjusted_rand_index(res.labels[placed], seg[placed]) == 1.0
    assert len(res.clusters) == len(truth.segment_names)
    _check_undecided(res, seg, max_share=0.25)


def _check_undecided(res, seg, max_share):
    """Few points undecided, each flagged ambiguous and rigid with every member of two clusters or more,
    one of them not its own segment's: left out because the evidence cannot tell, not by accident."""
    unplaced = (res.labels < 0).nonzero().squeeze(1).tolist()
    assert len(unplaced) <= max_share * len(seg) and res.ambiguous[unplaced].all()
    for p in unplaced:
        fits = [c for c in res.clusters if (torch.nan_to_num(res.ratio[p, list(c)], nan=0.0) <= 1).all()]
        assert len(fits) >= 2 and any(seg[c[0]] != seg[p] for c in fits), p


def _humanoid_checks(tracks, truth, res):
    """11 mutually rigid clusters, every point decided: the adjusted Rand index over all points."""
    assert len(res.clusters) == len(truth.segment_names) == 11
    for members in res.clusters:
        inside = res.ratio[list(members)][:, list(members)]
        assert torch.nan_to_num(inside, nan=0.0).max() <= 1
    assert (res.labels >= 0).all() and not res.ambiguous.any()
    return adjusted_rand_index(res.labels, truth.point_segment)


def test_humanoid_noise_free(preset_tracks):
    tracks, truth = preset_tracks("humanoid", "small", noise_px=0.0)
    assert _humanoid_checks(tracks, truth, cluster_points(tracks)) == 1.0


def test_humanoid_full_size_recovers_the_segments(preset_tracks):
    """0.5 px, 12 cameras, occlusion on, 640x480 (the CI size, 320x240, is in the preset tests)."""
    tracks, truth = preset_tracks("humanoid", "full")
    res = cluster_points(tracks)
    assert _humanoid_checks(tracks, truth, res) == 1.0
    one_by_one = cluster_points(tracks, frames=[])
    for f in range(1, tracks.frames):  # as the pipeline folds the frames
        one_by_one = update_clusters(one_by_one, tracks, f)
    assert one_by_one.clusters == res.clusters


def test_humanoid_points_are_decidable(preset_tracks):
    """The preset's motion ends away from its start and turns every joint by 30 degrees or more,
    so that every point is seen in two frames or more and, between two frames where it is seen,
    its distance to some point of each other segment changes by over 2 cm (at rest at both ends,
    a thigh point seen only in the first and last frames had no such change)."""
    tracks, truth = preset_tracks("humanoid", "small", noise_px=0.0)
    seg, X = truth.point_segment, truth.points3d
    assert (tracks.present.sum(0) >= 2).all()
    d = (X[:, :, None] - X[:, None, :]).norm(dim=-1)  # (F, N, N)
    both = tracks.present[:, :, None] & tracks.present[:, None, :]
    change = torch.where(both, d, -1.0).amax(0) - torch.where(both, d, 1e9).amin(0)  # (N, N)
    S = len(truth.segment_names)
    onehot = torch.nn.functional.one_hot(seg, S).bool()  # (N, S)
    best = torch.where(onehot[None, :, :], change[:, :, None], -1.0).amax(1)  # (N, S) over each segment's points
    print(f"smallest largest change: {best[~onehot].min().item() * 1000:.1f} mm")
    assert (best[~onehot] > 0.015).all()


def test_bad_inputs_and_tiny_cases():
    X, _ = hinge(F=3)
    tracks = tracks_from_points3d(X)
    with pytest.raises(ShapeError, match="tracks: expected torchseg.triangulation.Tracks"):
        cluster_points(X)
    with pytest.raises(ShapeError, match=r"reference_frame: expected integers in \[0, 3\), got 3"):
        cluster_points(tracks, reference_frame=3)
    with pytest.raises(ShapeError, match=r"frames: expected integers in \[0, 3\), got 5"):
        cluster_points(tracks, frames=[1, 5])
    with pytest.raises(ShapeError, match="got 1 twice"):
        cluster_points(tracks, frames=[1, 1])
    res = cluster_points(tracks, frames=np.array([1]), reference_frame=np.int64(0))  # numpy integers are fine
    assert res.frames == (0, 1)
    with pytest.raises(ShapeError, match="frames: expected integers"):
        cluster_points(tracks, frames=[1.5])
    with pytest.raises(ShapeError, match="got 1 twice"):
        update_clusters(res, tracks, 1)
    with pytest.raises(ShapeError, match="tracks: expected 12 points like the clusters, got 2"):
        update_clusters(res, tracks_from_points3d(X[:, :2]), 2)
    with pytest.raises(ShapeError, match="clusters: expected PointClusters"):
        update_clusters(res.labels, tracks, 2)
    bad = dataclasses.replace(tracks, points=tracks.points.clone())
    bad.points[1, 4, 0] = float("nan")
    with pytest.raises(ShapeError, match="finite points, sigma >= 0 and covariance where present.*frame 1, point 4"):
        cluster_points(bad)
    bad = dataclasses.replace(tracks, covariance=tracks.covariances().clone())
    bad.covariance[2, 7, 0, 1] = float("nan")
    with pytest.raises(ShapeError, match="covariance where present.*frame 2, point 7"):
        cluster_points(bad)
    stale = dataclasses.replace(res, pair_frames=None)
    with pytest.raises(ShapeError, match="clusters: expected the pair state"):
        update_clusters(stale, tracks, 2)
    with pytest.raises(ConfigError, match="floor_m: expected a finite number > 0, got 0"):
        ClusteringConfig(floor_m=0)
    with pytest.raises(ConfigError, match="threshold_sigmas: expected a finite number > 0, got 0"):
        ClusteringConfig(threshold_sigmas=0.0)
    with pytest.raises(ShapeError, match="point_ids: expected the tracks' point ids"):
        res.cluster_point_ids()

    empty = cluster_points(tracks_from_points3d(torch.zeros(4, 0, 3)))
    assert empty.labels.shape == (0,) and empty.clusters == () and empty.max_deviation.shape == (0, 4)
    single = cluster_points(tracks_from_points3d(torch.zeros(4, 1, 3)))
    assert single.labels.tolist() == [-1] and single.clusters == ()
    ref_only = cluster_points(tracks, frames=[])  # nothing compared yet: one cluster of everything
    assert ref_only.clusters == (tuple(range(12)),) and torch.isfinite(ref_only.anchor).sum() == 12 * 11
    assert torch.isnan(ref_only.ratio).all() and not ref_only.ambiguous.any()
    moved = ref_only.to("cpu")
    assert isinstance(moved, PointClusters) and moved.frames == (0,)


def test_after_the_last_frame_an_open_point_joins_the_cluster_it_clearly_fits():
    """Two sets about a hinge that turns only 8 degrees, 0.5 mm of noise: while more frames may come, many points stay
    open for both clusters (rigid with both so far). After the last, a point joins the one the best partition puts it
    with where it fits by k sigma better than the other: only ever its own set, and the clusters only grow; one folded
    on from an open state with ``last`` is the same as ``cluster_points`` over all the frames."""
    joined = 0
    for seed in (1, 2):
        X, truth = hinge(F=12, max_angle=math.radians(8), seed=seed)
        X = X + 0.0005 * torch.randn(X.shape, generator=torch.Generator().manual_seed(100 + seed), dtype=X.dtype)
        tracks = tracks_from_points3d(X, sigma=0.0005)
        open_, closed = cluster_points(tracks, last=False), cluster_points(tracks)
        assert int((open_.labels < 0).sum()) >= 4
        new = (open_.labels < 0) & (closed.labels >= 0)
        joined += int(new.sum())
        d = open_.labels >= 0  # nobody moved: the decided points are grouped as they were
        before, after = open_.labels[d], closed.labels[d]
        assert torch.equal(before[:, None] == before[None], after[:, None] == after[None])
        for p in new.nonzero()[:, 0].tolist():
            members = (closed.labels == closed.labels[p]) & (open_.labels >= 0)
            assert bool((truth[members] == truth[p]).all()), (seed, p)
        folded = update_clusters(cluster_points(tracks, frames=range(1, 11), last=False), tracks, 11, last=True)
        assert torch.equal(folded.labels, closed.labels)
    assert joined >= 3


def test_after_the_last_frame_clusters_kept_apart_only_by_their_history_merge():
    """Procedural chain seed 35 with every camera turned 0.1 degrees (bench_faults' rotation_0.1deg): the pair ratios
    move by about 0.01 (one of link1's points with one of link0's: 1.00 against 1.01 clean), enough for the early
    folds to send link1's two points to different clusters; clusters never merge while frames follow, so they stayed
    two one-point clusters to the end (the link then grew two segments). After the last frame clusters whose union
    is mutually rigid and that the best partition puts together merge: on the clean capture and the turned one,
    link1's two points are one cluster, every cluster is mutually rigid and holds one segment's points, and the
    decided points are grouped as the open folds grouped them or merged. (Whether the early folds part the two
    points hangs on a ratio at 1: it is not asserted.)"""
    from torchseg import triangulation
    from torchseg.config import load

    syn = make_scene("random", "full", seed=35)
    cams = syn.scene.cameras
    g = torch.Generator().manual_seed(35)
    axes = torch.randn(len(cams), 3, generator=g, dtype=torch.float64)
    turn = axis_angle_to_matrix(axes / axes.norm(dim=-1, keepdim=True) * math.radians(0.1)).to(cams.R.dtype)
    turned = dataclasses.replace(syn.scene, cameras=type(cams)(cams.names, cams.K, turn @ cams.R, cams.t, cams.dist,
                                                               cams.resolution))
    config = load(None, [f"hull.voxel_size={syn.voxel_size}"])
    truth = syn.truth.point_segment
    link = [int(i) for i in (truth == 1).nonzero()[:, 0]]
    assert len(link) == 2
    for scene in (syn.scene, turned):
        tracks = triangulation.scene_tracks(scene, config.triangulation)
        open_ = cluster_points(tracks, last=False)
        closed = cluster_points(tracks)
        assert int(closed.labels[link[0]]) >= 0 and closed.labels[link[0]] == closed.labels[link[1]]
        for members in closed.clusters:
            m = list(members)
            assert torch.nan_to_num(closed.ratio[m][:, m], nan=0.0).max() <= 1
            assert truth[m].unique().numel() == 1, members
        d = open_.labels >= 0  # the decided points are grouped as they were, or merged
        assert bool(((open_.labels[d][:, None] == open_.labels[d][None]) <=
                     (closed.labels[d][:, None] == closed.labels[d][None])).all())
