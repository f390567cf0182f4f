import json
import math
import warnings
from itertools import product

import numpy as np
import pytest
import torch

from torchseg.errors import ConfigError, ShapeError
from torchseg.grid import VoxelGrid
from torchseg.kinematics import (
    JOINT_TYPES,
    KinematicsConfig,
    fit_joints,
    fit_kinematics,
    segment_adjacency,
)
from torchseg.motion import RigidMotion, axis_angle_to_matrix
from torchseg.synthetic import make_scene

# helpers ---------------------------------------------------------------------------------


def rot(axis, angle):
    """(*, 3, 3) float64 rotations about ``axis`` by ``angle`` (*,) radians."""
    axis = torch.as_tensor(axis, dtype=torch.float64)
    angle = torch.as_tensor(angle, dtype=torch.float64)
    return axis_angle_to_matrix(angle[..., None] * axis / axis.norm())


def about(R, centre):
    """Rigid motion (*,) that turns by R (*, 3, 3) about the point ``centre`` (3,)."""
    c = torch.as_tensor(centre, dtype=torch.float64)
    return RigidMotion(R, c - (R @ c[:, None]).squeeze(-1))


def perturb(motions, centres, deg, mm, seed):
    """Motions (S, F) followed by a small random motion about each segment's moved centroid (S, 3).

    Rotation noise about the segment (not the world origin) is how a per-segment motion
    estimate errs: Kabsch's error is centred on the segment's points.
    """
    g = torch.Generator().manual_seed(seed)
    m = motions.to(dtype=torch.float64)
    S, F = m.batch_shape
    dR = axis_angle_to_matrix(torch.randn(S, F, 3, generator=g, dtype=torch.float64) * math.radians(deg))
    dt = torch.randn(S, F, 3, generator=g, dtype=torch.float64) * mm / 1000
    c = m.apply(centres.double()[:, None, None, :].expand(S, F, 1, 3)).squeeze(-2)  # (S, F, 3)
    return RigidMotion(dR @ m.R, (dR @ (m.t - c)[..., None]).squeeze(-1) + c + dt)


def truth_parents(syn):
    return {s + 1: (p + 1 if p >= 0 else None) for s, p in enumerate(syn.truth.parents)}


def line_distance(point, centre, axis):
    d = np.asarray(point) - np.asarray(centre)
    a = np.asarray(axis)
    return float(np.linalg.norm(d - (d @ a) * a))


class Presets(dict):
    """Preset scenes (size "small"), made on first use: scene, grid, true labels, segment centroids (S, 3)."""

    def __missing__(self, name):
        syn = make_scene(name, "small")
        grid = syn.grid()
        centres = torch.stack([torch.tensor(m.centroid) for m in syn.truth.meshes])
        self[name] = (syn, grid, syn.truth.labels(grid), centres)
        return self[name]


@pytest.fixture(scope="module")
def presets():
    return Presets()


def boxes(device="cpu"):
    """Three 4x4x4-voxel boxes in a row along x (ids 1, 2, 3) in a 1 cm grid, and their joint planes."""
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.01, (12, 6, 6))
    lab = torch.zeros(grid.shape, dtype=torch.long, device=device)
    lab[0] = -1
    lab[:4, 1:5, 1:5] = 1
    lab[4:8, 1:5, 1:5] = 2
    lab[8:12, 1:5, 1:5] = 3
    return grid, lab, (0.035, 0.025, 0.025), (0.075, 0.025, 0.025)


