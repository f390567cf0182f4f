"""Tracker identity switches: found on the synthetic family where injected, never on clean tracks, swapped back."""

import dataclasses
import warnings

import pytest
import torch

from torchseg import identity_switches as ids
from torchseg import pipeline, triangulation
from torchseg.clustering import ClusteringConfig
from torchseg.config import load
from torchseg.errors import ConfigError, TorchsegWarning
from torchseg.evaluate import score_run
from torchseg.synthetic import make_scene

CC = ClusteringConfig()


def _find(tracks, config=None):
    return ids.find_switches(tracks, config, CC)


def _repair(tracks, config=None):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fixed, found = ids.repair_switches(tracks, config, CC)
    return fixed, found, [str(w.message) for w in caught if issubclass(w.category, TorchsegWarning)]


@pytest.fixture(scope="module")
def family():
    """Tracks of six procedural scenes and their truth (small: the clicks are as noisy, the cameras fewer pixels)."""
    out = []
    for seed in (0, 3, 7, 11, 14, 17):
        syn = make_scene("random", "small", seed=seed)
        out.append((seed, triangulation.scene_tracks(syn.scene), syn.truth.point_segment))
    return out


def _exchanged(tracks, a, b, frames):
    F, N = tracks.present.shape
    perm = torch.arange(N).repeat(F, 1)
    perm[frames, a], perm[frames, b] = b, a
    return ids._permuted(tracks, perm)


def test_permuted_moves_every_per_point_field_as_a_loop_would(family):
    _, tracks, _ = family[0]
    F, N = tracks.present.shape
    perm = torch.stack([torch.randperm(N, generator=torch.Generator().manual_seed(f)) for f in range(F)])
    got = ids._permuted(tracks, perm)
    for f in range(F):
        for n in range(N):
            m = int(perm[f, n])
            for name in ("points", "present", "reprojection_error", "sigma", "rejected", "covariance"):
                assert torch.equal(getattr(got, name)[f, n].nan_to_num(), getattr(tracks, name)[f, m].nan_to_num())
            for name in ("views", "dropped"):
                assert torch.equal(getattr(got, name)[f, :, n], getattr(tracks, name)[f, :, m])


def test_clean_tracks_have_no_switch(family):
    for seed, tracks, _ in family:
        assert not bool((_find(tracks) >= 0).any()), seed
    for preset in ("arm", "arm_hand", "chain"):
        syn = make_scene(preset, "small")
        assert not bool((_find(triangulation.scene_tracks(syn.scene)) >= 0).any()), preset


