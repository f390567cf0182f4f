"""URDF export: segments as links, the kinematic tree's joints as URDF joints.

Frames: the root link's frame is the reference-frame world; every other link's frame sits
at its segment's joint centre with world axes, so the URDF's zero configuration is the
reference frame and a joint's ``origin`` is its centre relative to the parent's (rpy 0).
Each link shows its segment mesh (``segments/<id>.ply`` by default, relative to the URDF;
FORMAT.md writes the meshes in reference-frame world coordinates, hence a visual origin of
minus the link's position).

Without a ``physics`` model (``torchseg.exports.physics``) the mesh is also the collision
geometry, no inertia is written and effort and velocity limits are 0. With one, each link
gets its voxels' ``<inertial>`` (centre of mass, principal moments in a rotated inertial
frame), one ``<collision>`` per convex piece, every moving joint effort and velocity limits
and damping, and a ball's dummy links a small inertial of their own (Bullet would
otherwise give them 1 kg).

Joint types: hinge -> ``revolute`` about the fitted axis, limited to the angle range seen
in the motions (``continuous`` when no motions are given); ball -> three ``continuous``
joints about z, x, y through two dummy links ``<child>_ball_z`` and ``<child>_ball_x``
(the ZXY order of the BVH export); rigid -> ``fixed``; undetermined -> ``fixed`` with a
comment (it moved too little to locate). ``joint_values`` gives the joint angles that
replay the motions.
"""

from __future__ import annotations

import csv
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ..errors import ShapeError, check_finite, check_shape
from ..kinematics import Kinematics
from ..motion import RigidMotion
from .bvh import _euler_zxy
from .physics import PhysicalModel

#: joint_values.csv columns of the root link's pose: position (m), then quaternion w x y z.
ROOT_COLUMNS = ("root_x", "root_y", "root_z", "root_qw", "root_qx", "root_qy", "root_qz")
_BALL_AXES = (("z", (0.0, 0.0, 1.0)), ("x", (1.0, 0.0, 0.0)), ("y", (0.0, 1.0, 0.0)))


def to_urdf(kin: Kinematics, motions: RigidMotion | None = None, mesh_paths=None, name: str = "torchseg",
            physics: PhysicalModel | None = None) -> str:
    """The URDF (XML text) of the model.

    motions: batch (S, F) frame_f_from_ref or None (sets the revolute limits). mesh_paths:
    (S,) file names for the links' meshes (None: no mesh), default ``segments/<id>.ply``.
    physics: masses, collision pieces and limits (``physics.physical_model``), or None.
    """
    S = len(kin.ids)
    if mesh_paths is None:
        mesh_paths = [f"segments/{i}.ply" for i in kin.ids]
    mesh_paths = [None if m is None else str(m) for m in mesh_paths]
    if len(mesh_paths) != S:
        raise ShapeError(f"mesh_paths: expected {S} paths (one per segment), got {len(mesh_paths)}")
    values = joint_values(kin, motions) if motions is not None else None
    names = kin.identifiers()
    pivot = kin.pivots().cpu().numpy()
    pivot[kin.index(kin.root)] = 0.0  # the root link's frame is the world

    robot = ET.Element("robot", name=name)
    for s in range(S):
        link = ET.SubElement(robot, "link", name=names[s])
        if physics is not None:
            inertial = physics.inertials
            _inertial(link, inertial.com[s] - pivot[s], inertial.axes[s], inertial.mass[s], inertial.principal[s])
            if physics.collision_methods[s] == "hull" and physics.config.collision != "hull":
                link.append(ET.Comment(f" collision: {physics.config.collision} gave no pieces; the convex hull "
                                       "of the segment mesh stands in "))
        visuals = [] if mesh_paths[s] is None else [mesh_paths[s]]
        collisions = visuals if physics is None else physics.collision_paths[s]
        for tag, files in (("visual", visuals), ("collision", collisions)):
            for file in files:
                geometry = ET.SubElement(link, tag)
                ET.SubElement(geometry, "origin", xyz=_vec(-pivot[s]), rpy="0 0 0")
                ET.SubElement(ET.SubElement(geometry, "geometry"), "mesh", filename=str(file))
    for j in kin.joints:
        p, c = kin.index(j.parent), kin.index(j.child)
        origin = pivot[c] - pivot[p]
        jname = f"{names[c]}_joint"
        damping = None if physics is None else physics.damping[j.child]
        limits = {} if physics is None else {"effort": f"{physics.effort[j.child]:.6g}",
                                             "velocity": f"{physics.velocity[j.child]:.6g}"}
        if j.type == "hinge":
            if values is None:
                _joint(robot, jname, "continuous", names[p], names[c], origin, j.axis, damping, limits)
            else:
                angles = values[jname]
                _joint(robot, jname, "revolute", names[p], names[c], origin, j.axis, damping,
                       {"lower": f"{angles.min():.9g}", "upper": f"{angles.max():.9g}",
                        "effort": "0", "velocity": "0", **limits})
        elif j.type == "ball":
            chain = [names[p], f"{names[c]}_ball_z", f"{names[c]}_ball_x", names[c]]
            for dummy in chain[1:3]:
                link = ET.SubElement(robot, "link", name=dummy)
                if physics is not None:  # a tiny solid cube at the joint centre
                    m = physics.config.dummy_mass_fraction * physics.inertials.mass[c]
                    moment = physics.config.dummy_mass_fraction * physics.inertials.principal[c].min()
                    _inertial(link, np.zeros(3), np.eye(3), m, np.full(3, moment))
            for k, (axis_name, axis) in enumerate(_BALL_AXES):
                _joint(robot, f"{jname}_{axis_name}", "continuous", chain[k], chain[k + 1],
                       origin if k == 0 else np.zeros(3), axis, damping, limits)
        else:
            if j.type == "undetermined":
                robot.append(ET.Comment(f" {jname}: undetermined (moved too little to locate), written as fixed "))
            _joint(robot, jname, "fixed", names[p], names[c], origin, None)
    ET.indent(robot)
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"