def chain_motions(c12, c23, F=9, kinds=("hinge", "ball")):
    """Motions (3, F) of a root drifting freely, a child at c12 and a grandchild at c23."""
    s = torch.linspace(0, 1, F, dtype=torch.float64)
    base = RigidMotion(rot((0.3, -0.2, 1.0), 0.4 * s), torch.stack([0.1 * s, -0.05 * s, 0.02 * s], -1))
    joint = {
        "hinge": lambda c, ax: about(rot(ax, 1.2 * s), c),
        "ball": lambda c, ax: about(rot((1.0, 0, 0), 0.6 * s) @ rot((0, 1.0, 0), 0.5 * torch.sin(3 * s)), c),
        "rigid": lambda c, ax: RigidMotion.identity(F, dtype=torch.float64),
        "still": lambda c, ax: about(rot(ax, math.radians(3) * s), c),
    }
    m2 = base.compose(joint[kinds[0]](c12, (0, 0.6, 0.8)))
    m3 = m2.compose(joint[kinds[1]](c23, (0, 0, 1.0)))
    return RigidMotion.stack([base, m2, m3])


# adjacency -------------------------------------------------------------------------------


def slow_adjacency(lab, grid, S, connectivity):
    """Loop over every voxel and neighbour: contact counts and summed midpoints."""
    limit = {6: 1, 18: 2, 26: 3}[connectivity]
    offsets = [o for o in product((-1, 0, 1), repeat=3) if 0 < sum(map(abs, o)) <= limit]
    count = np.zeros((S, S))
    total = np.zeros((S, S, 3))
    X, Y, Z = lab.shape
    for i, j, k in product(range(X), range(Y), range(Z)):
        a = lab[i, j, k]
        for o in offsets:
            n = (i + o[0], j + o[1], k + o[2])
            if not all(0 <= n[d] < lab.shape[d] for d in range(3)):
                continue
            b = lab[n]
            if a >= 1 and b >= 1 and a != b:
                count[a - 1, b - 1] += 1  # and count[b - 1, a - 1] from the other end
                total[a - 1, b - 1] += (np.array([i, j, k]) + np.array(n)) / 2
    centre = np.asarray(grid.origin) + grid.voxel_size * total / np.maximum(count, 1)[..., None]
    return count, centre


@pytest.mark.parametrize("connectivity", [6, 18, 26])
def test_adjacency_matches_voxel_loop(connectivity, device):
    g = torch.Generator().manual_seed(connectivity)
    grid = VoxelGrid((0.1, -0.2, 0.3), 0.02, (7, 6, 5))
    lab = torch.randint(-1, 4, grid.shape, generator=g)
    before = lab.clone()
    adj = segment_adjacency(lab.to(device), grid, [1, 2, 3], connectivity)
    count, centre = slow_adjacency(lab.numpy(), grid, 3, connectivity)
    assert torch.equal(lab, before)
    assert adj.contact.device.type == device.type
    assert np.array_equal(adj.contact.cpu().numpy(), count)
    assert (adj.contact.diagonal() == 0).all()
    touch = count > 0
    assert np.allclose(adj.centre.cpu().numpy()[touch], centre[touch], atol=1e-12)
    assert torch.isnan(adj.centre[~torch.from_numpy(touch)]).all()


def test_adjacency_of_boxes():
    grid, lab, c12, c23 = boxes()
    adj = segment_adjacency(lab, grid, [1, 2, 3])
    assert adj.contact.tolist() == [[0, 16, 0], [16, 0, 16], [0, 16, 0]]
    assert np.allclose(adj.centre[0, 1].numpy(), c12) and np.allclose(adj.centre[1, 2].numpy(), c23)
    # ids need not be 1..S: relabel 1, 2, 3 as 7, 3, 5
    relabelled = torch.tensor([-1, 0, 7, 3, 5])[lab + 1]
    adj2 = segment_adjacency(relabelled, grid, [7, 3, 5])
    assert torch.equal(adj2.contact, adj.contact)
    # a corner contact counts for 26-connectivity only
    lab2 = torch.zeros(3, 3, 3, dtype=torch.long)
    lab2[0, 0, 0], lab2[1, 1, 1] = 1, 2
    tiny = VoxelGrid((0, 0, 0), 1.0, (3, 3, 3))
    assert segment_adjacency(lab2, tiny, [1, 2], 6).contact.sum() == 0
    assert segment_adjacency(lab2, tiny, [1, 2], 18).contact.sum() == 0
    assert segment_adjacency(lab2, tiny, [1, 2], 26).contact.tolist() == [[0, 1], [1, 0]]


