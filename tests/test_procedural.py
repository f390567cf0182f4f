"""The procedural scene family (``make_scene("random", seed=S)``) and the pipeline on it.

The generator's promises are checked over many seeds on the animation alone (cheap); the
rendered scenes on a few; the pipeline on six small seeds, with floors on the accuracy
measured against the generator's ground truth and against the naive baseline.
"""

import math

import numpy as np
import pytest
import torch
import trimesh

from torchseg import pipeline
from torchseg.config import load
from torchseg.evaluate import mask_iou, naive_labels, score_run, truth_partition
from torchseg.motion import motion_error
from torchseg.synthetic import make_scene
from torchseg.synthetic.__main__ import main as synthetic_main
from torchseg.synthetic.procedural import FAMILIES, MAX_STEP_DEG, random_preset

SEEDS = range(10)


@pytest.fixture(scope="module")
def presets():
    return {seed: random_preset(seed) for seed in SEEDS}


def test_families_and_sizes(presets):
    families = {p.extras["family"] for p in presets.values()}
    assert families == set(FAMILIES)
    for seed, p in presets.items():
        S = len(p.body.segments)
        assert 2 <= S <= 15, seed
        assert 8 <= p.joint_poses.shape[0] <= 16
        assert 6 <= len(p.cameras) <= 16
        counts = [seg.points for seg in p.body.segments]
        assert counts[0] in (3, 4) and all(0 <= c <= 4 for c in counts)
        assert 0 <= p.noise_px <= 1
        for seg in p.body.segments:
            assert seg.mesh.is_watertight, (seed, seg.name)
            if seg.joint == "hinge":
                assert abs(np.linalg.norm(seg.axis) - 1) < 1e-9
    # some segments have no points, some joints are balls, some scenes are distorted
    assert any(seg.points == 0 for p in presets.values() for seg in p.body.segments)
    assert any(seg.joint == "ball" for p in presets.values() for seg in p.body.segments)
    assert any(any(c.distortion[0] != 0 for c in p.cameras) for p in presets.values())


def test_same_seed_same_scene_any_frame_count(presets):
    again = random_preset(3, frames=5)
    p = presets[3]
    assert again.joint_poses.shape[0] == 5
    assert [s.name for s in again.body.segments] == [s.name for s in p.body.segments]
    assert np.allclose(again.body.segments[1].mesh.vertices, p.body.segments[1].mesh.vertices)


