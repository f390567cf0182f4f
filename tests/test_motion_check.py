"""The per-frame motion check: confidence, flags and replacements against the generator's ground truth."""

import dataclasses
import json
import math
import warnings
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation, Slerp

from torchseg import motion_check, pipeline, run, segmentation
from torchseg.config import load
from torchseg.errors import ConfigError, ShapeError, TorchsegWarning
from torchseg.evaluate import motion_errors, truth_partition
from torchseg.motion import RigidMotion, axis_angle_to_matrix, rotation_angle
from torchseg.motion_check import MotionCheckConfig, check_motions
from torchseg.outputs.run_folder import segments_json, summary, write_run
from torchseg.synthetic import generator, make_scene, presets

#: the frame the corruptions hit (mid-sequence) and the last frame (only one side to predict from)
MID, LAST = 5, 10


def _run(preset):
    syn = make_scene(preset, "small")
    config = load(None, [f"hull.voxel_size={syn.voxel_size}"])
    result = pipeline.run(syn.scene, config)
    part = truth_partition(syn.truth.labels(result.grid), result.hulls[result.scene.reference_frame].cpu())
    return syn, result, part


@pytest.fixture(scope="module")
def arm():
    return _run("arm")


def _check(result, seg):
    return check_motions(seg, result.hulls, result.grid, result.tracks, result.scene.reference_frame,
                         result.config.motion_check)


def _corrupt(seg, s, f, kind) -> RigidMotion:
    """segment s's motion in frame f made wrong by hand, about the segment's centroid."""
    m = seg.motions
    R, t = m.R.clone().double(), m.t.clone().double()
    c = seg.grid.index_to_world((seg.resolved == seg.segment_ids[s]).nonzero().double()).mean(0)
    moved_c = R[s, f] @ c + t[s, f]
    if kind == "translation 10 cm":
        t[s, f] += torch.tensor([0.0, 0.1, 0.0], dtype=torch.float64)
        return RigidMotion(R, t).to(dtype=m.dtype)
    if kind == "rotation 90 deg":
        turn = torch.tensor([0.0, 0.0, math.pi / 2], dtype=torch.float64)
    else:  # a flip about the limb's own long axis (x in the reference): the hull hardly tells it apart
        turn = R[s, f] @ torch.tensor([math.pi, 0.0, 0.0], dtype=torch.float64)
    R[s, f] = axis_angle_to_matrix(turn) @ R[s, f]
    t[s, f] = moved_c - R[s, f] @ c
    return RigidMotion(R, t).to(dtype=m.dtype)


def test_clean_run_has_no_flag_and_full_confidence(arm):
    syn, result, _ = arm
    seg = result.segmentation
    S, F = seg.motions.batch_shape
    assert seg.motion_confidence.shape == (S, F) and seg.flagged.shape == (S, F)
    assert not bool(seg.flagged.any()) and not bool(seg.replaced.any())
    # measured 0.99 at worst on the small arm (the forearm's last frame)
    assert float(seg.motion_confidence.min()) > 0.9 and float(seg.motion_confidence.max()) <= 1.0
    assert torch.equal(seg.motion_confidence[:, result.scene.reference_frame], torch.ones(S))
    assert not [w for w in result.warnings if "not supported by the evidence" in w]
    assert "motion_check" in result.timings


@pytest.mark.parametrize("kind", ["rotation 90 deg", "translation 10 cm", "flip about the limb's axis"])
@pytest.mark.parametrize("frame", [MID, LAST])
@pytest.mark.parametrize("s", [0, 1])
def test_a_corrupted_motion_is_flagged_and_replaced_near_the_truth(arm, s, frame, kind):
    syn, result, part = arm
    bad = dataclasses.replace(result.segmentation, motions=_corrupt(result.segmentation, s, frame, kind))
    rot, trans = motion_errors(dataclasses.replace(result, segmentation=bad), syn.truth, part)
    assert float(rot.max()) > 80 or float(trans.max()) > 80  # the corruption is real (degrees, mm)
    with pytest.warns(TorchsegWarning, match=rf"segment {bad.segment_ids[s]}: .* {frame} \(0\.\d\d, replaced\)"):
        checked, evidence = _check(result, bad)
    expected = torch.zeros_like(checked.flagged)
    expected[s, frame] = True
    assert torch.equal(checked.flagged, expected) and torch.equal(checked.replaced, expected)
    assert float(evidence.confidence[s, frame]) < result.config.motion_check.threshold
    # the replaced motion's score is re-measured (the share of own voxels it keeps inside); the others are kept
    assert torch.equal(checked.scores[~expected], bad.scores[~expected])
    assert 0.5 < float(checked.scores[s, frame]) <= 1.0
    rot, trans = motion_errors(dataclasses.replace(result, segmentation=checked), syn.truth, part)
    # measured: 0.09 deg and 1 mm at worst (the arm moves smoothly; the last frame is extrapolated)
    assert float(rot.max()) < 2.0 and float(trans.max()) < 10.0
    assert float(checked.motion_confidence[s, frame]) > 0.9  # of the motion it now holds