def test_adjacency_single_voxel_grid():
    grid = VoxelGrid((0, 0, 0), 1.0, (1, 1, 1))
    adj = segment_adjacency(torch.ones(1, 1, 1, dtype=torch.long), grid, [1])
    assert adj.contact.tolist() == [[0]]


# joint fitting ---------------------------------------------------------------------------


def random_pairs(P, F, seed, kind):
    """Pairs (P, F) of motions joined at random pivots: b = a then a joint motion about the pivot."""
    g = torch.Generator().manual_seed(seed)
    pivot = torch.randn(P, 3, generator=g, dtype=torch.float64) * 0.5
    axis = torch.nn.functional.normalize(torch.randn(P, 3, generator=g, dtype=torch.float64), dim=-1)
    a = RigidMotion(axis_angle_to_matrix(torch.randn(P, F, 3, generator=g, dtype=torch.float64) * 0.5),
                    torch.randn(P, F, 3, generator=g, dtype=torch.float64) * 0.3)
    angles = torch.linspace(0, 1.0, F, dtype=torch.float64).expand(P, F)
    if kind == "hinge":
        rel = axis_angle_to_matrix(angles[..., None] * axis[:, None])
    else:
        other = torch.nn.functional.normalize(torch.linalg.cross(axis, torch.randn(P, 3, generator=g,
                                                                                    dtype=torch.float64)), dim=-1)
        rel = axis_angle_to_matrix(angles[..., None] * axis[:, None] + 0.4 * torch.sin(4 * angles)[..., None]
                                   * other[:, None])
    c = pivot[:, None, :, None]
    rel_motion = RigidMotion(rel, (c - rel @ c).squeeze(-1))
    anchor = pivot + torch.randn(P, 3, generator=g, dtype=torch.float64) * 0.05
    return a, a.compose(rel_motion), anchor, pivot, axis


def test_fit_joints_ball_matches_lstsq(device):
    a, b, anchor, pivot, _ = random_pairs(5, 7, 0, "ball")
    fit = fit_joints(a.to(device), b.to(device), anchor.to(device))
    assert fit.center.device.type == device.type
    assert [JOINT_TYPES[k] for k in fit.kind.tolist()] == ["ball"] * 5
    for p in range(5):  # the reference: numpy lstsq of the stacked system
        A = (a.R[p] - b.R[p]).reshape(-1, 3).numpy()
        rhs = (b.t[p] - a.t[p]).reshape(-1).numpy()
        ref = np.linalg.lstsq(A, rhs, rcond=None)[0]
        assert np.allclose(fit.center[p].cpu().numpy(), ref, atol=1e-9)
    assert torch.allclose(fit.center.cpu(), pivot, atol=1e-9)
    assert (fit.residual_mm < 1e-6).all()


def test_fit_joints_hinge_takes_the_axis_point_nearest_the_anchor(device):
    a, b, anchor, pivot, axis = random_pairs(6, 5, 1, "hinge")
    fit = fit_joints(a.to(device), b.to(device), anchor.to(device))
    assert [JOINT_TYPES[k] for k in fit.kind.tolist()] == ["hinge"] * 6
    assert (fit.off_axis_deg < 1e-5).all()
    assert torch.allclose(fit.rotation_deg.cpu(), torch.full((6,), math.degrees(1.0), dtype=torch.float64))
    cos = (fit.axis.cpu() * axis).sum(-1).abs()
    assert torch.allclose(cos, torch.ones(6, dtype=torch.float64), atol=1e-12)
    expected = pivot + ((anchor - pivot) * axis).sum(-1, keepdim=True) * axis
    assert torch.allclose(fit.center.cpu(), expected, atol=1e-9)
    big = fit.axis.abs().argmax(-1, keepdim=True)
    assert (torch.gather(fit.axis, -1, big) > 0).all()


