import contextlib
import csv
import io
import logging
import math
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import pygltflib
import pytest
import torch
import trimesh
import yourdfpy

from torchseg.errors import ConfigError, ShapeError
from torchseg.exports import (
    ExportConfig,
    joint_values,
    physics,
    to_bvh,
    to_glb,
    to_urdf,
    voxel_inertials,
    write_exports,
)
from torchseg.grid import VoxelGrid
from torchseg.kinematics import fit_kinematics
from torchseg.motion import RigidMotion, axis_angle_to_matrix
from torchseg.synthetic import make_scene

# fixtures and helpers -----------------------------------------------------------------------


def perturb(motions, centres, deg, mm, seed):
    """Motions (S, F) followed by a small random motion about each segment's moved centroid (S, 3)."""
    g = torch.Generator().manual_seed(seed)
    m = motions.to(dtype=torch.float64)
    S, F = m.batch_shape
    dR = axis_angle_to_matrix(torch.randn(S, F, 3, generator=g, dtype=torch.float64) * math.radians(deg))
    dt = torch.randn(S, F, 3, generator=g, dtype=torch.float64) * mm / 1000
    c = m.apply(centres.double()[:, None, None, :].expand(S, F, 1, 3)).squeeze(-2)
    return RigidMotion(dR @ m.R, (dR @ (m.t - c)[..., None]).squeeze(-1) + c + dt)


class Models(dict):
    """(syn, kinematics, motions) per preset, made on first use; "arm_hand_noisy" has perturbed motions.

    ``labels[key]`` keeps the true labels (X, Y, Z) on ``syn.grid()`` the kinematics were fitted on.
    """

    labels: dict

    def __missing__(self, key):
        name = key.removesuffix("_noisy")
        syn = make_scene(name, "small")
        grid = syn.grid()
        motions = syn.truth.motions.to(dtype=torch.float64)
        if key != name:
            centres = torch.stack([torch.tensor(m.centroid) for m in syn.truth.meshes])
            motions = perturb(motions, centres, 0.3, 2.0, seed=3)
        ids = list(range(1, len(syn.truth.segment_names) + 1))
        labels = syn.truth.labels(grid)
        kin = fit_kinematics(labels, grid, motions, ids, syn.truth.segment_names)
        self.labels = {**getattr(self, "labels", {}), key: labels}
        self[key] = (syn, kin, motions)
        return self[key]


@pytest.fixture(scope="module")
def models():
    return Models()


def box_model(kinds):
    """Two 4x4x4-voxel boxes side by side (1 cm voxels) and motions that join them by ``kinds``."""
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.01, (8, 4, 4))
    lab = torch.ones(grid.shape, dtype=torch.long)
    lab[4:] = 2
    F = 5
    s = torch.linspace(0, 1, F, dtype=torch.float64)
    c = torch.tensor([0.035, 0.015, 0.015], dtype=torch.float64)
    angle = {"rigid": 0.0, "still": math.radians(3)}[kinds]
    R = axis_angle_to_matrix(angle * s[:, None] * torch.tensor([0, 0, 1.0], dtype=torch.float64))
    child = RigidMotion(R, c - (R @ c[:, None]).squeeze(-1))
    motions = RigidMotion.stack([RigidMotion.identity(F, dtype=torch.float64), child])
    return fit_kinematics(lab, grid, motions, [1, 2]), motions


def matrices(motions):
    return motions.to(dtype=torch.float64).matrix().numpy()  # (S, F, 4, 4)


def point_error(M_est, M_true, points):
    """Largest distance (m) between points (V, 3) moved by two stacks of transforms (F, 4, 4)."""
    p = np.c_[points, np.ones(len(points))]
    return float(np.linalg.norm(np.einsum("fij,vj->fvi", M_est - M_true, p)[..., :3], axis=-1).max())


# BVH: an independent reader ------------------------------------------------------------------

_AXES = {"X": (1.0, 0, 0), "Y": (0, 1.0, 0), "Z": (0, 0, 1.0)}


def parse_bvh(text):
    """Joints [{name, parent, offset, channels, end}] in file order, frame time, values (F, channels)."""
    tok = text.split()
    joints = []

    def joint(i, parent):
        assert tok[i] in ("ROOT", "JOINT") and tok[i + 2] == "{"
        me = {"name": tok[i + 1], "parent": parent, "offset": None, "channels": [], "end": None}
        joints.append(me)
        index = len(joints) - 1
        i += 3
        while tok[i] != "}":
            if tok[i] == "OFFSET":
                me["offset"] = np.array(tok[i + 1:i + 4], dtype=float)
                i += 4
            elif tok[i] == "CHANNELS":
                n = int(tok[i + 1])
                me["channels"] = tok[i + 2:i + 2 + n]
                i += 2 + n
            elif tok[i] == "JOINT":
                i = joint(i, index)
            elif tok[i] == "End":
                assert tok[i + 1:i + 4] == ["Site", "{", "OFFSET"] and tok[i + 7] == "}"
                me["end"] = np.array(tok[i + 4:i + 7], dtype=float)
                i += 8
            else:
                raise AssertionError(f"unexpected token {tok[i]!r}")
        return i + 1

    assert tok[0] == "HIERARCHY"
    i = joint(1, None)
    assert tok[i:i + 2] == ["MOTION", "Frames:"] and tok[i + 3:i + 5] == ["Frame", "Time:"]
    frames, frame_time = int(tok[i + 2]), float(tok[i + 5])
    values = np.array(tok[i + 6:], dtype=float).reshape(frames, -1)
    assert values.shape[1] == sum(len(j["channels"]) for j in joints)
    return joints, frame_time, values


def bvh_world(joints, values):
    """Global joint transforms (J, F, 4, 4) and rest positions (J, 3) by the usual BVH reading.

    Rotation channels multiply in the order listed; position channels give the joint's
    position in its parent's frame (the root's: in the world) in place of its OFFSET.
    """
    F = values.shape[0]
    out = np.zeros((len(joints), F, 4, 4))
    rest = np.zeros((len(joints), 3))
    column = 0
    for n, j in enumerate(joints):
        local = np.tile(np.eye(4), (F, 1, 1))
        local[:, :3, 3] = j["offset"]
        for ch in j["channels"]:
            v = values[:, column]
            column += 1
            if ch.endswith("position"):
                local[:, "XYZ".index(ch[0]), 3] = v
            else:
                R = np.tile(np.eye(4), (F, 1, 1))
                R[:, :3, :3] = axis_angle_to_matrix(torch.from_numpy(np.radians(v)[:, None] * _AXES[ch[0]])).numpy()
                local = local @ R
        parent = j["parent"]
        out[n] = local if parent is None else out[parent] @ local
        rest[n] = j["offset"] + (0 if parent is None else rest[parent])
    return out, rest