def _spiked(F=7):
    """The arm with the elbow 70 degrees out of its smooth bend in frame 4 and back in frame 5."""
    spec = presets.arm(F)
    poses = spec.joint_poses.copy()
    poses[4, 1] = presets._hinge((0, 0, 1), np.deg2rad(95 * 4 / (F - 1) + 70))
    return dataclasses.replace(spec, joint_poses=poses)


def test_a_true_fast_motion_that_the_evidence_supports_is_not_flagged(monkeypatch):
    monkeypatch.setitem(generator.PRESETS, "spiked", _spiked)
    monkeypatch.setattr(generator, "SCENES", (*generator.SCENES, "spiked"))
    syn, result, part = _run("spiked")
    seg = result.segmentation
    rot, _ = motion_errors(result, syn.truth, part)
    assert float(rot.max()) < 1.0  # the pipeline followed the spike
    assert not bool(seg.flagged.any()), seg.motion_confidence
    assert float(seg.motion_confidence.min()) > 0.8  # measured 0.95
    # the neighbouring frames alone would have flagged it: the hull and the points carried it
    _, evidence = _check(result, seg)
    config = result.config.motion_check
    z_flag = config.spread * math.sqrt(2 * math.log(1 / config.threshold))
    assert float(evidence.time_z[1, 4]) > z_flag  # measured 4.1 against 3.5


def test_the_line_through_two_frames_is_slerp_and_lerp_of_the_centroid():
    rng = np.random.default_rng(3)
    S, F = 2, 6
    rotations = Rotation.from_rotvec(rng.normal(size=(S * F, 3)))
    R = torch.from_numpy(rotations.as_matrix()).reshape(S, F, 3, 3)
    t = torch.from_numpy(rng.normal(size=(S, F, 3)))
    motions = RigidMotion(R, t)
    centre = torch.from_numpy(rng.normal(size=(S, 3)))
    a = torch.tensor([[0] * F, [1] * F])
    b = torch.tensor([[4] * F, [3] * F])
    w = torch.tensor([0.25, 0.5, 0.75, 1.5, -0.5, 0.0], dtype=torch.float64).expand(S, F)
    line = motion_check._line(motions, centre, a, b, w)
    for s in range(S):
        ends = Rotation.from_matrix(np.stack([R[s, a[s, 0]].numpy(), R[s, b[s, 0]].numpy()]))
        for f in range(F):
            wf = float(w[s, f])
            if 0 <= wf <= 1:  # scipy's Slerp interpolates only
                expected = Slerp([0.0, 1.0], ends)([wf]).as_matrix()[0]
                np.testing.assert_allclose(line.R[s, f].numpy(), expected, atol=1e-9)
            ca = (R[s, a[s, 0]] @ centre[s] + t[s, a[s, 0]]).numpy()
            cb = (R[s, b[s, 0]] @ centre[s] + t[s, b[s, 0]]).numpy()
            moved = (line.R[s, f] @ centre[s] + line.t[s, f]).numpy()
            np.testing.assert_allclose(moved, ca + wf * (cb - ca), atol=1e-9)
    # past the ends the rotation goes on at the same rate: w = 1.5 is half a step beyond b
    step = Rotation.from_matrix(R[0, 4].numpy() @ R[0, 0].numpy().T).as_rotvec()
    beyond = Rotation.from_rotvec(0.5 * step).as_matrix() @ R[0, 4].numpy()
    np.testing.assert_allclose(line.R[0, 3].numpy(), beyond, atol=1e-9)