def test_injected_switches_are_found_and_swapped_back(family):
    """Two points of different segments exchanged for 1 to F/3 frames: every switch reported was injected (no
    frame, no pair that was not), and most are found (measured 165 of 173 in every frame on seeds 0-39). A
    switch the repair finds is undone exactly: the tracks are the clean ones again."""
    injected = found_frames = 0
    for seed, tracks, seg in family:
        F, N = tracks.present.shape
        g = torch.Generator().manual_seed(seed)
        for _ in range(4):
            a, b = sorted(torch.randperm(N, generator=g)[:2].tolist())
            length = int(torch.randint(1, max(2, F // 3), (1,), generator=g))
            start = int(torch.randint(1, F - length + 1, (1,), generator=g))
            frames = [f for f in range(start, start + length) if bool(tracks.present[f, a] & tracks.present[f, b])]
            if seg[a] == seg[b] or not frames:
                continue
            fixed, found, said = _repair(_exchanged(tracks, a, b, frames))
            injected += len(frames)
            assert len(found) <= 1 and len(said) == len(found), (seed, a, b, found)
            if found:
                assert (found[0].a, found[0].b) == (a, b) and set(found[0].frames) <= set(frames), (seed, found)
                found_frames += len(found[0].frames)
                if found[0].frames == tuple(frames):
                    for name in ("points", "covariance", "sigma"):
                        assert torch.equal(getattr(fixed, name).nan_to_num(), getattr(tracks, name).nan_to_num())
                    assert torch.equal(fixed.views, tracks.views)
    assert injected >= 40
    assert found_frames >= 0.85 * injected, (found_frames, injected)


def test_switch_lasting_most_frames_leaves_two_consistent_tracks(family):
    """Exchanged in most frames, the medians take the exchange for the truth: the repair exchanges the other
    frames instead, which leaves each id one point's consistent track."""
    seed, tracks, seg = family[1]
    F, N = tracks.present.shape
    a = 0
    b = int((seg != seg[a]).nonzero()[0, 0])
    both = (tracks.present[:, a] & tracks.present[:, b]).nonzero()[:, 0].tolist()
    most = both[: len(both) * 3 // 4]
    fixed, found, _ = _repair(_exchanged(tracks, a, b, most))
    assert len(found) == 1
    rest = [f for f in both if f not in most]
    assert set(found[0].frames) <= set(rest) and found[0].frames
    swapped_all = _exchanged(tracks, a, b, both)
    for f in found[0].frames:
        assert torch.equal(fixed.points[f].nan_to_num(), swapped_all.points[f].nan_to_num())


def test_disabled_or_too_short_finds_nothing(family):
    _, tracks, seg = family[0]
    a = 0
    b = int((seg != seg[a]).nonzero()[0, 0])
    switched = _exchanged(tracks, a, b, [3])
    assert bool((_find(switched) >= 0).any())
    fixed, found, said = _repair(switched, ids.IdentitySwitchConfig(enabled=False))
    assert fixed is switched and not found and not said
    short = dataclasses.replace(
        switched, **{k: getattr(switched, k)[:3] for k in ("points", "present", "views", "dropped",
                                                             "reprojection_error", "sigma", "rejected", "covariance")})
    assert not bool((_find(short) >= 0).any())  # 3 frames: no median can outvote a switched one


@pytest.mark.parametrize("key, value, says", [
    ("partner_share", 1.5, "identity_switches.partner_share"),
    ("min_common_frames", 2, "identity_switches.min_common_frames"),
    ("enabled", 1, "identity_switches.enabled"),
])
def test_config_refuses_bad_values(key, value, says):
    with pytest.raises(ConfigError, match=says):
        ids.IdentitySwitchConfig(**{key: value})


def _swapped_scene(scene, a, b, frames):
    uv, vis = scene.uv.clone(), scene.visible.clone()
    uv[frames, :, a], uv[frames, :, b] = scene.uv[frames, :, b], scene.uv[frames, :, a]
    vis[frames, :, a], vis[frames, :, b] = scene.visible[frames, :, b], scene.visible[frames, :, a]
    return dataclasses.replace(scene, uv=uv, visible=vis)


def test_pipeline_repairs_a_switch_and_says_so():
    """The arm with an upper-arm and a forearm point exchanged in frames 3-5 (bench_faults' tracks_swapped):
    without the repair each of the two is clustered alone; with it the run is the clean one."""
    syn = make_scene("arm", "small")
    seg = syn.truth.point_segment
    a = 0
    b = int((seg != seg[a]).nonzero()[0, 0])
    scene = _swapped_scene(syn.scene, a, b, [3, 4, 5])
    config = load(None, [f"hull.voxel_size={syn.voxel_size}"])
    clean = score_run(pipeline.run(syn.scene, config), syn.truth)
    result = pipeline.run(scene, config)
    acc = score_run(result, syn.truth)
    ids_ = syn.scene.point_ids
    said = [w for w in result.warnings if "identity switch" in w]
    assert len(said) == 1 and ids_[a] in said[0] and ids_[b] in said[0] and "3, 4, 5" in said[0]
    assert acc["cluster_ari"] == 1.0
    assert acc["mean_iou"] >= clean["mean_iou"] - 0.01
    assert len(result.segmentation.segment_ids) == 2
    off = pipeline.run(scene, load(None, [f"hull.voxel_size={syn.voxel_size}", "identity_switches.enabled=false"]))
    assert score_run(off, syn.truth)["cluster_ari"] < 1.0  # the fault is real at this size