def bvh_segment_motions(text, kin, scale=1.0):
    """Segment motions (S, F, 4, 4) replayed from a BVH file: G_s(f) @ rest_s^-1, in kin.ids order."""
    joints, _, values = parse_bvh(text)
    world, rest = bvh_world(joints, values)
    world[..., :3, 3] /= scale
    index = {j["name"]: n for n, j in enumerate(joints)}
    out = []
    for name in kin.identifiers():
        n = index[name]
        inv = np.eye(4)
        inv[:3, 3] = -rest[n] / scale
        out.append(world[n] @ inv)
    return np.stack(out)


@pytest.mark.parametrize("preset", ["arm_hand", "humanoid"])
def test_bvh_reproduces_segment_motions(models, preset):
    syn, kin, motions = models[preset]
    text = to_bvh(kin, motions, frame_time=0.04)
    joints, frame_time, values = parse_bvh(text)
    assert frame_time == pytest.approx(0.04) and values.shape[0] == motions.batch_shape[1]
    assert [j["name"] for j in joints][0] == kin.identifiers()[kin.index(kin.root)]
    assert sorted(j["name"] for j in joints) == sorted(kin.identifiers())
    assert len(joints[0]["channels"]) == 6 and all(len(j["channels"]) == 3 for j in joints[1:])
    names = kin.identifiers()
    parent_of = {names[kin.index(c)]: (None if p is None else names[kin.index(p)]) for c, p in kin.parents.items()}
    assert {j["name"]: (None if j["parent"] is None else joints[j["parent"]]["name"]) for j in joints} == parent_of
    leaves = {j["name"] for j in joints if j["end"] is not None}
    assert leaves == {names[kin.index(i)] for i in kin.ids if not kin.children(i)}
    replay = bvh_segment_motions(text, kin)
    T = matrices(motions)
    for s, mesh in enumerate(syn.truth.meshes):
        assert point_error(replay[s], T[s], mesh.vertices) < 1e-3, syn.truth.segment_names[s]


def test_bvh_translations_all_is_exact_where_joints_have_residuals(models):
    syn, kin, motions = models["arm_hand_noisy"]
    T = matrices(motions)
    rotations_only = bvh_segment_motions(to_bvh(kin, motions), kin)
    exact = bvh_segment_motions(to_bvh(kin, motions, translations="all", scale=100.0), kin, scale=100.0)
    errs = [point_error(rotations_only[s], T[s], m.vertices) for s, m in enumerate(syn.truth.meshes)]
    assert errs[0] < 1e-5  # the root carries its own position
    # a child's pivot follows its parent: off by the joint's residual, accumulated down the chain
    assert 1e-3 < max(errs[1:]) < 3 * sum(j.residual_mm for j in kin.joints) / 1000
    for s, m in enumerate(syn.truth.meshes):
        assert point_error(exact[s], T[s], m.vertices) < 2e-5


def test_bvh_euler_angles_at_gimbal_lock_and_unwrapped():
    kin, _ = box_model("rigid")
    F = 7
    z = torch.linspace(0, 3 * math.pi, F, dtype=torch.float64)  # more than a half turn between samples: unwrap
    Rz = axis_angle_to_matrix(z[:, None] * torch.tensor([0, 0, 1.0], dtype=torch.float64))
    Rx = axis_angle_to_matrix(torch.tensor([math.pi / 2, 0, 0], dtype=torch.float64)).expand(F, 3, 3)
    Ry = axis_angle_to_matrix(torch.tensor([0, 0.4, 0], dtype=torch.float64)).expand(F, 3, 3)
    R = torch.stack([Rz @ Rx @ Ry, Ry @ Rz])  # the root locked at x = 90 degrees
    motions = RigidMotion(R, torch.zeros(2, F, 3, dtype=torch.float64))
    text = to_bvh(kin, motions)
    replay = bvh_segment_motions(text, kin)
    assert np.allclose(replay[..., :3, :3], R.numpy(), atol=1e-6)
    _, _, values = parse_bvh(text)
    assert np.abs(np.diff(values[:, 3])).max() < 180  # root Z rotation never jumps by a turn


# URDF ---------------------------------------------------------------------------------------


def write_meshes(syn, folder):
    (folder / "segments").mkdir(exist_ok=True)
    for s, mesh in enumerate(syn.truth.meshes):
        mesh.export(folder / "segments" / f"{s + 1}.ply")


@pytest.mark.parametrize("preset", ["arm_hand", "humanoid"])
def test_urdf_loads_and_replays_the_motions(models, preset, tmp_path):
    syn, kin, motions = models[preset]
    write_meshes(syn, tmp_path)
    (tmp_path / "model.urdf").write_text(to_urdf(kin, motions))
    robot = yourdfpy.URDF.load(str(tmp_path / "model.urdf"))
    names = kin.identifiers()
    balls = [j for j in kin.joints if j.type == "ball"]
    dummies = {f"{names[kin.index(j.child)]}_ball_{a}" for j in balls for a in "zx"}
    assert set(robot.link_map) == set(names) | dummies
    assert robot.base_link == names[kin.index(kin.root)]
    assert len(robot.scene.geometry) == len(kin.ids)  # every mesh found through its relative path
    values = joint_values(kin, motions)
    pivots = kin.pivots().numpy()  # link frames: at the joint centres, the root's at the world origin
    pivots[kin.index(kin.root)] = 0
    for j in kin.joints:
        jname = f"{names[kin.index(j.child)]}_joint"
        if j.type == "hinge":
            urdf_joint = robot.joint_map[jname]
            assert urdf_joint.type == "revolute"
            assert np.allclose(urdf_joint.axis, j.axis)
            assert urdf_joint.limit.lower == pytest.approx(values[jname].min(), abs=1e-6)
            assert urdf_joint.limit.upper == pytest.approx(values[jname].max(), abs=1e-6)
            assert np.allclose(urdf_joint.origin[:3, 3], np.asarray(j.center) - pivots[kin.index(j.parent)], atol=1e-6)
        else:
            assert j.type == "ball"
            assert [robot.joint_map[f"{jname}_{a}"].type for a in "zxy"] == ["continuous"] * 3
    assert set(robot.actuated_joint_names) == set(values)

    T = matrices(motions)
    root = kin.index(kin.root)
    for f in range(motions.batch_shape[1]):
        robot.update_cfg({name: float(v[f]) for name, v in values.items()})
        for s in range(len(kin.ids)):
            got = robot.get_transform(names[s], robot.base_link)
            place = np.eye(4)
            place[:3, 3] = pivots[s]
            want = np.linalg.inv(T[root, f]) @ T[s, f] @ place
            assert np.allclose(got[:3, :3], want[:3, :3], atol=1e-6)
            assert np.linalg.norm(got[:3, 3] - want[:3, 3]) < 1e-3
    robot.update_cfg({name: 0.0 for name in values})
    union = trimesh.util.concatenate(list(syn.truth.meshes))
    assert np.allclose(robot.scene.to_geometry().bounds, union.bounds, atol=1e-6)