def write_urdf(path: str | Path, kin: Kinematics, motions: RigidMotion | None = None, **options) -> Path:
    """Write ``to_urdf(kin, motions, **options)`` to ``path`` (e.g. ``run/model.urdf``)."""
    path = Path(path)
    path.write_text(to_urdf(kin, motions, **options))
    return path


def joint_values(kin: Kinematics, motions: RigidMotion) -> dict[str, np.ndarray]:
    """Angles (F,) in radians of every moving URDF joint, by joint name, that replay the motions.

    A revolute joint takes the twist of the relative rotation ``R_parent^T R_child`` about
    its axis; a ball's three joints take its ZXY Euler angles. Unwrapped across frames.
    """
    S = len(kin.ids)
    check_shape("motions.t", motions.t, (S, None, 3))
    check_finite("motions.R", motions.R)
    R = motions.R.detach().cpu().double().numpy()  # (S, F, 3, 3)
    names = kin.identifiers()
    out = {}
    for j in kin.joints:  # S - 1 joints, each batched over frames
        p, c = kin.index(j.parent), kin.index(j.child)
        rel = np.swapaxes(R[p], -1, -2) @ R[c]  # (F, 3, 3)
        jname = f"{names[c]}_joint"
        if j.type == "hinge":
            skew = np.stack([rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0], rel[:, 1, 0] - rel[:, 0, 1]], -1)
            # skew = 4 w v and 1 + trace = 4 w^2 for the quaternion (w, v): their ratio is v / w
            w = 1 + np.trace(rel, axis1=1, axis2=2)
            out[jname] = np.unwrap(2 * np.arctan2(skew @ np.asarray(j.axis), w))
        elif j.type == "ball":
            zxy = np.unwrap(_euler_zxy(rel), axis=0)
            for k, (axis_name, _) in enumerate(_BALL_AXES):
                out[f"{jname}_{axis_name}"] = zxy[:, k]
    return out


def _joint(robot: ET.Element, name: str, kind: str, parent: str, child: str, origin, axis, damping=None,
           limit=None) -> None:
    joint = ET.SubElement(robot, "joint", name=name, type=kind)
    ET.SubElement(joint, "parent", link=parent)
    ET.SubElement(joint, "child", link=child)
    ET.SubElement(joint, "origin", xyz=_vec(origin), rpy="0 0 0")
    if axis is not None:
        ET.SubElement(joint, "axis", xyz=_vec(axis))
    if limit:
        ET.SubElement(joint, "limit", **limit)
    if damping is not None:
        ET.SubElement(joint, "dynamics", damping=f"{damping:.6g}", friction="0")


def _inertial(link: ET.Element, com, axes, mass: float, principal) -> None:
    """An ``<inertial>`` with the principal moments in the frame of ``axes`` (3, 3) at ``com``."""
    inertial = ET.SubElement(link, "inertial")
    ET.SubElement(inertial, "origin", xyz=_vec(com), rpy=_vec(rpy_from_matrix(axes)))
    ET.SubElement(inertial, "mass", value=f"{mass:.9g}")
    ET.SubElement(inertial, "inertia", ixx=f"{principal[0]:.9g}", iyy=f"{principal[1]:.9g}",
                  izz=f"{principal[2]:.9g}", ixy="0", ixz="0", iyz="0")


def rpy_from_matrix(R: np.ndarray) -> np.ndarray:
    """URDF roll, pitch, yaw (3,) of a rotation (3, 3): ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    pitch = np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))
    if abs(R[2, 0]) > 1 - 1e-9:  # gimbal lock: only roll - yaw (or roll + yaw) is defined; take roll 0
        return np.array([0.0, pitch, np.arctan2(-R[0, 1], R[1, 1])])
    return np.array([np.arctan2(R[2, 1], R[2, 2]), pitch, np.arctan2(R[1, 0], R[0, 0])])


def _vec(v) -> str:
    return " ".join(f"{x:.9g}" for x in np.asarray(v, dtype=float) + 0.0)  # + 0.0: no "-0"


def write_joint_values(path: str | Path, kin: Kinematics, motions: RigidMotion, frame_time: float = 1 / 30) -> Path:
    """Write ``joint_values.csv``: per frame, the root link's pose and every moving joint's angle.

    Columns: ``frame, time`` (s), ``root_x, root_y, root_z`` (m) and ``root_qw, root_qx,
    root_qy, root_qz`` (the root link frame in the world: the root segment's motion; MuJoCo's
    ``root`` freejoint qpos, pybullet's base link frame), then one column per joint of
    ``joint_values`` in radians, named as in model.urdf and model.xml.
    """
    from .mjcf import quaternion_wxyz

    values = joint_values(kin, motions)
    T = motions[kin.index(kin.root)].matrix().detach().cpu().double().numpy()  # (F, 4, 4)
    path = Path(path)
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["frame", "time", *ROOT_COLUMNS, *values])
        for f in range(T.shape[0]):
            root = [*T[f, :3, 3], *quaternion_wxyz(T[f, :3, :3])]
            writer.writerow([f, f"{f * frame_time:.9g}", *(f"{v:.9g}" for v in root),
                             *(f"{v[f]:.9g}" for v in values.values())])
    return path
