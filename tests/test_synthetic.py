import numpy as np
import pytest
import torch

from torchseg.errors import ConfigError
from torchseg.motion import rotation_angle
from torchseg.synthetic import PRESETS, make_scene


@pytest.fixture(scope="module", params=sorted(PRESETS))
def syn(request):
    return make_scene(request.param, "small", occlusion=True, noise_px=0.0)


def test_truth_motions_move_points(syn):
    truth, ref = syn.truth, syn.scene.reference_frame
    m = truth.motions[truth.point_segment]  # (N, F)
    moved = m.apply(truth.points3d[ref][:, None, None, :].expand(-1, syn.scene.frames, 1, 3)).squeeze(-2)
    assert torch.allclose(moved.transpose(0, 1), truth.points3d, atol=1e-5)
    eye = torch.eye(3).expand_as(truth.motions.R[:, ref])
    assert torch.allclose(truth.motions.R[:, ref], eye, atol=1e-6)


def test_observations_are_projections(syn):
    sc, truth = syn.scene, syn.truth
    uv, depth = sc.cameras.project(truth.points3d)  # (F, C, N, 2)
    vis = sc.visible
    assert vis.any()
    assert torch.allclose(sc.uv[vis], uv[vis], atol=1e-3)
    assert torch.isnan(sc.uv[~vis]).all()
    assert (depth[vis] > 0).all()


def test_silhouettes_hold_visible_points(syn):
    sc = syn.scene
    F, C, N = sc.visible.shape
    f, c, n = sc.visible.nonzero().unbind(1)
    px = torch.round(sc.uv[f, c, n]).long()
    # a surface point may sit on the outline: its pixel or a neighbour is object
    grown = torch.nn.functional.max_pool2d(sc.silhouettes.float().flatten(0, 1)[:, None], 3, 1, 1)
    grown = grown.reshape(sc.silhouettes.shape).bool()
    assert grown[f, c, px[:, 1], px[:, 0]].all()


def test_joint_centres_are_fixed_between_parent_and_child(syn):
    truth = syn.truth
    for j in truth.joints:
        c = torch.tensor(j["center"], dtype=torch.float32)[None]
        a = truth.motions[j["parent"]].apply(c.expand(syn.scene.frames, 1, 3))
        b = truth.motions[j["child"]].apply(c.expand(syn.scene.frames, 1, 3))
        assert (a - b).norm(dim=-1).max() < 1e-5


def test_motion_per_frame_is_trackable(syn):
    # the presets promise at most 20 degrees of rotation between consecutive frames
    R = syn.truth.motions.R
    step = rotation_angle(R[:, 1:] @ R[:, :-1].transpose(-1, -2))
    assert float(step.max()) < np.deg2rad(20)


def test_labels_match_meshes():
    syn = make_scene("arm", "small")
    grid = syn.grid()
    labels = syn.truth.labels(grid)
    assert set(labels.unique().tolist()) == {0, 1, 2}
    vol = (labels > 0).sum().item() * grid.voxel_size**3
    true_vol = sum(m.volume for m in syn.truth.meshes)
    assert abs(vol - true_vol) / true_vol < 0.15


def test_hidden_segments_and_overrides():
    syn = make_scene("arm_hand", "small", hidden_segments=("hand",), points_per_segment=3)
    assert (syn.truth.point_segment == 2).sum() == 0
    assert len(syn.scene.point_ids) == 6
    with pytest.raises(ConfigError, match="unknown segments"):
        make_scene("arm", "small", hidden_segments=("tail",))
    with pytest.raises(ConfigError, match="preset"):
        make_scene("octopus")


def test_seeded_and_deterministic():
    a = make_scene("chain", "small", seed=3, noise_px=0.5)
    b = make_scene("chain", "small", seed=3, noise_px=0.5)
    assert torch.equal(a.scene.silhouettes, b.scene.silhouettes)
    assert torch.allclose(a.scene.uv.nan_to_num(), b.scene.uv.nan_to_num())