@pytest.mark.parametrize("kinds, urdf_type", [("rigid", "fixed"), ("still", "fixed")])
def test_urdf_fixed_stand_ins(kinds, urdf_type, tmp_path):
    kin, motions = box_model(kinds)
    expected = {"rigid": "rigid", "still": "undetermined"}[kinds]
    assert kin.joints[0].type == expected
    text = to_urdf(kin, motions, mesh_paths=["a.ply", "b.ply"], name="boxes")
    assert ("undetermined" in text) == (kinds == "still")
    (tmp_path / "boxes.urdf").write_text(text)
    robot = yourdfpy.URDF.load(str(tmp_path / "boxes.urdf"), load_meshes=False)
    assert robot.robot.name == "boxes"
    assert [j.type for j in robot.joint_map.values()] == [urdf_type]
    assert robot.actuated_joint_names == [] and joint_values(kin, motions) == {}
    assert [link.visuals[0].geometry.mesh.filename for link in robot.robot.links] == ["a.ply", "b.ply"]


def test_urdf_without_motions_uses_continuous_hinges(models):
    _, kin, _ = models["arm_hand"]
    text = to_urdf(kin)
    assert text.count('type="continuous"') == 2 and "revolute" not in text and "<limit" not in text
    assert 'filename="segments/1.ply"' in text and 'filename="segments/3.ply"' in text


# glTF ---------------------------------------------------------------------------------------


def read_accessor(gltf, index):
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}[acc.type]
    dtype = {pygltflib.FLOAT: np.float32, pygltflib.UNSIGNED_INT: np.uint32}[acc.componentType]
    start = view.byteOffset + (acc.byteOffset or 0)
    data = np.frombuffer(gltf.binary_blob(), dtype=dtype, count=acc.count * width, offset=start)
    return data.reshape(acc.count, width) if width > 1 else data


def trs(translation, quaternion):
    """4x4 from glTF translation (3,) and quaternion (x, y, z, w)."""
    x, y, z, w = quaternion
    M = np.eye(4)
    M[:3, :3] = trimesh.transformations.quaternion_matrix([w, x, y, z])[:3, :3]
    M[:3, 3] = translation
    return M


@pytest.mark.parametrize("preset", ["arm_hand_noisy", "humanoid"])
def test_glb_nodes_and_animation(models, preset, tmp_path):
    syn, kin, motions = models[preset]
    S, F = motions.batch_shape
    path = tmp_path / "model.glb"
    path.write_bytes(to_glb(kin, motions, syn.truth.meshes, frame_time=0.1))

    scene = trimesh.load(path)
    assert len(scene.geometry) == S
    assert set(kin.identifiers()) <= set(scene.graph.nodes)
    y_up = trimesh.transformations.rotation_matrix(-math.pi / 2, [1, 0, 0])
    union = trimesh.util.concatenate(list(syn.truth.meshes)).apply_transform(y_up)
    assert np.allclose(scene.to_geometry().bounds, union.bounds, atol=1e-5)

    gltf = pygltflib.GLTF2().load(str(path))
    segment_nodes = [n for n in gltf.nodes if n.mesh is not None]
    assert len(segment_nodes) == S and len(gltf.nodes) == S + 1
    (anim,) = gltf.animations
    assert len(anim.channels) == 2 * S
    times = read_accessor(gltf, anim.samplers[0].input)
    assert np.allclose(times, 0.1 * np.arange(F))
    assert gltf.accessors[anim.samplers[0].input].max == pytest.approx([0.1 * (F - 1)])
    keys = {}
    for ch in anim.channels:
        sampler = anim.samplers[ch.sampler]
        assert sampler.interpolation == "LINEAR" and read_accessor(gltf, sampler.input).shape == (F,)
        keys[(ch.target.node, ch.target.path)] = read_accessor(gltf, sampler.output)
    parent = {c: n for n, node in enumerate(gltf.nodes) for c in node.children}
    model = trs(np.zeros(3), gltf.nodes[0].rotation)
    T = matrices(motions)
    names = kin.identifiers()
    for n, node in enumerate(gltf.nodes[1:], start=1):
        s = names.index(node.name)
        for f in range(F):
            world = np.eye(4)
            m = n
            while m != 0:
                world = trs(keys[(m, "translation")][f], keys[(m, "rotation")][f]) @ world
                m = parent[m]
            assert np.allclose(model @ world, y_up @ T[s, f], atol=2e-5)
        rotations = keys[(n, "rotation")]
        assert ((rotations[1:] * rotations[:-1]).sum(-1) > 0).all()  # short-way interpolation
        vertices = read_accessor(gltf, gltf.meshes[node.mesh].primitives[0].attributes.POSITION)
        assert np.allclose(vertices, syn.truth.meshes[s].vertices, atol=1e-6)


def test_glb_z_up_and_empty_mesh():
    kin, motions = box_model("rigid")
    meshes = [trimesh.creation.box((0.04, 0.04, 0.04)), trimesh.Trimesh()]
    gltf = pygltflib.GLTF2.load_from_bytes(to_glb(kin, motions, meshes, y_up=False))
    assert gltf.nodes[0].rotation is None
    assert [n.mesh is not None for n in gltf.nodes[1:]] == [True, False]


# all three, tiny and bad inputs -------------------------------------------------------------


def test_write_exports_and_single_segment_single_frame(tmp_path):
    grid = VoxelGrid((0, 0, 0), 0.01, (2, 2, 2))
    labels = torch.ones(2, 2, 2, dtype=torch.long)
    kin = fit_kinematics(labels, grid, RigidMotion.identity(1, 1), [1], ["only"])
    paths = write_exports(tmp_path / "run", kin, RigidMotion.identity(1, 1), [trimesh.creation.icosphere()], labels,
                          grid)
    assert sorted(p.name for p in paths.values()) == ["joint_values.csv", "model.bvh", "model.glb", "model.urdf",
                                                      "model.xml"]
    joints, _, values = parse_bvh(paths["bvh"].read_text())
    assert [j["name"] for j in joints] == ["only"] and values.shape == (1, 6)
    assert np.allclose(joints[0]["offset"], 0.005)
    robot = yourdfpy.URDF.load(str(paths["urdf"]), load_meshes=False)
    assert list(robot.link_map) == ["only"] and robot.joint_map == {}
    gltf = pygltflib.GLTF2().load(str(paths["glb"]))
    assert len(gltf.nodes) == 2 and gltf.accessors[gltf.animations[0].samplers[0].input].count == 1


