import dataclasses
import math

import numpy as np
import pytest
import torch
from scipy.sparse.csgraph import connected_components

from torchseg.clustering import ClusteringConfig, PointClusters, cluster_points, update_clusters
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


def numpy_ratios(X, present, sigma, order, config):
    """The pair evidence by the slow obvious loop over pairs and frames."""
    N = X.shape[1]
    ratio = np.full((N, N), np.nan)
    for i in range(N):
        for j in range(N):
            if i == j:
                continue
            anchor = None
            for f in order:
                if not (present[f, i] and present[f, j]):
                    continue
                d = np.linalg.norm(X[f, i] - X[f, j])
                var = sigma[f, i] ** 2 + sigma[f, j] ** 2
                if anchor is None:
                    anchor = (d, var)
                    continue
                thr = max(config.floor_m, config.threshold_sigmas * math.sqrt(var + anchor[1]))
                q = abs(d - anchor[0]) / thr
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
    tracks = tracks_from_points3d(X, sigma=sigma)
    config = ClusteringConfig(threshold_sigmas=3.0, floor_m=0.002)
    order = [2, 0, 5, 1, 3, 4]
    res = cluster_points(tracks, frames=order[1:], reference_frame=order[0], config=config)
    ref = numpy_ratios(X.numpy(), present.numpy(), sigma.numpy(), order, config)
    np.testing.assert_allclose(res.ratio.numpy(), ref, rtol=1e-10, equal_nan=True)
    assert res.labels[0] == -1 and res.labels[5] >= 0  # never seen; seen once, with others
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
        assert (res.labels[2] >= 0) == (f >= 3) and (res.labels[9] >= 0) == (f >= 4)
    assert torch.equal(res.labels, batch.labels)
    others = torch.tensor([i for i in range(12) if i != 9])
    assert adjusted_rand_index(res.labels[others], truth[others]) == 1.0  # point 2 placed by its evidence
    assert res.ambiguous[9]  # one common frame: rigid so far with everything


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
    assert res.labels[j] >= 0 and res.ambiguous[j] and res.ambiguous.sum() == 1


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


@pytest.mark.parametrize("refine_only", [False, True])
def test_sequence_never_merges(preset_tracks, refine_only):
    tracks, _ = preset_tracks("chain", noise_px=0.3, seed=1)
    config = ClusteringConfig(refine_only=refine_only)
    res = cluster_points(tracks, frames=[], config=config)
    for f in range(1, tracks.frames):
        new = update_clusters(res, tracks, f, config)
        if refine_only:
            assert refines(res.labels, new.labels)
        else:  # two clusters always hold a non-rigid pair: their union can never form again
            for a in range(len(new.clusters)):
                for b in range(a + 1, len(new.clusters)):
                    cross = new.ratio[list(new.clusters[a])][:, list(new.clusters[b])]
                    assert torch.nan_to_num(cross, nan=0.0).max() > 1
        for members in new.clusters:
            inside = new.ratio[list(members)][:, list(members)]
            assert torch.nan_to_num(inside, nan=0.0).max() <= 1
        res = new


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

    def get(preset, **kw):
        key = (preset, tuple(sorted(kw.items())))
        if key not in cache:
            syn = make_scene(preset, "small", occlusion=True, **kw)
            sc = syn.scene
            cache[key] = (triangulate(sc.cameras, sc.uv, sc.visible, point_ids=sc.point_ids), syn.truth)
        return cache[key]

    return get


@pytest.mark.parametrize("preset", ["arm", "arm_hand", "chain"])
def test_presets_recover_true_segments(preset_tracks, preset):
    tracks, truth = preset_tracks(preset)  # the preset's own noise, occlusion on
    for refine_only in (False, True):
        res = cluster_points(tracks, config=ClusteringConfig(refine_only=refine_only))
        assert adjusted_rand_index(res.labels, truth.point_segment) == 1.0
        assert len(res.clusters) == len(truth.segment_names)
    assert res.cluster_point_ids()[0][0] == "p0"


@pytest.mark.parametrize("preset", ["arm", "arm_hand"])
def test_arms_at_half_a_pixel(preset_tracks, preset):
    tracks, truth = preset_tracks(preset, noise_px=0.5)
    res = cluster_points(tracks)
    assert adjusted_rand_index(res.labels, truth.point_segment) == 1.0


def test_humanoid(preset_tracks):
    """Noise-free: every point the evidence places is right. At the preset's 0.5 px some
    segment pairs (pelvis/torso: 9.5 mm largest true distance change) move less than the
    triangulation noise (27 mm at the small size), so ARI 1.0 is out of reach there."""
    tracks, truth = preset_tracks("humanoid", noise_px=0.0)
    res = cluster_points(tracks)
    decided = ~res.ambiguous
    assert adjusted_rand_index(res.labels[decided], truth.point_segment[decided]) == 1.0
    assert adjusted_rand_index(res.labels, truth.point_segment) > 0.9
    noisy, _ = preset_tracks("humanoid")
    res = cluster_points(noisy)
    ari = adjusted_rand_index(res.labels, truth.point_segment)
    print(f"humanoid at the preset noise: ARI {ari:.3f}, {len(res.clusters)} clusters")
    for members in res.clusters:
        inside = res.ratio[list(members)][:, list(members)]
        assert torch.nan_to_num(inside, nan=0.0).max() <= 1
    assert ari > 0.2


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
    with pytest.raises(ShapeError, match="finite points and sigma >= 0 where present.*frame 1, point 4"):
        cluster_points(bad)
    with pytest.raises(ConfigError, match="floor_m: expected a finite number > 0, got 0"):
        ClusteringConfig(floor_m=0)
    with pytest.raises(ConfigError, match="threshold_sigmas"):
        ClusteringConfig(threshold_sigmas=-1.0)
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