def test_fit_joints_is_invariant_to_a_change_of_world_frame():
    a, b, anchor, _, _ = random_pairs(4, 6, 2, "ball")
    G = RigidMotion(rot((0.2, 0.9, -0.4), 1.1), torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64))
    Gi = G.inverse()
    moved = fit_joints(G.compose(a).compose(Gi), G.compose(b).compose(Gi), G.apply(anchor[:, None]).squeeze(1))
    fit = fit_joints(a, b, anchor)
    assert torch.allclose(moved.center, G.apply(fit.center[:, None]).squeeze(1), atol=1e-9)
    assert torch.allclose(moved.residual_mm, fit.residual_mm, atol=1e-6)
    assert torch.equal(moved.kind, fit.kind)


def test_fit_joints_types_from_the_amount_of_motion():
    F = 6
    s = torch.linspace(0, 1, F, dtype=torch.float64)
    still = RigidMotion.identity(4, F, dtype=torch.float64)
    c = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
    b = RigidMotion.stack([
        about(rot((0, 0, 1.0), math.radians(3) * s), c),  # turns 3 degrees: cannot be located
        about(rot((0, 0, 1.0), math.radians(1) * s), c),  # 1 degree about the anchor: rigid
        RigidMotion(torch.eye(3, dtype=torch.float64).expand(F, 3, 3), 0.05 * s[:, None] * torch.ones(3)),  # slides
        # 40 degrees about z, tilted back and forth about x: no common axis
        about(rot((0, 0, 1.0), math.radians(40) * s) @ rot((1.0, 0, 0), math.radians(10) * torch.sin(3 * s)), c),
    ])
    fit = fit_joints(still, b, c.expand(4, 3), voxel_size=0.01)
    assert [JOINT_TYPES[k] for k in fit.kind.tolist()] == ["undetermined", "rigid", "undetermined", "ball"]
    assert torch.allclose(fit.center[:3], c.expand(3, 3))  # not located: the anchor
    assert fit.drift[2] == pytest.approx(0.05 * math.sqrt(3))
    assert fit.rotation_deg[0] == pytest.approx(3.0)
    relaxed = fit_joints(still, b, c.expand(4, 3), KinematicsConfig(hinge_tolerance_deg=15.0))
    assert JOINT_TYPES[int(relaxed.kind[3])] == "hinge"


def test_fit_joints_ball_turning_about_nearly_one_axis_takes_that_coordinate_from_the_anchor():
    """60 degrees about z, tilted 4 degrees about x (over the hinge tolerance: a ball), each frame
    off by a random degree about a point 6 cm out, as a segment tracked by one point is: the
    motions barely place the centre along z (eigenvalue ratio ~0.004), so the anchor gives z."""
    F = 8
    s = torch.linspace(0, 1, F, dtype=torch.float64)
    c = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
    g = torch.Generator().manual_seed(2)
    b = about(rot((0, 0, 1.0), math.radians(60) * s) @ rot((1.0, 0, 0), math.radians(4) * torch.sin(3 * s)), c)
    tracked = b.apply(torch.tensor([[0.16, 0.2, 0.3]], dtype=torch.float64).expand(F, 1, 3))[:, 0]
    error = axis_angle_to_matrix(torch.randn(F, 3, generator=g, dtype=torch.float64) * math.radians(1.0))
    b = RigidMotion(error, tracked - (error @ tracked[..., None]).squeeze(-1)).compose(b)
    pair = (RigidMotion.identity(1, F, dtype=torch.float64), RigidMotion(b.R[None], b.t[None]))
    anchor = (c + torch.tensor([0.004, -0.003, 0.005], dtype=torch.float64))[None]
    fit = fit_joints(*pair, anchor)
    full = fit_joints(*pair, anchor, KinematicsConfig(ball_min_spread=0.0))
    assert JOINT_TYPES[int(fit.kind[0])] == JOINT_TYPES[int(full.kind[0])] == "ball"
    assert abs(float(fit.center[0, 2] - anchor[0, 2])) < 0.001  # z: the anchor's
    assert float((fit.center[0, :2] - c[:2]).norm()) < 0.002  # x, y: the motions'
    assert abs(float(full.center[0, 2] - anchor[0, 2])) > 0.002  # the full solve moves z by the noise
    # a well spread ball keeps the full solve (``test_fit_joints_ball_matches_lstsq``); so does a zero share
    a, b2, anchor2, pivot, _ = random_pairs(3, 7, 0, "ball")
    assert torch.allclose(fit_joints(a, b2, anchor2).center, pivot, atol=1e-9)