def test_bad_inputs(models):
    syn, kin, motions = models["arm_hand"]
    wrong = motions[:2]
    for call in (lambda: to_bvh(kin, wrong), lambda: to_urdf(kin, wrong),
                 lambda: to_glb(kin, wrong, syn.truth.meshes), lambda: joint_values(kin, wrong)):
        with pytest.raises(ShapeError, match=r"motions.t: expected shape \(3, \?, 3\), got \(2, 11, 3\)"):
            call()
    bad = RigidMotion(motions.R.clone(), motions.t.clone())
    bad.R[0, 1, 0, 0] = float("inf")
    with pytest.raises(ShapeError, match="finite"):
        to_bvh(kin, bad)
    with pytest.raises(ShapeError, match="finite"):
        to_glb(kin, bad, syn.truth.meshes)
    with pytest.raises(ConfigError, match="frame_time"):
        to_bvh(kin, motions, frame_time=0)
    with pytest.raises(ConfigError, match="frame_time"):
        to_glb(kin, motions, syn.truth.meshes, frame_time=float("nan"))
    with pytest.raises(ConfigError, match="scale"):
        to_bvh(kin, motions, scale=-1)
    with pytest.raises(ConfigError, match=r"translations: expected one of \['root', 'all'\], got 'some'"):
        to_bvh(kin, motions, translations="some")
    with pytest.raises(ShapeError, match="meshes: expected 3 meshes"):
        to_glb(kin, motions, syn.truth.meshes[:2])
    with pytest.raises(ShapeError, match="mesh_paths: expected 3 paths"):
        to_urdf(kin, motions, mesh_paths=["a.ply"])
    with pytest.raises(ShapeError, match="at least one frame"):
        to_bvh(kin, motions[:, :0])


def test_bvh_euler_angles_near_the_lock_from_float32_motions():
    # a knee bent by exactly 90 degrees, computed in float32: R[2, 1] is -1 + 4e-8, where arcsin
    # put x 0.016 degrees off the lock and z, y half a turn wrong
    from torchseg.exports.bvh import _euler_zxy

    angles = torch.tensor([[-math.pi / 2, 0, 0], [math.pi / 2 - 1e-4, 0.2, 0], [-math.pi / 2 + 3e-4, 0, 0.1]])
    R = axis_angle_to_matrix(angles).to(torch.float32).double().numpy()
    z, x, y = np.moveaxis(_euler_zxy(R), -1, 0)

    def rot(axis, a):
        return axis_angle_to_matrix(torch.tensor(a)[:, None] * torch.tensor(axis, dtype=torch.float64)).numpy()

    back = rot([0, 0, 1.0], z) @ rot([1.0, 0, 0], x) @ rot([0, 1.0, 0], y)
    assert np.abs(back - R).max() < 1e-6


# the physical model and the simulators that load it -----------------------------------------


def test_voxel_inertials_of_a_box_are_the_solid_box():
    # a union of cubes is the solid box exactly: m (b^2 + c^2) / 12 about the centre, axes aligned
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.01, (8, 4, 2))
    labels = torch.ones(grid.shape, dtype=torch.long)
    labels[:, :, 1] = 2  # segment 2: an 8 x 4 x 1 slab above segment 1
    with pytest.warns(UserWarning, match="segment 3 has no voxels"):
        got = voxel_inertials(labels, grid, [1, 2, 3], density=500.0)
    a, b, c = 0.08, 0.04, 0.01
    m = 500.0 * a * b * c
    assert got.mass[:2] == pytest.approx([m, m], rel=1e-12)
    assert np.allclose(got.com[0], [0.035, 0.015, 0.0]) and np.allclose(got.com[1], [0.035, 0.015, 0.01])
    box = np.diag([b * b + c * c, a * a + c * c, a * a + b * b]) * m / 12
    assert np.allclose(got.inertia[:2], box, rtol=1e-10, atol=1e-18)
    assert np.allclose(got.axes @ (got.principal[..., None] * np.swapaxes(got.axes, 1, 2)), got.inertia, atol=1e-15)
    assert np.allclose(np.linalg.det(got.axes), 1.0)
    assert got.mass[2] == pytest.approx(500.0 * 1e-6)  # no voxels: one voxel's worth, so simulators accept it


def test_voxel_inertials_of_a_tilted_cylinder_match_its_mesh():
    # the cylinder voxelised at 5 mm against trimesh's integral over the mesh; tilted so that the
    # products of inertia are not zero
    tilt = trimesh.transformations.rotation_matrix(0.6, [1, 1, 0])
    cylinder = trimesh.creation.cylinder(radius=0.05, height=0.2, sections=64).apply_transform(tilt)
    cylinder.density = 800.0
    grid = VoxelGrid.from_bounds(cylinder.bounds[0] - 0.01, cylinder.bounds[1] + 0.01, 0.005)
    inside = cylinder.contains(grid.centres(dtype=torch.float64).reshape(-1, 3).numpy())
    labels = torch.from_numpy(inside.reshape(grid.shape)).long()
    got = voxel_inertials(labels, grid, [1], density=800.0)
    assert got.mass[0] == pytest.approx(cylinder.mass, rel=0.02)
    assert np.linalg.norm(got.com[0] - cylinder.center_mass) < 5e-4
    assert np.abs(got.inertia[0] - cylinder.moment_inertia).max() < 0.03 * np.abs(cylinder.moment_inertia).max()
    p = got.principal[0]
    assert p[0] > 0 and p[0] + p[1] > p[2]


def test_voxel_inertials_of_the_presets_are_physical(models):
    syn, kin, _ = models["humanoid"]
    got = voxel_inertials(models.labels["humanoid"], syn.grid(), kin.ids, density=1000.0)
    p = got.principal
    assert (p[:, 0] > 0).all() and (p[:, 0] + p[:, 1] >= p[:, 2]).all()
    assert got.mass.sum() == pytest.approx(1000.0 * 0.02**3 * int((models.labels["humanoid"] > 0).sum()))


