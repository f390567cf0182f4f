"""Articulated bodies: segment meshes in a kinematic tree, and their forward kinematics.

A segment's local frame has its origin at the joint with its parent. Its pose in the
world is ``world_from_parent @ [rest | offset] @ [joint(f) | 0]``: ``offset`` (3,) is the
joint position in the parent's frame, ``rest`` (3, 3) the segment's rest orientation in
the parent's frame, ``joint(f)`` the joint rotation at frame f (about ``axis`` for a hinge,
any rotation for a ball). The root's ``joint(f)`` is a full pose.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

JOINT_TYPES = ("hinge", "ball", "root")


@dataclass
class Segment:
    """One rigid part: a mesh in its local frame, hung from ``parent`` at ``offset``."""

    name: str
    mesh: trimesh.Trimesh
    parent: int = -1
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rest: np.ndarray = field(default_factory=lambda: np.eye(3))
    joint: str = "root"
    axis: np.ndarray | None = None
    points: int = 4
    """number of observation points sampled on this segment's surface"""


@dataclass
class Body:
    """Segments (S,) in topological order (a parent before its children)."""

    segments: list[Segment]

    def __post_init__(self):
        for s, seg in enumerate(self.segments):
            if seg.joint not in JOINT_TYPES:
                raise ValueError(f"segment {seg.name}: joint must be one of {JOINT_TYPES}, got {seg.joint!r}")
            if not (seg.parent < s):
                raise ValueError(f"segment {seg.name}: parent {seg.parent} must come before it")
            if (seg.parent < 0) != (seg.joint == "root"):
                raise ValueError(f"segment {seg.name}: only a segment without parent has joint 'root'")

    @property
    def parents(self) -> tuple[int, ...]:
        return tuple(seg.parent for seg in self.segments)

    def world_poses(self, joint_poses: np.ndarray) -> np.ndarray:
        """Segment poses (F, S, 4, 4) world_from_segment from joint transforms (F, S, 4, 4)."""
        F, S = joint_poses.shape[:2]
        out = np.zeros((F, S, 4, 4))
        for s, seg in enumerate(self.segments):  # a loop over segments (S ~ 10), batched over frames
            if seg.parent < 0:
                out[:, s] = joint_poses[:, s]
                continue
            mount = np.eye(4)
            mount[:3, :3] = seg.rest
            mount[:3, 3] = seg.offset
            out[:, s] = out[:, seg.parent] @ mount @ joint_poses[:, s]
        return out


def rotation(axis, angle) -> np.ndarray:
    """Rotations (*, 3, 3) about a unit ``axis`` (3,) by ``angle`` (*,) radians (Rodrigues)."""
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    angle = np.asarray(angle, dtype=float)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    s = np.sin(angle)[..., None, None]
    c = np.cos(angle)[..., None, None]
    return np.eye(3) + s * Kx + (1 - c) * (Kx @ Kx)


def homogeneous(R: np.ndarray, t=None) -> np.ndarray:
    """Stack rotations (*, 3, 3) and translations (*, 3) into (*, 4, 4)."""
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    if t is not None:
        T[..., :3, 3] = t
    T[..., 3, 3] = 1
    return T


def capsule(length: float, radius: float, direction=(0, 0, -1), sections: int = 24) -> trimesh.Trimesh:
    """A capsule whose axis runs from the local origin to ``length * direction``."""
    m = trimesh.creation.capsule(height=length, radius=radius, count=[sections, sections])
    m.apply_translation([0, 0, length / 2])
    return _point_along(m, direction)


def spindle(length: float, radius: float, overhang: float, direction=(0, 0, -1)) -> trimesh.Trimesh:
    """An elongated ellipsoid from the local origin along ``direction``, ``overhang`` past both ends.

    Limbs narrow towards their joints like this, so two segments share little volume there.
    """
    m = ellipsoid((radius, radius, length / 2 + overhang), (0, 0, length / 2), subdivisions=4)
    return _point_along(m, direction)


def ellipsoid(radii, centre=(0, 0, 0), subdivisions: int = 3) -> trimesh.Trimesh:
    """An ellipsoid of semi-axes ``radii`` (3,) centred at ``centre`` in the local frame."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    m.apply_scale(np.asarray(radii, dtype=float))
    m.apply_translation(centre)
    return m


def box(extents, centre=(0, 0, 0)) -> trimesh.Trimesh:
    """An axis-aligned box of ``extents`` (3,) centred at ``centre`` in the local frame."""
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(centre))


def rotation_from_z(direction) -> np.ndarray:
    """The rotation (3, 3) that turns the local +z axis onto ``direction`` (3,) by the shortest arc."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, d)
    s = np.linalg.norm(axis)
    if s < 1e-12:
        return np.eye(3) if d[2] > 0 else rotation([1, 0, 0], np.pi)
    return rotation(axis / s, np.arctan2(s, z @ d))


def _point_along(mesh: trimesh.Trimesh, direction) -> trimesh.Trimesh:
    mesh.apply_transform(homogeneous(rotation_from_z(direction)))
    return mesh
