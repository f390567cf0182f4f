import math

import numpy as np
import pygltflib
import pytest
import torch
import trimesh
import yourdfpy

from torchseg.errors import ConfigError, ShapeError
from torchseg.exports import joint_values, to_bvh, to_glb, to_urdf, write_exports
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
    """(syn, kinematics, motions) per preset, made on first use; "arm_hand_noisy" has perturbed motions."""

    def __missing__(self, key):
        name = key.removesuffix("_noisy")
        syn = make_scene(name, "small")
        grid = syn.grid()
        motions = syn.truth.motions.to(dtype=torch.float64)
        if key != name:
            centres = torch.stack([torch.tensor(m.centroid) for m in syn.truth.meshes])
            motions = perturb(motions, centres, 0.3, 2.0, seed=3)
        ids = list(range(1, len(syn.truth.segment_names) + 1))
        kin = fit_kinematics(syn.truth.labels(grid), grid, motions, ids, syn.truth.segment_names)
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
    kin = fit_kinematics(torch.ones(2, 2, 2, dtype=torch.long), grid, RigidMotion.identity(1, 1), [1], ["only"])
    paths = write_exports(tmp_path / "run", kin, RigidMotion.identity(1, 1), [trimesh.creation.icosphere()])
    assert sorted(p.name for p in paths.values()) == ["model.bvh", "model.glb", "model.urdf"]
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