def test_joint_damping_is_the_inertia_moved_over_the_damping_time(models):
    # brute force: every voxel of the joint's subtree, a cube of edge a, about the joint centre
    syn, kin, _ = models["humanoid"]
    labels, grid = models.labels["humanoid"], syn.grid()
    inertials = voxel_inertials(labels, grid, kin.ids, density=1000.0)
    got = physics.joint_damping(kin, inertials, time=0.5)
    centres = grid.centres(dtype=torch.float64).numpy()
    a = grid.voxel_size
    m = 1000.0 * a**3
    kinds = set()
    for j in kin.joints:
        below = physics._subtree(kin, j.child)  # segment ids
        r = centres[np.isin(labels.numpy(), below)] - kin.pivots()[kin.index(j.child)].numpy()
        about = m * ((r * r).sum() * np.eye(3) - r.T @ r) + len(r) * m * a**2 / 6 * np.eye(3)
        axis = None if j.axis is None else np.asarray(j.axis)
        want = axis @ about @ axis if axis is not None else np.linalg.eigvalsh(about)[-1]
        assert got[j.child] == pytest.approx(want / 0.5, rel=1e-9)
        kinds.add(j.type)
    assert {"hinge", "ball"} <= kinds


def test_convex_pieces_and_the_hull_fallback(monkeypatch):
    # an L of two boxes: CoACD cuts it into convex pieces that cover it
    L = trimesh.boolean.union([trimesh.creation.box((0.2, 0.05, 0.05)),
                               trimesh.creation.box((0.05, 0.2, 0.05)).apply_translation((0.075, 0.075, 0))])
    shapes = physics.convex_pieces(L, "coacd", max_pieces=4, threshold=0.05)
    assert shapes.method == "coacd" and 2 <= len(shapes.pieces) <= 4
    assert all(p.is_convex and p.is_volume for p in shapes.pieces)
    assert sum(p.volume for p in shapes.pieces) == pytest.approx(L.volume, rel=0.1)
    assert physics.convex_pieces(L, "hull").pieces[0].volume == pytest.approx(L.convex_hull.volume)
    vhacd = physics.convex_pieces(L, "vhacd", max_pieces=2)
    assert vhacd.method == "vhacd" and len(vhacd.pieces) == 2 and all(p.is_convex for p in vhacd.pieces)
    assert sum(p.volume for p in vhacd.pieces) == pytest.approx(L.volume, rel=0.1)

    def broken(*args):
        raise RuntimeError("no result")

    monkeypatch.setattr(physics, "_coacd", broken)
    with pytest.warns(UserWarning, match=r"coacd failed \(RuntimeError: no result\); using the convex hull"):
        shapes = physics.convex_pieces(L, "coacd")
    assert shapes.method == "hull" and len(shapes.pieces) == 1
    assert shapes.pieces[0].volume == pytest.approx(L.convex_hull.volume)
    with pytest.raises(ConfigError, match="collision: expected one of"):
        physics.convex_pieces(L, "blender")


def test_export_config_refuses_bad_values():
    with pytest.raises(ConfigError, match=r"export.density: expected a finite number > 0, got -1"):
        ExportConfig(density=-1)
    with pytest.raises(ConfigError, match=r"export.mesh_format: expected one of \[.obj., .stl.\], got 'ply'"):
        ExportConfig(mesh_format="ply")
    with pytest.raises(ConfigError, match="export.collision_pieces"):
        ExportConfig(collision_pieces=0)


@contextlib.contextmanager
def captured_output():
    """Everything written to file descriptors 1 and 2 inside the block (C libraries print there)."""
    out = io.StringIO()
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        saved = [os.dup(1), os.dup(2)]
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(tmp.fileno(), 1)
        os.dup2(tmp.fileno(), 2)
        try:
            yield out
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)
            tmp.seek(0)
            out.write(tmp.read().decode(errors="replace"))


def read_joint_values(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array(rows[1:], dtype=float)


def link_targets(kin, motions):
    """Link frames (S, F, 4, 4) the replay must give: T_s(f) at the link's origin, and each link's bound (m).

    The bound is the joint residuals (RMS over the frames) up to the root, + 1 mm.
    """
    T = matrices(motions)
    pivots = kin.pivots().numpy()
    pivots[kin.index(kin.root)] = 0
    place = np.tile(np.eye(4), (len(kin.ids), 1, 1))
    place[:, :3, 3] = pivots
    joint_of = {j.child: j for j in kin.joints}
    bounds = []
    for sid in kin.ids:
        total, s = 1e-3, sid
        while s in joint_of:
            total += joint_of[s].residual_mm / 1000
            s = joint_of[s].parent
        bounds.append(total)
    return T @ place[:, None], np.array(bounds)


def pose(position, quaternion_xyzw):
    M = np.eye(4)
    x, y, z, w = quaternion_xyzw
    M[:3, :3] = trimesh.transformations.quaternion_matrix([w, x, y, z])[:3, :3]
    M[:3, 3] = position
    return M


def replay_error(got, want, points):
    """Largest distance (m) between link-frame points (V, 3) placed by two transforms (4, 4)."""
    p = np.c_[points, np.ones(len(points))]
    return float(np.linalg.norm((p @ (got - want).T)[:, :3], axis=1).max())


@pytest.fixture(scope="module")
def exported(models, tmp_path_factory):
    """Run folders of exports, by preset, with the true labels' meshes (made on first use)."""
    from torchseg.outputs.meshes import segment_meshes

    cache = {}

    def get(preset):
        if preset not in cache:
            syn, kin, motions = models[preset]
            labels = models.labels[preset]
            meshes = segment_meshes(labels, syn.grid(), kin.ids)
            out = tmp_path_factory.mktemp(preset)
            config = ExportConfig(collision_threshold=0.2)  # a low budget: few pieces, fast
            cache[preset] = write_exports(out, kin, motions, [meshes[i] for i in kin.ids], labels, syn.grid(),
                                          frame_time=0.05, config=config)
        return cache[preset]

    return get


PRESETS = ["arm", "arm_hand_noisy", "chain", "humanoid"]


@pytest.mark.parametrize("preset", PRESETS)
def test_pybullet_loads_replays_and_drops_the_urdf(models, exported, preset):
    import pybullet as pb

    syn, kin, motions = models[preset]
    paths = exported(preset)
    inertials = voxel_inertials(models.labels[preset], syn.grid(), kin.ids, 1000.0)
    client = pb.connect(pb.DIRECT)
    try:
        with captured_output() as log:
            body = pb.loadURDF(str(paths["urdf"]), flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=client)
        assert "warning" not in log.getvalue().lower(), log.getvalue()
        names = kin.identifiers()
        joints = {pb.getJointInfo(body, i, physicsClientId=client)[1].decode(): i
                  for i in range(pb.getNumJoints(body, physicsClientId=client))}
        links = {pb.getJointInfo(body, i, physicsClientId=client)[12].decode(): i for i in joints.values()}
        root = kin.index(kin.root)
        for s, name in enumerate(names):  # masses as computed from the voxels
            assert pb.getDynamicsInfo(body, links.get(name, -1), physicsClientId=client)[0] == pytest.approx(
                inertials.mass[s], rel=1e-6)
        dyn = pb.getDynamicsInfo(body, -1, physicsClientId=client)
        base_inertial = pose(dyn[3], dyn[4])  # pybullet places the base by its inertial frame
        header, table = read_joint_values(paths["joint_values"])
        column = {n: k for k, n in enumerate(header)}
        moving = header[9:]
        assert set(moving) == set(joint_values(kin, motions)) and moving and set(moving) <= set(joints)
        for n in moving:
            info = pb.getJointInfo(body, joints[n], physicsClientId=client)
            assert info[10] > 0 and info[11] > 0  # effort and velocity limits
        want, bound = link_targets(kin, motions)
        errors = np.zeros(want.shape[:2])
        for f, row in enumerate(table):
            base = pose(row[2:5], [*row[6:9], row[5]]) @ base_inertial
            pb.resetBasePositionAndOrientation(body, base[:3, 3], _xyzw(base), physicsClientId=client)
            for n in moving:
                pb.resetJointState(body, joints[n], row[column[n]], physicsClientId=client)
            for s, name in enumerate(names):
                if s == root:
                    p, q = pb.getBasePositionAndOrientation(body, physicsClientId=client)
                    got = pose(p, q) @ np.linalg.inv(base_inertial)
                else:
                    state = pb.getLinkState(body, links[name], computeForwardKinematics=1, physicsClientId=client)
                    got = pose(state[4], state[5])
                centroid = syn.truth.meshes[s].centroid - want[s, 0, :3, 3]  # in the link frame
                errors[s, f] = replay_error(got, want[s, f], centroid[None])
        assert (np.sqrt((errors**2).mean(1)) < bound).all(), (errors.max(1), bound)
        # drop it on a floor: finite and at rest after a second
        floor = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=client)
        lowest = min(m.bounds[0, 2] for m in syn.truth.meshes)
        pb.createMultiBody(0, floor, basePosition=[0, 0, lowest - 0.01], physicsClientId=client)
        pb.resetBasePositionAndOrientation(body, base_inertial[:3, 3], _xyzw(base_inertial), physicsClientId=client)
        for n in moving:
            pb.resetJointState(body, joints[n], 0.0, physicsClientId=client)
        pb.setGravity(0, 0, -9.81, physicsClientId=client)
        for step in range(3 * 240):  # pybullet's 240 Hz: finite after 1 s, at rest after 3 s
            pb.stepSimulation(physicsClientId=client)
            if step % 240 == 239:
                p, _ = pb.getBasePositionAndOrientation(body, physicsClientId=client)
                assert np.isfinite(p).all() and np.linalg.norm(p - base_inertial[:3, 3]) < 2.0
        v, _ = pb.getBaseVelocity(body, physicsClientId=client)
        assert np.linalg.norm(v) < 0.1
    finally:
        pb.disconnect(client)


