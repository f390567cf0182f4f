"""MJCF export (``model.xml`` for MuJoCo) of the same tree, masses and limits as the URDF.

Bodies nest as the kinematic tree. The root body's frame is the reference-frame world and
it hangs from a ``freejoint`` named ``root`` (qpos: position, then quaternion w x y z);
every other body's frame sits at its segment's joint centre with world axes, as the URDF's
links do, so the zero configuration is the reference frame and ``joint_values`` replays the
capture: a hinge is one ``hinge`` joint named as in the URDF, limited to the range seen; a
ball is three hinges ``<child>_joint_z``, ``_x``, ``_y`` in the child body (MuJoCo composes
a body's joints in order, the ZXY of the URDF's dummy-link chain); rigid and undetermined
joints are no joint (the child is welded to its parent).

Each body carries the inertial of its voxels (``physics.voxel_inertials``), its segment
mesh as a visual geom (group 1, no contacts) and its convex pieces as collision geoms
(group 3). Collision geoms touch the floor only, not each other: neighbouring segments
overlap at their joints, as in Bullet's default of no self-collision. With
``ExportConfig.floor`` a ground plane lies at the model's lowest point. Mesh files are
referred to relative to the file (``compiler meshdir="."``).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ..errors import ShapeError
from ..kinematics import Kinematics
from ..motion import RigidMotion
from .physics import PhysicalModel
from .urdf import _BALL_AXES, _vec, joint_values

#: contype / conaffinity bits: segments (2) collide with the floor (1) only.
SEGMENT_BITS = ("2", "1")
FLOOR_BITS = ("1", "2")


def to_mjcf(kin: Kinematics, motions: RigidMotion, physics: PhysicalModel, mesh_paths, meshes=None,
            name: str = "torchseg") -> str:
    """The MJCF (XML text) of the model.

    motions: batch (S, F) frame_f_from_ref (sets the hinge ranges); physics: from
    ``physics.physical_model``; mesh_paths: (S,) visual mesh files (OBJ or STL), relative
    to the model file, None for none; meshes: (S,) the segment meshes (world coordinates), used for the
    floor's height.
    """
    S = len(kin.ids)
    mesh_paths = [None if m is None else str(m) for m in mesh_paths]
    if len(mesh_paths) != S:
        raise ShapeError(f"mesh_paths: expected {S} paths (one per segment), got {len(mesh_paths)}")
    values = joint_values(kin, motions)
    names = kin.identifiers()
    pivot = kin.pivots().cpu().numpy()
    pivot[kin.index(kin.root)] = 0.0
    config = physics.config

    root = ET.Element("mujoco", model=name)
    ET.SubElement(root, "compiler", angle="radian", meshdir=".", autolimits="true")
    ET.SubElement(root, "option", gravity=f"0 0 {-9.81:g}", timestep="0.002")
    default = ET.SubElement(root, "default")
    visual = ET.SubElement(default, "default", {"class": "visual"})
    ET.SubElement(visual, "geom", type="mesh", contype="0", conaffinity="0", group="1")
    collision = ET.SubElement(default, "default", {"class": "collision"})
    ET.SubElement(collision, "geom", type="mesh", contype=SEGMENT_BITS[0], conaffinity=SEGMENT_BITS[1], group="3")
    asset = ET.SubElement(root, "asset")
    for s in range(S):
        if mesh_paths[s] is not None:
            ET.SubElement(asset, "mesh", name=f"{names[s]}_visual", file=mesh_paths[s])
        for k, file in enumerate(physics.collision_paths[s]):
            ET.SubElement(asset, "mesh", name=f"{names[s]}_collision_{k}", file=str(file))

    world = ET.SubElement(root, "worldbody")
    ET.SubElement(world, "light", name="sun", directional="true", pos="0 0 3", dir="0 0 -1")
    if config.floor:
        lowest = min((float(m.bounds[0, 2]) for m in meshes if len(m.faces)), default=0.0) if meshes else 0.0
        ET.SubElement(world, "geom", name="floor", type="plane", size="0 0 0.05", pos=f"0 0 {lowest:.9g}",
                      contype=FLOOR_BITS[0], conaffinity=FLOOR_BITS[1], rgba="0.8 0.8 0.8 1")
    joint_of = {j.child: j for j in kin.joints}

    def body(parent_element: ET.Element, sid: int, parent_pivot) -> None:
        s = kin.index(sid)
        element = ET.SubElement(parent_element, "body", name=names[s], pos=_vec(pivot[s] - parent_pivot))
        j = joint_of.get(sid)
        jname = f"{names[s]}_joint"
        if j is None:
            ET.SubElement(element, "freejoint", name="root")
        elif j.type == "hinge":
            angles = values[jname]
            ET.SubElement(element, "joint", name=jname, type="hinge", axis=_vec(j.axis),
                          range=f"{angles.min():.9g} {angles.max():.9g}", damping=f"{physics.damping[sid]:.6g}")
        elif j.type == "ball":
            for axis_name, axis in _BALL_AXES:
                ET.SubElement(element, "joint", name=f"{jname}_{axis_name}", type="hinge", axis=_vec(axis),
                              damping=f"{physics.damping[sid]:.6g}")
        inertial = physics.inertials
        ET.SubElement(element, "inertial", pos=_vec(inertial.com[s] - pivot[s]),
                      quat=_vec(quaternion_wxyz(inertial.axes[s])), mass=f"{inertial.mass[s]:.9g}",
                      diaginertia=_vec(inertial.principal[s]))
        if mesh_paths[s] is not None:
            ET.SubElement(element, "geom", {"class": "visual", "mesh": f"{names[s]}_visual", "pos": _vec(-pivot[s])})
        for k in range(len(physics.collision_paths[s])):
            ET.SubElement(element, "geom", {"class": "collision", "mesh": f"{names[s]}_collision_{k}",
                                            "pos": _vec(-pivot[s])})
        for child in kin.children(sid):
            body(element, child, pivot[s])

    body(world, kin.root, np.zeros(3))
    ET.indent(root)
    return ET.tostring(root, encoding="unicode") + "\n"


def write_mjcf(path: str | Path, kin: Kinematics, motions: RigidMotion, physics: PhysicalModel, mesh_paths,
               **options) -> Path:
    """Write ``to_mjcf(...)`` to ``path`` (e.g. ``run/model.xml``)."""
    path = Path(path)
    path.write_text(to_mjcf(kin, motions, physics, mesh_paths, **options))
    return path


def quaternion_wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (4,) w, x, y, z (w >= 0) of a rotation matrix (3, 3)."""
    m = np.asarray(R, dtype=np.float64)
    # the largest of the four squared components is computed first, the others from it (stable)
    squares = np.array([1 + m.trace(), 1 + m[0, 0] - m[1, 1] - m[2, 2], 1 - m[0, 0] + m[1, 1] - m[2, 2],
                        1 - m[0, 0] - m[1, 1] + m[2, 2]])
    k = int(squares.argmax())
    r = np.sqrt(max(squares[k], 1e-300)) * 2
    if k == 0:
        q = [r / 4, (m[2, 1] - m[1, 2]) / r, (m[0, 2] - m[2, 0]) / r, (m[1, 0] - m[0, 1]) / r]
    elif k == 1:
        q = [(m[2, 1] - m[1, 2]) / r, r / 4, (m[0, 1] + m[1, 0]) / r, (m[0, 2] + m[2, 0]) / r]
    elif k == 2:
        q = [(m[0, 2] - m[2, 0]) / r, (m[0, 1] + m[1, 0]) / r, r / 4, (m[1, 2] + m[2, 1]) / r]
    else:
        q = [(m[1, 0] - m[0, 1]) / r, (m[0, 2] + m[2, 0]) / r, (m[1, 2] + m[2, 1]) / r, r / 4]
    q = np.asarray(q) / np.linalg.norm(q)
    return q if q[0] >= 0 else -q