def test_the_run_folder_carries_confidence_and_flags(arm, tmp_path):
    syn, result, _ = arm
    bad = dataclasses.replace(result.segmentation, motions=_corrupt(result.segmentation, 1, MID, "rotation 90 deg"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        checked, _ = _check(result, bad)
    flagged = dataclasses.replace(result, segmentation=checked, warnings=tuple(str(w.message) for w in caught))
    data = segments_json(flagged)
    entry = data["segments"][1]["motion"][MID]
    assert entry["flagged"] is True and entry["replaced"] is True and 0.9 < entry["confidence"] <= 1
    others = [m for seg in data["segments"] for m in seg["motion"] if m is not entry]
    assert not any(m["flagged"] for m in others) and min(m["confidence"] for m in others) > 0.9
    assert {"frame", "R", "t", "score"} <= set(entry)  # FORMAT.md's fields kept
    assert any(f"segment {checked.segment_ids[1]}:" in w for w in data["warnings"])
    numbers = summary(flagged)
    assert numbers["flagged motions"] == 1 and numbers["replaced motions"] == 1
    off = {f"output.{k}=false" for k in ("meshes", "render", "animation", "overlays", "exports")}
    config = load(None, [f"hull.voxel_size={syn.voxel_size}", *sorted(off)])
    out = write_run(dataclasses.replace(flagged, config=config), tmp_path / "run")
    page = (out / "report.html").read_text()
    assert "Motion confidence" in page and "Confidence of each motion" in page and "replaced" in page
    assert json.loads((out / "segments.json").read_text())["segments"][1]["motion"][MID]["flagged"] is True


def test_the_pipeline_replaces_a_wrong_motion_before_the_joints_and_says_so(monkeypatch, capsys):
    syn = make_scene("arm", "small")
    relabel = segmentation.relabel

    def wrong_elbow(seg):  # the segmentation hands on the forearm's frame-5 motion turned 90 degrees
        seg = relabel(seg)
        s = int(seg.motions.rotation_angle()[:, -1].argmax())  # the forearm turns the most
        return dataclasses.replace(seg, motions=_corrupt(seg, s, MID, "rotation 90 deg"))

    monkeypatch.setattr(segmentation, "relabel", wrong_elbow)
    with pytest.warns(TorchsegWarning, match=rf": {MID} \(0\.\d\d, replaced\)"):  # raised again after the run
        result = pipeline.run(syn.scene, load(None, [f"hull.voxel_size={syn.voxel_size}"]))
    seg = result.segmentation
    assert int(seg.flagged.sum()) == 1 and int(seg.replaced.sum()) == 1
    assert [w for w in result.warnings if f"{MID} (0." in w and "replaced" in w]
    part = truth_partition(syn.truth.labels(result.grid), result.hulls[0].cpu())
    rot, _ = motion_errors(result, syn.truth, part)
    assert float(rot.max()) < 2.0
    # the joints are fitted to the motions the check left: still the elbow's hinge
    assert [j.type for j in result.kinematics.joints] == ["hinge"]
    run._print_summary(summary(result), result, None, result.scene.name, 1.0)
    assert "motion check: 1 motions flagged, 1 replaced (segment" in capsys.readouterr().out


def test_without_the_check_nothing_is_written(arm):
    _, result, _ = arm
    seg = dataclasses.replace(result.segmentation, motion_confidence=None, flagged=None, replaced=None)
    data = segments_json(dataclasses.replace(result, segmentation=seg))
    assert "confidence" not in data["segments"][0]["motion"][0]
    assert summary(dataclasses.replace(result, segmentation=seg))["flagged motions"] == "not checked"


@pytest.mark.parametrize("frames", [1, 2])
def test_one_or_two_frames_have_nothing_to_flag(arm, frames):
    _, result, _ = arm
    seg = result.segmentation
    short = dataclasses.replace(seg, motions=seg.motions[:, :frames], scores=seg.scores[:, :frames])
    tracks = SimpleNamespace(points=result.tracks.points[:frames])  # the check reads the points only
    checked, evidence = check_motions(short, [result.hulls[k] for k in range(frames)], result.grid, tracks, 0)
    assert checked.motion_confidence.shape == (len(seg.segment_ids), frames)
    assert not bool(checked.flagged.any()) and bool(torch.isfinite(evidence.time_z).all())
    assert float(checked.motion_confidence.min()) > 0.9


def test_config_is_checked():
    with pytest.raises(ConfigError, match="motion_check.threshold"):
        MotionCheckConfig(threshold=1.5)
    with pytest.raises(ConfigError, match="motion_check.spread"):
        load(None, ["motion_check.spread=0"])
    with pytest.raises(ConfigError, match="motion_check.max_voxels"):
        MotionCheckConfig(max_voxels=0)
    with pytest.raises(ConfigError, match="motion_check.undetermined_deg"):
        MotionCheckConfig(undetermined_deg=-1)
    assert load(None, ["motion_check.enabled=false"]).motion_check.enabled is False


def test_bad_inputs_are_refused(arm):
    _, result, _ = arm
    with pytest.raises(ShapeError, match="hulls"):
        check_motions(result.segmentation, [result.hulls[k] for k in range(3)], result.grid, result.tracks, 0)
    with pytest.raises(ShapeError, match="reference_frame"):
        check_motions(result.segmentation, result.hulls, result.grid, result.tracks, 11)


def test_turned_motions_keep_the_pivot_and_turn_by_the_angle():
    g = torch.Generator().manual_seed(3)
    S, F, A = 2, 3, 4
    motions = RigidMotion(axis_angle_to_matrix(torch.randn(S, F, 3, generator=g, dtype=torch.float64)),
                          torch.randn(S, F, 3, generator=g, dtype=torch.float64))
    pivot = torch.randn(S, F, 3, generator=g, dtype=torch.float64)
    axes = torch.nn.functional.normalize(torch.randn(S, F, A, 3, generator=g, dtype=torch.float64), dim=-1)
    turned = motion_check._turned(motions, pivot, axes, math.radians(5))
    assert turned.batch_shape == (S, F, 2 * A)
    for s in range(S):  # the slow obvious way: scipy's rotation about each axis through the pivot, then the motion
        for f in range(F):
            for k in range(2 * A):
                axis = (axes[s, f, k] if k < A else -axes[s, f, k - A]).numpy()
                turn = Rotation.from_rotvec(axis * math.radians(5)).as_matrix()
                R = motions.R[s, f].numpy() @ turn
                p = pivot[s, f].numpy()
                t = motions.R[s, f].numpy() @ (p - turn @ p) + motions.t[s, f].numpy()
                np.testing.assert_allclose(turned.R[s, f, k].numpy(), R, atol=1e-12)
                np.testing.assert_allclose(turned.t[s, f, k].numpy(), t, atol=1e-12)
    moved = turned.apply(pivot[:, :, None, None, :])[..., 0, :]  # (S, F, K, 3)
    kept = motions.apply(pivot[:, :, None, :])[..., 0, :][:, :, None].expand_as(moved)
    np.testing.assert_allclose(moved.numpy(), kept.numpy(), atol=1e-12)


def test_points_pin_a_motion_that_the_hull_alone_does_not(arm):
    """The arm's segments hold 4 points each: every motion is determined. Without its points a segment has only
    the hull, whose 2 cm voxels a 5 degree turn of a 20 cm limb hardly moves, and which a turn of a capsule
    about its own axis does not change at all: most of its frames are undetermined. The test off marks
    nothing."""
    _, result, _ = arm
    seg = result.segmentation
    F = seg.motions.batch_shape[1]
    assert seg.undetermined.shape == seg.flagged.shape and not bool(seg.undetermined.any())
    for s in range(len(seg.segment_ids)):
        points = list(seg.segment_points)
        points[s] = ()
        bare = dataclasses.replace(seg, segment_points=tuple(points))
        checked, _ = _check(result, bare)
        assert int(checked.undetermined[s].sum()) >= 0.8 * (F - 1), s
        assert not bool(checked.undetermined[:, result.scene.reference_frame].any())
        off = dataclasses.replace(result.config.motion_check, undetermined_deg=0.0)
        checked, _ = check_motions(bare, result.hulls, result.grid, result.tracks, result.scene.reference_frame, off)
        assert not bool(checked.undetermined.any())


def test_an_undetermined_motion_is_said_and_written(arm, tmp_path):
    syn, result, _ = arm
    seg = result.segmentation
    points = list(seg.segment_points)
    points[1] = ()
    bare = dataclasses.replace(seg, segment_points=tuple(points))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        checked, _ = _check(result, bare)
    said = [str(w.message) for w in caught if "does not tell the motion" in str(w.message)]
    assert len(said) == 1 and f"segment {seg.segment_ids[1]}:" in said[0]
    done = dataclasses.replace(result, segmentation=checked)
    data = segments_json(done)
    flags = [m["undetermined"] for m in data["segments"][1]["motion"]]
    assert sum(flags) == int(checked.undetermined[1].sum()) and not any(m["undetermined"]
                                                                          for m in data["segments"][0]["motion"])
    assert summary(done)["undetermined motions"] == int(checked.undetermined.sum())
    off = {f"output.{k}=false" for k in ("meshes", "render", "animation", "overlays", "exports")}
    config = load(None, [f"hull.voxel_size={syn.voxel_size}", *sorted(off)])
    page = (write_run(dataclasses.replace(done, config=config), tmp_path / "run") / "report.html").read_text()
    assert "undetermined frames" in page and f"{int(checked.undetermined[1].sum())}: " in page


class _PointContext:
    """A stand-in for the check's evidence where only points speak: one segment, a box of own voxels (principal
    axes x, y, z) that sees every turn the same (its share out of the hull a fixed 0.1 with a little noise over
    the frames; with ``hull_sees`` it grows with any turn), and points ``ref_pts`` (P, 3) seen in every frame,
    still in every frame; a candidate's point distance is the median of how far it moves them, plus a click
    noise that varies over the frames."""

    def __init__(self, ref_pts, F=6, hull_sees=False):
        self.hull_sees = hull_sees
        g = torch.linspace(-1, 1, 5, dtype=torch.float64)
        box = torch.cartesian_prod(g * 0.10, g * 0.05, g * 0.02)  # (125, 3)
        self.own, self.own_mask = box[None], torch.ones(1, box.shape[0], dtype=torch.bool)
        self.centre = box.mean(0)[None]
        self.ref_pts = ref_pts[None]
        self.pts_mask = torch.ones(1, F, ref_pts.shape[0], dtype=torch.bool)
        self.reference_frame = 0
        self.noise = 1e-4 * torch.tensor([(-1.0) ** f * (1 + f % 3) for f in range(F)], dtype=torch.float64)

    def evaluate(self, cand):
        S, F, K = cand.batch_shape
        moved = cand.apply(self.ref_pts[:, None, None])  # (S, F, K, P, 3)
        dist = (moved - self.ref_pts[:, None, None]).norm(dim=-1).median(-1).values
        noise = self.noise[None, :, None]
        share = 0.1 + noise.expand(S, F, K).clone()
        if self.hull_sees:  # 5 degrees of any turn: 5 % more of the own voxels out of the hull
            share = share + 0.01 * rotation_angle(cand.R) / math.radians(1)
        return share, dist + noise.abs()


def test_points_along_a_line_leave_the_turn_about_it_undetermined():
    """Three or four points on a line pin every turn but the one about that line, however many there are: the
    test turns about the line that best fits the points seen, not only about the line through two. Points off
    the line pin it (every frame determined), and so do the same points when the hull sees the turn."""
    d = torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64) / math.sqrt(2)  # not a principal axis of the box
    F = 6
    still = RigidMotion(torch.eye(3, dtype=torch.float64).expand(1, F, 3, 3), torch.zeros(1, F, 3, dtype=torch.float64))
    for n in (3, 4):
        on_line = torch.linspace(-0.05, 0.05, n, dtype=torch.float64)[:, None] * d
        undetermined, about_line = motion_check._undetermined(_PointContext(on_line, F), still, math.radians(5))
        assert bool(undetermined[0, 1:].all()) and torch.equal(about_line, undetermined), n
        off_line = on_line.clone()
        off_line[0, 2] += 0.03  # 3 cm off the line: a 5 degree turn about it moves that point 2.6 mm
        undetermined, about_line = motion_check._undetermined(_PointContext(off_line, F), still, math.radians(5))
        assert not bool(undetermined.any()) and not bool(about_line.any()), n
        undetermined, _ = motion_check._undetermined(_PointContext(on_line, F, hull_sees=True), still, math.radians(5))
        assert not bool(undetermined.any()), n


class _FlatContext:
    """A stand-in for the check's evidence: segments (S) of own voxels along z, none seeing a point but those in
    ``seen``; ``evaluate`` says the share out of the hull is ``cost(turned)`` for candidates (flat: 0 for all)."""

    def __init__(self, S, F, seen=(), cost=None):
        ring = torch.tensor([[0, 0], [0.01, 0], [-0.01, 0], [0, 0.01], [0, -0.01]], dtype=torch.float64)
        z = torch.linspace(-0.1, 0.1, 10, dtype=torch.float64)
        rod = torch.cat([ring[None].expand(10, 5, 2), z[:, None, None].expand(10, 5, 1)], -1).reshape(50, 3)
        self.own = rod.expand(S, 50, 3).clone()  # a rod along z: its long principal axis is z exactly
        self.own_mask = torch.ones(S, 50, dtype=torch.bool)
        self.centre = self.own.mean(1)
        self.pts_mask = torch.zeros(S, F, 1, dtype=torch.bool)
        for s in seen:
            self.pts_mask[s] = True
        self.reference_frame = 0
        self.cost = cost

    def evaluate(self, cand):
        S, F, K = cand.batch_shape
        share = torch.zeros(S, F, K, dtype=torch.float64)
        if self.cost is not None:
            share = share + self.cost(cand)
        return share, torch.full((S, F, K), math.nan, dtype=torch.float64)


def _hinged(F, spin_deg):
    """(2, F) motions: segment 0 turns about x; segment 1 (a rod along z) hangs from it on a hinge across the rod
    (about y, which no turn about the rod's own axis z can give), and its motion carries a spin of ``spin_deg``
    per frame about the rod's axis through the rod's centroid (what a volume-only search may end on)."""
    base_angle = torch.linspace(0, 0.6, F, dtype=torch.float64)
    hinge_angle = torch.linspace(0, -0.8, F, dtype=torch.float64)
    R0 = axis_angle_to_matrix(torch.stack([base_angle, 0 * base_angle, 0 * base_angle], -1))
    R1_true = R0 @ axis_angle_to_matrix(torch.stack([0 * hinge_angle, hinge_angle, 0 * hinge_angle], -1))
    spin = torch.deg2rad(torch.arange(F, dtype=torch.float64) * spin_deg)
    R1 = R1_true @ axis_angle_to_matrix(torch.stack([0 * spin, 0 * spin, spin], -1))
    t = torch.zeros(F, 3, dtype=torch.float64)
    return RigidMotion(torch.stack([R0, R1]), torch.stack([t, t])), R1_true


def test_the_spin_of_a_pointless_undetermined_rod_is_taken_from_its_hinge_neighbour():
    """A spin about the rod's own axis that the volume cannot see is undone exactly: the hinge across the rod leaves it
    least turned against its neighbour at the true spin; the closed form matches a dense search over the angle."""
    F = 6
    motions, R1_true = _hinged(F, spin_deg=9.0)
    ctx = _FlatContext(2, F, seen=(0,))
    undetermined = torch.zeros(2, F, dtype=torch.bool)
    undetermined[1, 1:] = True
    contact = torch.tensor([[0, 40], [40, 0]])
    out, completed, partner = motion_check._complete_spins(ctx, motions, undetermined, contact)
    assert torch.equal(completed, undetermined) and bool((partner[1, 1:] == 0).all()) and bool((partner[0] == -1).all())
    err = torch.rad2deg(motion_check.rotation_angle(out.R[1].transpose(-1, -2) @ R1_true))
    assert float(err.max()) < 1e-6
    assert torch.equal(out.R[0], motions.R[0])
    # the closed form against a dense search of trace(R_n^T R Rot(a, phi)) over phi
    a = torch.linalg.eigh((ctx.own[1] - ctx.centre[1]).T @ (ctx.own[1] - ctx.centre[1])).eigenvectors[:, 2]
    phis = torch.linspace(-math.pi, math.pi, 7201, dtype=torch.float64)
    turns = axis_angle_to_matrix(phis[:, None] * a)
    for f in range(1, F):
        score = (motions.R[0, f].T @ motions.R[1, f] @ turns).diagonal(dim1=-2, dim2=-1).sum(-1)
        dense = motions.R[1, f] @ turns[score.argmax()]
        gap = torch.rad2deg(motion_check.rotation_angle(dense.T @ out.R[1, f]))
        assert float(gap) < 0.1  # the dense grid's step is 0.05 degrees
    # the centroid stays where the motion took it: the turn is about the rod's own axis through its centroid
    c = ctx.centre[1]
    torch.testing.assert_close(out.R[1] @ c + out.t[1], motions.R[1] @ c + motions.t[1], atol=1e-12, rtol=0)


def test_spin_completion_keeps_points_refuses_a_visible_turn_and_runs_in_rounds():
    """A segment that sees a point is left alone; a turn the volume would see (its share out of the hull grows past
    one robust standard deviation) is refused; a rod touching only another undetermined rod follows it in a second
    round; with no determined neighbour nothing changes."""
    F = 5
    motions, _ = _hinged(F, spin_deg=9.0)
    three = RigidMotion(torch.cat([motions.R, motions.R[1:]]), torch.cat([motions.t, motions.t[1:]]))
    undetermined = torch.zeros(3, F, dtype=torch.bool)
    undetermined[1:, 1:] = True
    chain = torch.tensor([[0, 30, 0], [30, 0, 30], [0, 30, 0]])  # 0 - 1 - 2
    out, completed, partner = motion_check._complete_spins(_FlatContext(3, F, seen=(0,)), three, undetermined, chain)
    assert torch.equal(completed, undetermined)
    assert bool((partner[1, 1:] == 0).all()) and bool((partner[2, 1:] == 1).all())
    # segment 2 sees a point: its undetermined motion is the points' business, not the spin completion's
    out, completed, _ = motion_check._complete_spins(_FlatContext(3, F, seen=(0, 2)), three, undetermined, chain)
    assert not bool(completed[2].any()) and torch.equal(out.R[2], three.R[2])
    # a turn that moves voxels out of the hull (a cost that grows with any change from the given motion) is refused
    def visible(cand):
        return (cand.R - three.R[:, :, None]).flatten(-2).norm(dim=-1)

    out, completed, _ = motion_check._complete_spins(_FlatContext(3, F, seen=(0,), cost=visible), three,
                                                     undetermined, chain)
    assert not bool(completed.any()) and torch.equal(out.R, three.R)
    # nothing determined to follow
    out, completed, _ = motion_check._complete_spins(_FlatContext(3, F), three, torch.ones(3, F, dtype=torch.bool),
                                                     chain)
    assert not bool(completed.any())


def test_a_pointless_link_of_a_procedural_chain_takes_its_spin_from_its_neighbours():
    """Procedural chain seed 30 at 1 cm: its third link has no point, and the 6-D volume search leaves its turn
    about its own axis anywhere (8-62 degrees off in 14 frames, 11 of them over 20, all marked undetermined). With
    the spin taken from its neighbours every frame is within 12 degrees (7-10 measured: the ball joint's twist),
    one warning names the segment, and no other segment's motion changes."""
    syn = make_scene("random", "full", seed=30)
    config = load(None, [f"hull.voxel_size={syn.voxel_size}", "motion_check.complete_spin=false"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = pipeline.run(syn.scene, config)
    before, _ = motion_errors(result, syn.truth)
    link = syn.truth.segment_names.index("link2")
    assert int((before[link] > 20).sum()) >= 8
    on = dataclasses.replace(result.config.motion_check, complete_spin=True)
    with pytest.warns(TorchsegWarning, match="turn about its long axis of .* undetermined frame"):
        seg, _ = check_motions(result.segmentation, result.hulls, result.grid, result.tracks,
                               result.scene.reference_frame, on)
    after, _ = motion_errors(dataclasses.replace(result, segmentation=seg), syn.truth)
    assert float(after[link].max()) < 12
    others = [s for s in range(len(syn.truth.segment_names)) if s != link]
    torch.testing.assert_close(after[others], before[others], atol=1e-6, rtol=0)