def _xyzw(M):
    w, x, y, z = trimesh.transformations.quaternion_from_matrix(M)
    return [x, y, z, w]


@pytest.mark.parametrize("preset", PRESETS)
def test_mujoco_loads_replays_and_drops_the_mjcf(models, exported, preset):
    import mujoco

    syn, kin, motions = models[preset]
    paths = exported(preset)
    with captured_output() as log:
        model = mujoco.MjModel.from_xml_path(str(paths["mjcf"]))
    assert log.getvalue() == ""
    data = mujoco.MjData(model)
    names = kin.identifiers()
    inertials = voxel_inertials(models.labels[preset], syn.grid(), kin.ids, 1000.0)
    for s, name in enumerate(names):
        assert model.body(name).mass[0] == pytest.approx(inertials.mass[s], rel=1e-6)
    header, table = read_joint_values(paths["joint_values"])
    want, bound = link_targets(kin, motions)
    errors = np.zeros(want.shape[:2])
    for f, row in enumerate(table):
        data.qpos[model.joint("root").qposadr[0]:][:7] = row[2:9]
        for n, value in zip(header[9:], row[9:]):
            data.qpos[model.joint(n).qposadr[0]] = value
        mujoco.mj_kinematics(model, data)
        for s, name in enumerate(names):
            got = np.eye(4)
            got[:3, :3] = data.body(name).xmat.reshape(3, 3)
            got[:3, 3] = data.body(name).xpos
            centroid = syn.truth.meshes[s].centroid - want[s, 0, :3, 3]
            errors[s, f] = replay_error(got, want[s, f], centroid[None])
    assert (np.sqrt((errors**2).mean(1)) < bound).all(), (errors.max(1), bound)
    if preset != "arm_hand_noisy":  # exact joints: the replay is exact
        assert errors.max() < 1e-4
    # at the zero configuration the visual meshes sit where the segment meshes are (world coordinates)
    mujoco.mj_resetData(model, data)
    mujoco.mj_forward(model, data)
    visual = [g for g in range(model.ngeom) if model.geom_group[g] == 1]
    assert len(visual) == len(names)
    for g in visual:
        mesh = model.geom_dataid[g]
        start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        local = model.mesh_vert[start:start + count]
        world = local @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]
        s = names.index(model.body(model.geom_bodyid[g]).name)
        obj = trimesh.load(paths["mjcf"].parent / "segments" / f"{kin.ids[s]}.obj", process=False)
        assert np.allclose([world.min(0), world.max(0)], obj.bounds, atol=1e-6)
    # dropped from the zero configuration and from starts a micrometre off it: a fall's details are chaotic,
    # so landing at rest once could be luck; finite after 1 s, at rest after 3 s, from every start
    rng = np.random.default_rng(0)
    for start in range(3):
        mujoco.mj_resetData(model, data)
        data.qpos[:3] += 1e-6 * rng.standard_normal(3) * (start > 0)
        for seconds in (1, 2, 3):
            while data.time < seconds:
                mujoco.mj_step(model, data)
            assert np.isfinite(data.xpos).all() and np.isfinite(data.qvel).all()
        assert np.linalg.norm(data.qvel[:3]) < 0.1 and np.abs(data.qvel).max() < 1.0, start
        assert [w.number for w in data.warning] == [0] * len(data.warning)