# kinematic tree on hand-made and synthetic scenes --------------------------------------------


def test_boxes_tree_and_json(device):
    grid, lab, c12, c23 = boxes(device)
    motions = chain_motions(torch.tensor(c12), torch.tensor(c23))
    before = lab.clone()
    kin = fit_kinematics(lab, grid, motions.to(device), [1, 2, 3], ["base", "mid link", "tip"])
    assert torch.equal(lab, before)
    assert kin.root == 1 and kin.parents == {1: None, 2: 1, 3: 2}
    assert [j.type for j in kin.joints] == ["hinge", "ball"]
    assert np.allclose(kin.joints[1].center, c23, atol=1e-9)
    assert line_distance(kin.joints[0].center, c12, kin.joints[0].axis) < 1e-9
    assert np.allclose(np.abs(kin.joints[0].axis), (0, 0.6, 0.8), atol=1e-9)
    assert kin.joints[0].contact_voxels == 16
    assert kin.voxels.tolist() == [16 * 4, 16 * 4, 16 * 4]
    assert kin.identifiers() == ("base", "mid_link", "tip")
    doc = json.loads(json.dumps(kin.to_json()))
    assert doc["root"] == 1
    assert [set(j) for j in doc["joints"]] == [{"parent", "child", "type", "center", "axis", "residual_mm"}] * 2
    assert doc["joints"][1]["axis"] is None and len(doc["joints"][0]["axis"]) == 3
    children = sorted(j["child"] for j in doc["joints"])
    assert children == [2, 3]


def test_boxes_rigid_and_undetermined_joints():
    grid, lab, c12, c23 = boxes()
    motions = chain_motions(torch.tensor(c12), torch.tensor(c23), kinds=("rigid", "still"))
    kin = fit_kinematics(lab, grid, motions, [1, 2, 3])
    assert [(j.parent, j.child, j.type) for j in kin.joints] == [(1, 2, "rigid"), (2, 3, "undetermined")]
    assert np.allclose(kin.joints[0].center, c12) and np.allclose(kin.joints[1].center, c23)
    assert all(j.axis is None for j in kin.joints)


def test_segment_that_touches_nothing_is_attached_by_joint_fit():
    grid, lab, c12, c23 = boxes()
    lab[7, 1:5, 1:5] = 0  # a one-voxel gap between 2 and 3
    motions = chain_motions(torch.tensor(c12), torch.tensor(c23), kinds=("hinge", "ball"))
    kin = fit_kinematics(lab, grid, motions, [1, 2, 3])
    assert kin.parents == {1: None, 2: 1, 3: 2}
    j = kin.joints[1]
    assert j.contact_voxels == 0 and j.type == "ball"
    assert np.allclose(j.center, c23, atol=1e-9)


def test_root_is_largest_segment_or_configured():
    grid, lab, c12, c23 = boxes()
    lab[8:12, 0:6, 0:6] = 3  # the tip becomes the largest
    motions = chain_motions(torch.tensor(c12), torch.tensor(c23))
    assert fit_kinematics(lab, grid, motions, [1, 2, 3]).parents == {1: 2, 2: 3, 3: None}
    kin = fit_kinematics(lab, grid, motions, [1, 2, 3], config=KinematicsConfig(root=2))
    assert kin.parents == {1: 2, 2: None, 3: 2}