def test_motions_are_bounded_per_frame(presets):
    for seed, p in presets.items():
        world = p.body.world_poses(p.joint_poses)
        R = world[..., :3, :3]
        step = np.einsum("fsji,fsjk->fsik", R[:-1], R[1:])
        angle = np.rad2deg(np.arccos(np.clip((np.trace(step, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))
        assert angle.max() <= MAX_STEP_DEG + 1e-6, seed
        # every joint moves relative to its parent at some frame
        for s, seg in enumerate(p.body.segments[1:], start=1):
            rel = np.einsum("fji,fjk->fik", R[:, seg.parent], R[:, s])
            turn = np.arccos(np.clip((np.trace(rel @ np.swapaxes(rel[:1], -1, -2), axis1=-2, axis2=-1) - 1) / 2,
                                     -1, 1))
            assert np.rad2deg(turn).max() > 2.0, (seed, seg.name)


def test_no_interpenetration_and_bounds(presets):
    for seed in (2, 3, 6):  # a quadruped, a humanoid, a hand
        p = presets[seed]
        world = p.body.world_poses(p.joint_poses)
        lo, hi = np.asarray(p.bounds[0]), np.asarray(p.bounds[1])
        segs = p.body.segments
        for f in (0, world.shape[0] - 1):
            meshes = [seg.mesh.copy().apply_transform(world[f, s]) for s, seg in enumerate(segs)]
            for m in meshes:
                assert (m.vertices >= lo).all() and (m.vertices <= hi).all()
            for a in range(len(segs)):
                pts = trimesh.sample.sample_surface(meshes[a], 200, seed=a)[0]
                for b in range(len(segs)):
                    if a != b and segs[a].parent != b and segs[b].parent != a:
                        assert not meshes[b].contains(pts).any(), (seed, f, segs[a].name, segs[b].name)


@pytest.mark.parametrize("seed", [4, 7])
def test_rendered_scene_ground_truth(seed):
    syn = make_scene("random", "small", seed, frames=4)
    sc, truth = syn.scene, syn.truth
    assert syn.preset == f"random{seed}"
    # the truth motions carry the points, observations are their projections (plus click noise)
    m = truth.motions[truth.point_segment]  # (N, F)
    moved = m.apply(truth.points3d[0][:, None, None, :].expand(-1, sc.frames, 1, 3)).squeeze(-2)
    assert torch.allclose(moved.transpose(0, 1), truth.points3d, atol=1e-5)
    uv, _ = sc.cameras.project(truth.points3d)
    err = (sc.uv[sc.visible] - uv[sc.visible]).norm(dim=-1)
    assert float(err.median()) < 2.0
    # most points are seen by two cameras or more; every camera sees the object in every frame
    assert float((sc.visible.sum(1) >= 2).float().mean()) > 0.7
    assert bool(sc.silhouettes.flatten(2).any(-1).all())


def test_cli_writes_a_random_scene(tmp_path):
    out = tmp_path / "r"
    assert synthetic_main(["random", str(out), "--seed", "4", "--size", "small", "--frames", "3"]) == 0
    assert (out / "scene.json").exists() and (out / "ground_truth" / "segments.json").exists()
    from torchseg.scene import read_scene

    assert read_scene(out).frames == 3


# The pipeline on six small procedural scenes: floors measured at 2 cm voxels, 6 frames. They
# are well below what the presets reach (see the README's procedural figures): the family is
# harder than the presets, and these floors guard what works today against regressions.
FLOORS = {  # seed: (resolved mean IoU, point ARI, ahead of the naive baseline today)
    4: (0.43, 0.95, False),  # a robot arm of 7 links: behind the baseline (README, procedural scenes)
    9: (0.40, 0.75, True),
    10: (0.85, 0.95, True),
    14: (0.58, 0.95, True),
    20: (0.85, 0.95, True),
    # a 3-link robot whose base cluster also takes a point of the first link in 6 frames; two base points left open
    # join it after the last frame (0.31 -> 0.64), which counts against the ARI of that merged cluster (0.44 -> 0.33)
    24: (0.55, 0.30, False),
}


@pytest.mark.slow
@pytest.mark.parametrize("seed", sorted(FLOORS))
def test_pipeline_on_random_scene(seed):
    syn = make_scene("random", "small", seed, frames=6)
    result = pipeline.run(syn.scene, load(None, [f"hull.voxel_size={syn.voxel_size}"]))
    acc = score_run(result, syn.truth)
    iou_floor, ari_floor, ahead = FLOORS[seed]
    assert acc["mean_iou"] >= iou_floor
    assert acc["cluster_ari"] >= ari_floor
    part = truth_partition(syn.truth.labels(result.grid), result.hulls[0].cpu())
    # the naive nearest-point labelling of the same clusters
    naive = naive_labels(result)
    S = len(syn.truth.segment_names)
    naive_iou = sum(max((mask_iou(naive == k, part == s) for k in range(1, int(naive.max()) + 1)), default=0.0)
                    for s in range(1, S + 1)) / S
    if ahead:
        assert acc["mean_iou"] > naive_iou
    # a predicted cluster of 3+ points of one true segment moves as that segment does (clicks up to 1 px
    # on half-resolution cameras: a few degrees on a thin link)
    truth_of = syn.truth.point_segment
    motions = result.segmentation.motions.to("cpu", torch.float64)
    for i, members in enumerate(result.segmentation.segment_points):
        owners = set(truth_of[list(members)].tolist())
        if len(members) >= 3 and len(owners) == 1:
            s = owners.pop()
            rot, _ = motion_error(motions[i], syn.truth.motions[s].to(dtype=torch.float64))
            assert float(torch.rad2deg(rot[1:]).median()) < 5.0, (seed, syn.truth.segment_names[s])
    assert math.isfinite(float(result.segmentation.motions.t.abs().max()))