@pytest.mark.parametrize("preset", ["arm_hand_noisy", "humanoid"])
def test_urdf_of_the_physical_model_in_yourdfpy(models, exported, preset, caplog):
    syn, kin, motions = models[preset]
    paths = exported(preset)
    with caplog.at_level(logging.WARNING):
        robot = yourdfpy.URDF.load(str(paths["urdf"]))
        assert robot.validate()
    assert caplog.records == []
    inertials = voxel_inertials(models.labels[preset], syn.grid(), kin.ids, 1000.0)
    names = kin.identifiers()
    pivots = kin.pivots().numpy()
    pivots[kin.index(kin.root)] = 0
    for s, name in enumerate(names):
        link = robot.link_map[name]
        frame = link.inertial.origin  # (4, 4) in the link frame, which has world axes
        assert link.inertial.mass == pytest.approx(inertials.mass[s], rel=1e-6)
        assert np.allclose(frame[:3, 3] + pivots[s], inertials.com[s], atol=1e-8)
        tensor = frame[:3, :3] @ link.inertial.inertia @ frame[:3, :3].T
        assert np.abs(tensor - inertials.inertia[s]).max() < 1e-7 * inertials.principal[s].max()  # 9 digits
        assert len(link.collisions) >= 1 and all(c.geometry.mesh.filename.startswith("collision/")
                                                 for c in link.collisions)
        assert link.visuals[0].geometry.mesh.filename == f"segments/{kin.ids[s]}.obj"
    for name in robot.actuated_joint_names:
        joint = robot.joint_map[name]
        assert joint.limit.effort > 0 and joint.limit.velocity > 0 and float(joint.dynamics.damping) > 0
    assert len(robot.scene.geometry) == len(names)  # the OBJ files found through the relative paths


# glTF: a strict structural check --------------------------------------------------------------

_COMPONENTS = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def check_glb(data: bytes) -> list[str]:
    """Problems of a binary glTF 2.0 file by the specification's rules (an empty list: valid)."""
    import json
    import struct

    problems = []
    magic, version, length = struct.unpack_from("<4sII", data)
    if magic != b"glTF" or version != 2 or length != len(data):
        return [f"header: {magic!r} version {version} length {length} of {len(data)}"]
    json_length, json_type = struct.unpack_from("<II", data, 12)
    if json_type != 0x4E4F534A or json_length % 4:
        problems.append("the first chunk must be JSON, padded to 4 bytes")
    doc = json.loads(data[20:20 + json_length])
    offset = 20 + json_length
    binary = b""
    if offset < len(data):
        bin_length, bin_type = struct.unpack_from("<II", data, offset)
        if bin_type != 0x004E4942 or bin_length % 4 or offset + 8 + bin_length != len(data):
            problems.append("the second chunk must be BIN, padded to 4 bytes, and end the file")
        binary = data[offset + 8:offset + 8 + bin_length]
    if doc.get("asset", {}).get("version") != "2.0":
        problems.append("asset.version must be 2.0")
    buffers = doc.get("buffers", [])
    for i, b in enumerate(buffers):
        if i == 0 and "uri" not in b and not (0 <= len(binary) - b["byteLength"] < 4):
            problems.append(f"buffers[0].byteLength {b['byteLength']} does not match the BIN chunk {len(binary)}")
    views = doc.get("bufferViews", [])
    for i, v in enumerate(views):
        if v["buffer"] >= len(buffers) or v.get("byteOffset", 0) + v["byteLength"] > buffers[v["buffer"]]["byteLength"]:
            problems.append(f"bufferViews[{i}] runs past its buffer")
    accessors = doc.get("accessors", [])
    values = {}
    for i, a in enumerate(accessors):
        size = _COMPONENTS.get(a["componentType"])
        if size is None or a["type"] not in _WIDTH or a["count"] < 1:
            problems.append(f"accessors[{i}]: bad componentType, type or count")
            continue
        view = views[a["bufferView"]]
        start = view.get("byteOffset", 0) + a.get("byteOffset", 0)
        n = a["count"] * _WIDTH[a["type"]]
        if start % size or a.get("byteOffset", 0) + n * size > view["byteLength"]:
            problems.append(f"accessors[{i}] is misaligned or runs past its bufferView")
            continue
        dtype = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
        x = np.frombuffer(binary, dtype=dtype[a["componentType"]], count=n, offset=start).reshape(a["count"], -1)
        values[i] = x
        if not np.isfinite(x.astype(np.float64)).all():
            problems.append(f"accessors[{i}] holds non-finite values")
        for key, reduce in (("min", np.min), ("max", np.max)):
            if key in a and not np.allclose(a[key], reduce(x, 0), rtol=0, atol=1e-6):
                problems.append(f"accessors[{i}].{key} does not bound the data")
    for m, mesh in enumerate(doc.get("meshes", [])):
        for p in mesh["primitives"]:
            position = p["attributes"].get("POSITION")
            if position is None or accessors[position]["type"] != "VEC3" or "min" not in accessors[position]:
                problems.append(f"meshes[{m}]: POSITION must be a VEC3 accessor with min and max")
                continue
            if "indices" in p:
                index = accessors[p["indices"]]
                if index["type"] != "SCALAR" or index["componentType"] not in (5121, 5123, 5125) or index["count"] % 3:
                    problems.append(f"meshes[{m}]: indices must be unsigned scalars, whole triangles")
                elif values[p["indices"]].max() >= accessors[position]["count"]:
                    problems.append(f"meshes[{m}]: an index points past the vertices")
            if p.get("material", 0) >= max(1, len(doc.get("materials", []))):
                problems.append(f"meshes[{m}]: unknown material")
    nodes = doc.get("nodes", [])
    parents = {}
    for n, node in enumerate(nodes):
        for c in node.get("children", []):
            if c >= len(nodes) or c in parents:
                problems.append(f"nodes[{n}]: child {c} is unknown or has two parents")
            parents[c] = n
        if "mesh" in node and node["mesh"] >= len(doc.get("meshes", [])):
            problems.append(f"nodes[{n}]: unknown mesh")
        if "rotation" in node and abs(np.linalg.norm(node["rotation"]) - 1) > 1e-6:
            problems.append(f"nodes[{n}]: rotation is not a unit quaternion")
    for n in range(len(nodes)):  # no cycles: every chain of parents ends
        seen, m = set(), n
        while m in parents:
            if m in seen:
                problems.append(f"nodes[{n}] is in a cycle")
                break
            seen.add(m)
            m = parents[m]
    for scene in doc.get("scenes", []):
        if any(r in parents for r in scene["nodes"]):
            problems.append("a scene's root node has a parent")
    for k, anim in enumerate(doc.get("animations", [])):
        for sampler in anim["samplers"]:
            t = values[sampler["input"]][:, 0]
            if accessors[sampler["input"]]["type"] != "SCALAR" or "min" not in accessors[sampler["input"]]:
                problems.append(f"animations[{k}]: sampler input must be a SCALAR with min and max")
            if (np.diff(t) <= 0).any() or t[0] < 0:
                problems.append(f"animations[{k}]: keyframe times must increase strictly from >= 0")
            if accessors[sampler["output"]]["count"] != len(t):
                problems.append(f"animations[{k}]: a LINEAR sampler needs one output per input")
        for ch in anim["channels"]:
            path, out = ch["target"]["path"], values[anim["samplers"][ch["sampler"]]["output"]]
            if ch["target"]["node"] >= len(nodes) or path not in ("translation", "rotation", "scale", "weights"):
                problems.append(f"animations[{k}]: bad channel target")
            if path == "rotation" and not np.allclose(np.linalg.norm(out, axis=1), 1, atol=1e-5):
                problems.append(f"animations[{k}]: rotation keys are not unit quaternions")
    return problems