def test_tiny_inputs():
    grid, lab, c12, c23 = boxes()
    motions = chain_motions(torch.tensor(c12), torch.tensor(c23))
    one = fit_kinematics((lab == 1).long(), grid, motions[:1], [1])
    assert one.root == 1 and one.joints == () and one.to_json() == {"root": 1, "joints": []}
    single_frame = fit_kinematics(lab, grid, motions[:, :1], [1, 2, 3])
    assert {j.type for j in single_frame.joints} == {"rigid"}
    lab[lab == 3] = 0  # segment 3 lost all its voxels: attached anyway, with a warning
    with pytest.warns(UserWarning, match=r"\[3\]"):
        lost = fit_kinematics(lab, grid, motions, [1, 2, 3])
    assert set(lost.parents) == {1, 2, 3} and lost.parents[3] is not None
    assert torch.isnan(lost.centroids[2]).all() and lost.voxels[2] == 0


@pytest.mark.parametrize("name", ["arm", "arm_hand", "chain"])
@pytest.mark.parametrize("noisy", [False, True], ids=["oracle", "noisy"])
def test_presets_joints_and_tree(presets, name, noisy):
    syn, grid, labels, centres = presets[name]
    motions = perturb(syn.truth.motions, centres, 0.3, 2.0, seed=1) if noisy else syn.truth.motions
    S = len(syn.truth.segment_names)
    kin = fit_kinematics(labels, grid, motions, list(range(1, S + 1)), syn.truth.segment_names)
    assert kin.parents == truth_parents(syn)
    truth = {(j["parent"] + 1, j["child"] + 1): j for j in syn.truth.joints}
    for j in kin.joints:
        t = truth[(j.parent, j.child)]
        assert j.type == t["type"]
        err = np.linalg.norm(np.asarray(j.center) - np.asarray(t["center"]))
        assert err < (0.01 if noisy else 1e-4)
        assert math.degrees(math.acos(min(1.0, abs(np.dot(j.axis, t["axis"]))))) < (2.0 if noisy else 0.01)
        assert j.residual_mm < (10.0 if noisy else 0.01)


@pytest.mark.parametrize("noisy", [False, True], ids=["oracle", "noisy"])
def test_humanoid_tree_and_types(presets, noisy):
    syn, grid, labels, centres = presets["humanoid"]
    motions = perturb(syn.truth.motions, centres, 0.3, 2.0, seed=1) if noisy else syn.truth.motions
    ids = list(range(1, len(syn.truth.segment_names) + 1))
    kin = fit_kinematics(labels, grid, motions, ids, syn.truth.segment_names)
    counts = [int((labels == i).sum()) for i in ids]
    assert kin.root == ids[counts.index(max(counts))]  # the largest segment
    edges = {frozenset((j.parent, j.child)) for j in kin.joints}
    assert edges == {frozenset((j["parent"] + 1, j["child"] + 1)) for j in syn.truth.joints}
    rooted = fit_kinematics(labels, grid, motions, ids, config=KinematicsConfig(root=1))
    assert rooted.parents == truth_parents(syn)
    names = syn.truth.segment_names
    for j in rooted.joints:
        t = next(t for t in syn.truth.joints if t["child"] + 1 == j.child)
        single_axis = _turns_about_one_axis(syn.truth.motions, j.parent - 1, j.child - 1)  # a ball seen as a hinge
        assert j.type == ("hinge" if single_axis else t["type"]), names[j.child - 1]
        if j.type == "hinge":  # located up to the axis line
            assert line_distance(t["center"], j.center, j.axis) < (0.012 if noisy else 1e-4)
        elif not noisy:
            assert np.linalg.norm(np.asarray(j.center) - t["center"]) < 1e-4


