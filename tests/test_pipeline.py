"""End to end against the generator's ground truth (CI-sized scenes; README has the full-size figures)."""

import dataclasses

import pytest
import torch

from torchseg import pipeline
from torchseg.config import Config, load
from torchseg.evaluate import flat_bound, matched_segments, score_run
from torchseg.synthetic import make_scene


def _run(preset, **kw):
    syn = make_scene(preset, "small", **kw)
    config = load(None, [f"hull.voxel_size={syn.voxel_size}"])
    result = pipeline.run(syn.scene, config)
    return syn, result, score_run(result, syn.truth)


@pytest.fixture(scope="module")
def arm():
    return _run("arm")


def test_arm_segments_and_motions(arm):
    syn, result, acc = arm
    assert len(result.segmentation.segment_ids) == 2
    assert acc["mean_iou"] >= 0.95
    assert acc["max_rotation_deg"] < 1.0 and acc["max_translation_mm"] < 5.0
    assert acc["cluster_ari"] == 1.0
    # the paper's labels after the tie-break of contested voxels: measured 2.3 % here, 2.7 % at 1 cm
    assert acc["ambiguous_fraction"] <= 0.03
    assert acc["mean_iou_labels"] >= 0.95  # measured 0.970


def test_the_flat_bound_gives_the_flat_voxels_their_truth_and_keeps_the_rest(arm):
    """The benchmark's bound on the flat settle: with no voxel flat it is the run's IoU; with every voxel flat and
    every mask open it is 1 (each true segment has its own match); as run it lies between."""
    syn, result, acc = arm
    share, bound = flat_bound(result, syn.truth)
    assert 0.0 <= share <= 1.0 and acc["mean_iou"] - 1e-9 <= bound <= 1.0
    seg = result.segmentation
    decided = dataclasses.replace(result, segmentation=dataclasses.replace(seg, confidence=seg.confidence * 0 + 1))
    share, bound = flat_bound(decided, syn.truth)
    assert share == 0.0 and abs(bound - acc["mean_iou"]) < 1e-9
    matched = matched_segments(result, syn.truth)
    assert None not in matched and len(set(matched)) == len(matched)
    flat = dataclasses.replace(seg, confidence=seg.confidence * 0, membership=seg.membership | True)
    share, bound = flat_bound(dataclasses.replace(result, segmentation=flat), syn.truth)
    assert share == 1.0 and abs(bound - 1.0) < 1e-9


def test_arm_ambiguous_region_shrinks(arm):
    _, result, _ = arm
    amb = [row["ambiguous_voxels"] for row in result.history]
    assert all(b <= a for a, b in zip(amb, amb[1:]))
    assert amb[4] < amb[0]  # after t5 versus after t1
    assert result.history[0]["frame"] == 1 and len(result.history) == result.scene.frames - 1


def test_arm_outputs_are_consistent(arm):
    _, result, _ = arm
    seg = result.segmentation
    hull = result.hulls[result.scene.reference_frame]
    assert torch.equal(seg.labels != -1, hull)
    assert torch.equal(seg.resolved != -1, hull)
    assert set(seg.resolved[hull].unique().tolist()) <= set(seg.segment_ids)
    assert float(seg.confidence.min()) >= 0 and float(seg.confidence.max()) <= 1
    claims = seg.membership.sum(0)
    assert torch.equal(seg.labels == -2, claims >= 2)
    assert seg.motions.batch_shape == (2, result.scene.frames)
    kin = result.kinematics
    assert len(kin.joints) == 1 and kin.joints[0].type == "hinge"
    true = torch.tensor(arm[0].truth.joints[0]["center"], dtype=torch.float64)
    assert (torch.tensor(kin.joints[0].center, dtype=torch.float64) - true).norm() < 0.01


# measured at 2 cm: arm_hand 0.944 (the hand, one point, 40 voxels, limits it), chain 0.948; the aim is
# 0.92. The hand's motion, refined against its own voxels once all frames are folded, then on hulls carved
# 3x finer: 4.2 degrees at worst (5.1 on the grid alone, 10.4 without that last pass); the other segments
# have 3+ points
@pytest.mark.parametrize("preset, minimum, max_deg", [("arm_hand", 0.93, 5.0), ("chain", 0.93, 0.5)])
def test_presets_reach_their_iou(preset, minimum, max_deg):
    syn, result, acc = _run(preset)
    assert acc["mean_iou"] >= minimum, acc
    assert acc["max_rotation_deg"] < max_deg and acc["max_translation_mm"] < 5.0, acc
    assert len(result.segmentation.segment_ids) == len(syn.truth.segment_names)


def test_hidden_hand_is_found_as_a_segment_without_points():
    syn, result, acc = _run("arm_hand", hidden_segments=("hand",))
    hand = next(r for r in acc["segments"] if r["name"] == "hand")
    assert hand["iou"] >= 0.8, acc
    assert hand["rotation_deg"] < 7.0 and hand["translation_mm"] < 8.0, acc  # measured 5.3 deg, 5.6 mm
    sid = hand["match"]
    index = result.segmentation.segment_ids.index(sid)
    assert result.segmentation.segment_points[index] == ()


def test_pipeline_refuses_what_is_not_a_scene():
    with pytest.raises(ValueError, match="Scene"):
        pipeline.run("arm", Config())


def test_humanoid_at_the_measured_level():
    # Eleven segments at 2 cm voxels and 0.5 px noise. The paper's consistency test leaves half
    # of the hull claimed by several segments (thick pelvis, torso and thighs); the resolution
    # (segments that rebuild every frame's hull) reaches a mean IoU of 0.850 here, 0.86 at 1 cm
    # (README). The one point the rigidity test leaves undecided (near the left shoulder) is placed
    # by the segments' motions: every point is on its true segment.
    syn, result, acc = _run("humanoid")
    assert len(result.segmentation.segment_ids) == 11
    assert acc["cluster_ari"] == 1.0
    assert sorted(p for pts in result.segmentation.segment_points for p in pts) == list(range(len(syn.scene.point_ids)))
    assert acc["mean_iou"] >= 0.84, acc
    assert min(r["iou"] for r in acc["segments"]) >= 0.7, acc
    limbs = [r["iou"] for r in acc["segments"] if r["name"].endswith(("upper_arm", "forearm"))]
    assert min(limbs) >= 0.8, acc
