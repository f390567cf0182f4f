"""URDF export: segments as links, the kinematic tree's joints as URDF joints.

Frames: the root link's frame is the reference-frame world; every other link's frame sits
at its segment's joint centre with world axes, so the URDF's zero configuration is the
reference frame and a joint's ``origin`` is its centre relative to the parent's (rpy 0).
Each link shows its segment mesh (``segments/<id>.ply`` by default, relative to the URDF;
FORMAT.md writes the meshes in reference-frame world coordinates, hence a visual origin of
minus the link's position) as visual and collision geometry. No inertia is written: the
masses are not measured.

Joint types: hinge -> ``revolute`` about the fitted axis, limited to the angle range seen
in the motions (``continuous`` when no motions are given); ball -> three ``continuous``
joints about z, x, y through two massless dummy links ``<child>_ball_z`` and
``<child>_ball_x`` (the ZXY order of the BVH export); rigid -> ``fixed``; undetermined ->
``fixed`` with a comment (it moved too little to locate). Effort and velocity limits are
written as 0: they are not measured. ``joint_values`` gives the joint angles that replay
the motions.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ..errors import ShapeError, check_finite, check_shape
from ..kinematics import Kinematics
from ..motion import RigidMotion
from .bvh import _euler_zxy

_BALL_AXES = (("z", (0.0, 0.0, 1.0)), ("x", (1.0, 0.0, 0.0)), ("y", (0.0, 1.0, 0.0)))


def to_urdf(kin: Kinematics, motions: RigidMotion | None = None, mesh_paths=None, name: str = "torchseg") -> str:
    """The URDF (XML text) of the model.

    motions: batch (S, F) frame_f_from_ref or None (sets the revolute limits). mesh_paths:
    (S,) file names for the links' meshes, default ``segments/<id>.ply``.
    """
    S = len(kin.ids)
    if mesh_paths is None:
        mesh_paths = [f"segments/{i}.ply" for i in kin.ids]
    mesh_paths = [str(m) for m in mesh_paths]
    if len(mesh_paths) != S:
        raise ShapeError(f"mesh_paths: expected {S} paths (one per segment), got {len(mesh_paths)}")
    values = joint_values(kin, motions) if motions is not None else None
    names = kin.identifiers()
    pivot = kin.pivots().cpu().numpy()
    pivot[kin.index(kin.root)] = 0.0  # the root link's frame is the world

    robot = ET.Element("robot", name=name)
    for s in range(S):
        link = ET.SubElement(robot, "link", name=names[s])
        for tag in ("visual", "collision"):
            geometry = ET.SubElement(link, tag)
            ET.SubElement(geometry, "origin", xyz=_vec(-pivot[s]), rpy="0 0 0")
            ET.SubElement(ET.SubElement(geometry, "geometry"), "mesh", filename=mesh_paths[s])
    for j in kin.joints:
        p, c = kin.index(j.parent), kin.index(j.child)
        origin = pivot[c] - pivot[p]
        jname = f"{names[c]}_joint"
        if j.type == "hinge":
            if values is None:
                _joint(robot, jname, "continuous", names[p], names[c], origin, j.axis)
            else:
                angles = values[jname]
                element = _joint(robot, jname, "revolute", names[p], names[c], origin, j.axis)
                ET.SubElement(element, "limit", lower=f"{angles.min():.9g}", upper=f"{angles.max():.9g}",
                              effort="0", velocity="0")
        elif j.type == "ball":
            chain = [names[p], f"{names[c]}_ball_z", f"{names[c]}_ball_x", names[c]]
            for dummy in chain[1:3]:
                ET.SubElement(robot, "link", name=dummy)
            for k, (axis_name, axis) in enumerate(_BALL_AXES):
                _joint(robot, f"{jname}_{axis_name}", "continuous", chain[k], chain[k + 1],
                       origin if k == 0 else np.zeros(3), axis)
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


def _joint(robot: ET.Element, name: str, kind: str, parent: str, child: str, origin, axis) -> ET.Element:
    joint = ET.SubElement(robot, "joint", name=name, type=kind)
    ET.SubElement(joint, "parent", link=parent)
    ET.SubElement(joint, "child", link=child)
    ET.SubElement(joint, "origin", xyz=_vec(origin), rpy="0 0 0")
    if axis is not None:
        ET.SubElement(joint, "axis", xyz=_vec(axis))
    return joint


def _vec(v) -> str:
    return " ".join(f"{x:.9g}" for x in np.asarray(v, dtype=float) + 0.0)  # + 0.0: no "-0"