def _turns_about_one_axis(motions, parent, child, tol_deg=1.0):
    """Whether the child's motion relative to the parent turns about one axis in every frame (ground truth)."""
    rel = motions[parent].inverse().compose(motions[child])  # (F,) child in the parent's frame
    R = rel.R.double()
    skew = torch.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], -1)
    turned = skew.norm(dim=-1) > 1e-6
    axes = skew[turned] / skew[turned].norm(dim=-1, keepdim=True)
    if len(axes) < 2:
        return True
    return bool((axes @ axes[0]).abs().min() >= math.cos(math.radians(tol_deg)))


# bad input ------------------------------------------------------------------------------


def test_bad_inputs():
    grid, lab, c12, c23 = boxes()
    motions = chain_motions(torch.tensor(c12), torch.tensor(c23))
    ids = [1, 2, 3]
    with pytest.raises(ShapeError, match=r"expected shape \(12, 6, 6\), got \(12, 6\)"):
        fit_kinematics(lab[..., 0], grid, motions, ids)
    with pytest.raises(ShapeError, match="integer label"):
        fit_kinematics(lab.float(), grid, motions, ids)
    with pytest.raises(ShapeError, match=r"got labels \[3\]"):
        fit_kinematics(lab, grid, motions[:2], [1, 2])
    with pytest.raises(ShapeError, match="distinct"):
        fit_kinematics(lab, grid, motions, [1, 2, 2])
    with pytest.raises(ShapeError, match="ints >= 1"):
        fit_kinematics(lab, grid, motions, [])
    with pytest.raises(ShapeError, match="ints >= 1"):
        fit_kinematics(lab, grid, motions, [0, 1, 2])
    with pytest.raises(ShapeError, match="ints >= 1"):
        fit_kinematics(lab, grid, motions, ["a", "b", "c"])
    with pytest.raises(ShapeError, match=r"motions.t: expected shape \(3, \?, 3\)"):
        fit_kinematics(lab, grid, motions[:2], [1, 2, 3])
    bad = RigidMotion(motions.R.clone(), motions.t.clone())
    bad.t[1, 2, 0] = float("nan")
    with pytest.raises(ShapeError, match="finite"):
        fit_kinematics(lab, grid, bad, ids)
    with pytest.raises(ShapeError, match="names: expected 3"):
        fit_kinematics(lab, grid, motions, ids, ["a", "b"])
    with pytest.raises(ConfigError, match="kinematics.root"):
        fit_kinematics(lab, grid, motions, ids, config=KinematicsConfig(root=9))
    with pytest.raises(ConfigError, match="connectivity"):
        segment_adjacency(lab, grid, ids, 8)
    with pytest.raises(ShapeError, match="anchor"):
        fit_joints(motions[:2], motions[1:], torch.zeros(3, 3))
    with pytest.raises(ShapeError, match="batch shape"):
        fit_joints(motions[:2], motions[1:, :4], torch.zeros(2, 3))
    with pytest.raises(ShapeError, match="anchor: expected finite"):
        fit_joints(motions[:2], motions[1:], torch.full((2, 3), float("nan")))
    with pytest.raises(ShapeError, match="at least one frame"):
        fit_joints(motions[:2, :0], motions[1:, :0], torch.zeros(2, 3))


@pytest.mark.parametrize("field, value", [
    ("connectivity", 8), ("min_rotation_deg", -1.0), ("hinge_tolerance_deg", float("nan")),
    ("rigid_rotation_deg", 10.0), ("rigid_translation_voxels", "1"), ("contact_weight_mm", -0.5),
    ("root", 1.5), ("chunk_bytes", 10), ("ball_min_spread", -0.1),
])
def test_bad_config(field, value):
    with pytest.raises(ConfigError, match=f"kinematics.{field}"):
        KinematicsConfig(**{field: value})


def test_no_warning_on_clean_input():
    grid, lab, c12, c23 = boxes()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fit_kinematics(lab, grid, chain_motions(torch.tensor(c12), torch.tensor(c23)), [1, 2, 3])