@pytest.mark.parametrize("preset", ["arm_hand_noisy", "humanoid"])
def test_glb_passes_a_strict_structural_check(exported, preset):
    data = exported(preset)["glb"].read_bytes()
    assert check_glb(data) == []
    broken = bytearray(data)
    broken[8:12] = (len(data) + 4).to_bytes(4, "little")
    assert check_glb(bytes(broken)) != []  # the check does catch a bad file


def test_stl_meshes_and_hull_collision_load_in_both_simulators(tmp_path, monkeypatch):
    import mujoco
    import pybullet as pb

    kin, motions = box_model("still")
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.01, (8, 4, 4))
    labels = torch.ones(grid.shape, dtype=torch.long)
    labels[4:] = 2
    from torchseg.outputs.meshes import segment_meshes

    meshes = segment_meshes(labels, grid, [1, 2])
    config = ExportConfig(mesh_format="stl", collision="hull", floor=False)
    paths = write_exports(tmp_path, kin, motions, [meshes[1], meshes[2]], labels, grid, config=config)
    assert sorted(p.name for p in (tmp_path / "collision").iterdir()) == ["1_0.stl", "2_0.stl"]
    assert sorted(p.name for p in (tmp_path / "segments").iterdir()) == ["1.stl", "2.stl"]
    assert "collision:" not in paths["urdf"].read_text()  # "hull" was asked for: no fallback to report
    model = mujoco.MjModel.from_xml_path(str(paths["mjcf"]))
    assert model.nbody == 3 and model.njnt == 1 and model.ngeom == 4  # world, 2 bodies; free root; child welded
    client = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(str(paths["urdf"]), flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=client)
        assert pb.getNumJoints(body, physicsClientId=client) == 1
        assert pb.getDynamicsInfo(body, 0, physicsClientId=client)[0] == pytest.approx(1000 * 64e-6)
    finally:
        pb.disconnect(client)

    def broken(*args):
        raise RuntimeError("no result")

    monkeypatch.setattr(physics, "_coacd", broken)  # the fallback is said in the URDF, and warned
    with pytest.warns(UserWarning, match="coacd failed"):
        paths = write_exports(tmp_path / "fallback", kin, motions, [meshes[1], meshes[2]], labels, grid)
    assert paths["urdf"].read_text().count("collision: coacd gave no pieces; the convex hull") == 2


def test_a_run_folder_replays_its_segments_json_in_both_simulators(tmp_path):
    # the whole chain from a run: the pipeline's own motions, joints and residuals, read back from files only
    import json

    import mujoco
    import pybullet as pb

    from torchseg import pipeline
    from torchseg.config import load
    from torchseg.outputs.run_folder import write_run

    syn = make_scene("arm_hand", "small", frames=5)
    config = load(None, [f"hull.voxel_size={syn.voxel_size}", "output.render=false", "output.animation=false",
                         "output.overlays=false", "output.report=false", "export.collision=hull"])
    run = write_run(pipeline.run(syn.scene, config), tmp_path / "run")
    segments = json.loads((run / "segments.json").read_text())["segments"]
    joints = json.loads((run / "joints.json").read_text())
    header, table = read_joint_values(run / "joint_values.csv")
    parent = {j["child"]: j for j in joints["joints"]}
    urdf = yourdfpy.URDF.load(str(run / "model.urdf"), load_meshes=False)
    names = {int(Path(link.visuals[0].geometry.mesh.filename).stem): link.name  # segment id -> link, by its mesh
             for link in urdf.robot.links if link.visuals}
    model = mujoco.MjModel.from_xml_path(str(run / "model.xml"))
    data = mujoco.MjData(model)
    client = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(str(run / "model.urdf"), flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=client)
        index = {pb.getJointInfo(body, i, physicsClientId=client)[1].decode(): i
                 for i in range(pb.getNumJoints(body, physicsClientId=client))}
        link_index = {pb.getJointInfo(body, i, physicsClientId=client)[12].decode(): i for i in index.values()}
        dyn = pb.getDynamicsInfo(body, -1, physicsClientId=client)
        base_inertial = pose(dyn[3], dyn[4])
        errors = {"mujoco": [], "pybullet": []}
        for f, row in enumerate(table):
            data.qpos[:7] = row[2:9]
            for n, value in zip(header[9:], row[9:]):
                data.qpos[model.joint(n).qposadr[0]] = value
                pb.resetJointState(body, index[n], value, physicsClientId=client)
            base = pose(row[2:5], [*row[6:9], row[5]]) @ base_inertial
            pb.resetBasePositionAndOrientation(body, base[:3, 3], _xyzw(base), physicsClientId=client)
            mujoco.mj_kinematics(model, data)
            for seg in segments:
                sid, name = seg["id"], names[seg["id"]]
                motion = seg["motion"][f]
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = motion["R"], motion["t"]
                pivot = np.asarray(parent[sid]["center"]) if sid in parent else np.zeros(3)
                centroid = trimesh.load(run / "segments" / f"{sid}.ply").centroid
                want = T @ np.r_[centroid, 1.0]
                mj = np.eye(4)
                mj[:3, :3], mj[:3, 3] = data.body(name).xmat.reshape(3, 3), data.body(name).xpos
                if sid == joints["root"]:
                    p, q = pb.getBasePositionAndOrientation(body, physicsClientId=client)
                    bullet = pose(p, q) @ np.linalg.inv(base_inertial)
                else:
                    state = pb.getLinkState(body, link_index[name], computeForwardKinematics=1, physicsClientId=client)
                    bullet = pose(state[4], state[5])
                local = np.r_[centroid - pivot, 1.0]
                errors["mujoco"].append((sid, np.linalg.norm((mj @ local - want)[:3])))
                errors["pybullet"].append((sid, np.linalg.norm((bullet @ local - want)[:3])))
    finally:
        pb.disconnect(client)
    for sim, found in errors.items():
        for seg in segments:
            sid, bound = seg["id"], 1e-3
            s = sid
            while s in parent:
                bound += parent[s]["residual_mm"] / 1000
                s = parent[s]["parent"]
            e = np.array([err for i, err in found if i == sid])
            assert np.sqrt((e**2).mean()) < bound, (sim, sid, e.max(), bound)
