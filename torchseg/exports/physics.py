"""What a simulator needs beyond the kinematic tree: masses, collision shapes, joint limits.

- **Inertials** from each segment's voxels at a uniform density (``ExportConfig.density``,
  kg/m^3): every voxel is a solid cube of edge ``voxel_size``, so the mass is
  ``density * V * voxel_size^3``, the centre of mass the mean voxel centre, and the inertia
  tensor about it the sum of the voxels' point terms plus each cube's own ``m a^2 / 6``.
  A sum of solid cubes is a real body: the tensor is positive definite and its principal
  moments obey the triangle inequality (``I1 + I2 >= I3``) by construction, which MuJoCo and
  Bullet check. The principal axes are returned too: URDF and MJCF files carry a diagonal
  tensor in a rotated inertial frame, which every reader accepts.
- **Collision geometry**: a few convex pieces per segment mesh from CoACD (or V-HACD);
  where neither gives a usable piece the convex hull of the whole mesh stands in, and the
  fallback is reported (``CollisionShapes.method`` and a warning).
- **Joint damping**: the inertia a joint moves (its subtree about the joint centre, along a
  hinge's axis or a ball's stiffest direction) divided by ``damping_time``: every joint's free
  swing decays in about that time whatever the object's scale, and a dropped model comes to
  rest (see ``ExportConfig.damping_time``).
- **Joint limits**: the effort limit of a joint is ``effort_margin`` times the largest
  static torque gravity can put on it (its subtree's weight at the farthest reach of each
  segment's centre of mass, in N m); the velocity limit ``velocity_margin`` times the fastest
  turn seen in the capture (rad/s at ``frame_time``), at least ``min_velocity``.
"""

from __future__ import annotations

import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from ..errors import ConfigError, ShapeError, check_choice, check_number, check_shape
from ..grid import VoxelGrid
from ..kinematics import Kinematics

COLLISION_METHODS = ("coacd", "vhacd", "hull")
MESH_FORMATS = ("obj", "stl")
GRAVITY = 9.81
#: Pieces of less volume than this fraction of their segment's mesh are dropped (slivers
#: that simulators reject as degenerate).
MIN_PIECE_FRACTION = 1e-4
#: CoACD creates its logger on first use without a lock: two threads doing it at once abort the process
_COACD_LOGGER = threading.Lock()


@dataclass(frozen=True)
class ExportConfig:
    """The physical model written for simulators (model.urdf, model.xml)."""

    density: float = 1000.0
    """kg/m^3 of every segment (water, about a human body's): voxel count -> mass and inertia"""
    mesh_format: str = "obj"
    """visual mesh files beside the PLY read by the URDF and MJCF: "obj" or "stl" (both read them)"""
    collision: str = "coacd"
    """convex decomposition of each segment: "coacd", "vhacd", or "hull" (one convex hull per segment)"""
    collision_pieces: int = 4
    """most convex pieces per segment"""
    collision_threshold: float = 0.1
    """CoACD concavity threshold: larger gives fewer, coarser pieces (and is faster)"""
    effort_margin: float = 2.0
    """effort limit = this x the largest static gravity torque on the joint"""
    velocity_margin: float = 2.0
    """velocity limit = this x the fastest joint turn seen in the capture"""
    min_velocity: float = 1.0
    """rad/s: smallest velocity limit written (a joint that barely moved still may)"""
    damping_time: float = 0.5
    """s: each joint's viscous damping (N m s/rad) is the inertia it moves divided by this, so that its free
    swing decays in about this time at any scale. Dropped in MuJoCo, the humanoid preset then comes to rest
    at 2.0 s from each of 40 starts a micrometre apart. With 0.1 N m s/rad on every joint, 8 of 60 such starts
    were still moving at 3 s (a light shin chattering against its range on the floor); with 0.2 s here, a
    stiff body rolls for 4.5 s"""
    dummy_mass_fraction: float = 0.01
    """mass of each of a ball joint's two intermediate URDF links, as a fraction of its child's"""
    floor: bool = True
    """model.xml: a ground plane at the model's lowest point at the reference frame"""

    def __post_init__(self):
        for name in ("density", "effort_margin", "velocity_margin", "min_velocity", "dummy_mass_fraction",
                     "collision_threshold", "damping_time"):
            check_number(f"export.{name}", getattr(self, name), above=0)
        check_choice("export.collision", self.collision, COLLISION_METHODS)
        check_choice("export.mesh_format", self.mesh_format, MESH_FORMATS)
        check_number("export.collision_pieces", self.collision_pieces, integer=True, minimum=1)


class Inertials(NamedTuple):
    """Rigid-body inertia of S segments (float64 numpy, SI units, world axes)."""

    mass: np.ndarray
    """(S,) kg"""
    com: np.ndarray
    """(S, 3) centre of mass at the reference frame, world coordinates (m)"""
    inertia: np.ndarray
    """(S, 3, 3) inertia tensor about the centre of mass, world axes (kg m^2)"""
    principal: np.ndarray
    """(S, 3) principal moments, ascending"""
    axes: np.ndarray
    """(S, 3, 3) rotations whose columns are the principal axes: inertia = axes diag(principal) axes^T"""


def voxel_inertials(resolved: torch.Tensor, grid: VoxelGrid, ids, density: float) -> Inertials:
    """Mass, centre of mass and inertia of each segment's voxels, each a solid cube.

    resolved: (X, Y, Z) integer labels on ``grid`` (segment id >= 1); ids: (S,) segment ids.
    A segment without voxels gets the inertia of one voxel at the grid's origin (and a
    warning): simulators refuse massless moving bodies.
    """
    check_shape("resolved", resolved, grid.shape)
    ids = [int(i) for i in ids]
    a = float(grid.voxel_size)
    m_voxel = density * a**3
    centres = grid.centres(dtype=torch.float64)  # (X, Y, Z, 3)
    S = len(ids)
    mass, com, inertia = np.zeros(S), np.zeros((S, 3)), np.zeros((S, 3, 3))
    for s, sid in enumerate(ids):  # S ~ a dozen; each is one vectorised reduction
        p = centres[resolved.cpu() == sid].numpy()  # (V, 3)
        if len(p) == 0:
            warnings.warn(f"segment {sid} has no voxels: written with the mass of one voxel", stacklevel=2)
            p = np.asarray(grid.origin, dtype=np.float64)[None]
        mass[s] = m_voxel * len(p)
        com[s] = p.mean(0)
        d = p - com[s]  # (V, 3)
        point = (d * d).sum() * np.eye(3) - d.T @ d  # sum of |d|^2 I - d d^T
        inertia[s] = m_voxel * point + mass[s] * a**2 / 6 * np.eye(3)
    principal, axes = np.linalg.eigh(inertia)  # (S, 3), (S, 3, 3)
    axes[np.linalg.det(axes) < 0, :, 2] *= -1  # proper rotations, for rpy and quaternions
    return Inertials(mass, com, inertia, principal, axes)


def effort_limits(kin: Kinematics, inertials: Inertials, margin: float) -> dict[int, float]:
    """Effort limit (N m) of each joint, by child segment id: ``margin`` x the largest gravity torque.

    The torque bound is the weight of every segment below the joint times the distance of
    its centre of mass from the joint centre (all held horizontal at once).
    """
    pivots = kin.pivots().cpu().numpy()
    out = {}
    for j in kin.joints:
        below = [kin.index(i) for i in _subtree(kin, j.child)]
        pivot = pivots[kin.index(j.child)]
        reach = sum(inertials.mass[i] * np.linalg.norm(inertials.com[i] - pivot) for i in below)
        out[j.child] = float(margin * GRAVITY * max(reach, 1e-6))
    return out


def joint_damping(kin: Kinematics, inertials: Inertials, time: float) -> dict[int, float]:
    """Viscous damping (N m s/rad) of each joint, by child segment id: the moment of inertia it moves / ``time``.

    The moment is that of every segment below the joint about the joint centre: along the axis
    of a hinge; for a ball the largest principal moment (each of its three hinges takes it).
    """
    pivots = kin.pivots().cpu().numpy()
    out = {}
    for j in kin.joints:
        below = [kin.index(i) for i in _subtree(kin, j.child)]
        d = inertials.com[below] - pivots[kin.index(j.child)]  # (B, 3)
        shift = (d * d).sum(1)[:, None, None] * np.eye(3) - d[:, :, None] * d[:, None, :]  # parallel axes
        about = (inertials.inertia[below] + inertials.mass[below, None, None] * shift).sum(0)  # (3, 3)
        moment = float(np.asarray(j.axis) @ about @ np.asarray(j.axis)) if j.axis is not None \
            else float(np.linalg.eigvalsh(about)[-1])
        out[j.child] = moment / time
    return out


def velocity_limits(kin: Kinematics, values: dict[str, np.ndarray], frame_time: float, margin: float,
                    minimum: float) -> dict[int, float]:
    """Velocity limit (rad/s) of each joint, by child segment id, from ``joint_values`` (F,) per name."""
    names = kin.identifiers()
    out = {}
    for j in kin.joints:
        prefix = f"{names[kin.index(j.child)]}_joint"
        speeds = [np.abs(np.diff(v)).max() / frame_time for n, v in values.items()
                  if (n == prefix or n.startswith(prefix + "_")) and len(v) > 1]
        out[j.child] = float(max(minimum, margin * max(speeds, default=0.0)))
    return out


class PhysicalModel(NamedTuple):
    """What ``to_urdf`` and ``to_mjcf`` write beyond the tree, per segment in ``kin.ids`` order."""

    inertials: Inertials
    collision_pieces: list
    """(S,) lists of convex trimesh pieces, world coordinates"""
    collision_paths: list
    """(S,) lists of their file names, relative to the model files: ``collision/<id>_<k>.<mesh_format>``"""
    collision_methods: list
    """(S,) the method that gave each segment's pieces ("hull" where the decomposition fell back)"""
    effort: dict
    """N m per joint, by child segment id"""
    velocity: dict
    """rad/s per joint, by child segment id"""
    damping: dict
    """N m s/rad per joint, by child segment id"""
    config: ExportConfig


def physical_model(kin: Kinematics, motions, resolved: torch.Tensor, grid: VoxelGrid, meshes,
                   config: ExportConfig | None = None, frame_time: float = 1 / 30) -> PhysicalModel:
    """Inertials, collision pieces and joint limits of the model (see the module docstring).

    motions: batch (S, F) frame_f_from_ref; resolved: (X, Y, Z) labels on ``grid``; meshes:
    (S,) segment meshes at the reference frame, world coordinates, in ``kin.ids`` order.
    """
    from .urdf import joint_values

    config = config or ExportConfig()
    if len(meshes) != len(kin.ids):
        raise ShapeError(f"meshes: expected {len(kin.ids)} meshes (one per segment), got {len(meshes)}")
    inertials = voxel_inertials(resolved, grid, kin.ids, config.density)
    # the decompositions (seconds each) side by side on the run's threads: CoACD releases the GIL; order kept
    with ThreadPoolExecutor(max(1, min(len(meshes), torch.get_num_threads()))) as pool:
        shapes = list(pool.map(lambda m: convex_pieces(m, config.collision, config.collision_pieces,
                                                       config.collision_threshold), meshes))
    paths = [[f"collision/{sid}_{k}.{config.mesh_format}" for k in range(len(sh.pieces))]
             for sid, sh in zip(kin.ids, shapes)]
    values = joint_values(kin, motions)
    return PhysicalModel(inertials, [sh.pieces for sh in shapes], paths, [sh.method for sh in shapes],
                         effort_limits(kin, inertials, config.effort_margin),
                         velocity_limits(kin, values, frame_time, config.velocity_margin, config.min_velocity),
                         joint_damping(kin, inertials, config.damping_time), config)


class CollisionShapes(NamedTuple):
    """Convex pieces of one segment mesh."""

    pieces: list
    """trimesh.Trimesh convex pieces, world coordinates"""
    method: str
    """which method gave them: "coacd", "vhacd" or "hull" (the fallback)"""


def convex_pieces(mesh, method: str = "coacd", max_pieces: int = 4, threshold: float = 0.1) -> CollisionShapes:
    """Decompose a closed mesh into at most ``max_pieces`` convex pieces.

    Tries ``method`` ("coacd" or "vhacd"); when it is not installed, fails, or gives no
    piece of real volume, falls back to the convex hull of the whole mesh and warns.
    An empty mesh gives no pieces.
    """
    import trimesh

    if method not in COLLISION_METHODS:
        raise ConfigError(f"collision: expected one of {list(COLLISION_METHODS)}, got {method!r}")
    if len(mesh.faces) == 0:
        return CollisionShapes([], "hull")
    pieces, why = [], None
    if method != "hull":
        try:
            hulls = _coacd(mesh, max_pieces, threshold) if method == "coacd" else _vhacd(mesh, max_pieces)
            pieces = [h for h in (_hull(v) for v in hulls) if h is not None
                      and h.volume > MIN_PIECE_FRACTION * abs(mesh.volume)]
            why = None if pieces else "it gave no piece of real volume"
        except Exception as e:  # noqa: BLE001 - any failure of the optional library means the fallback
            why = f"{type(e).__name__}: {e}"
    if pieces:
        return CollisionShapes(pieces[:max_pieces], method)
    if why is not None:
        warnings.warn(f"collision: {method} failed ({why}); using the convex hull of the segment mesh", stacklevel=2)
    hull = trimesh.convex.convex_hull(mesh)
    return CollisionShapes([hull], "hull")


def _coacd(mesh, max_pieces: int, threshold: float) -> list[np.ndarray]:
    import coacd

    with _COACD_LOGGER:
        coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces)), threshold=threshold,
                            max_convex_hull=max_pieces, preprocess_resolution=30, resolution=1000,
                            mcts_iterations=50, mcts_max_depth=2, mcts_nodes=10, seed=0)
    return [np.asarray(v) for v, _ in parts]


def _vhacd(mesh, max_pieces: int) -> list[np.ndarray]:
    import vhacdx

    parts = vhacdx.compute_vhacd(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.uint32),
                                 maxConvexHulls=max_pieces, resolution=20000)
    return [np.asarray(v) for v, _ in parts]


def _hull(vertices: np.ndarray):
    import trimesh

    try:
        hull = trimesh.convex.convex_hull(vertices)
    except Exception:  # noqa: BLE001 - qhull refuses flat or tiny point sets: no piece
        return None
    return hull if hull.is_volume else None


def _subtree(kin: Kinematics, root: int) -> list[int]:
    out, todo = [], [root]
    while todo:
        s = todo.pop()
        out.append(s)
        todo.extend(kin.children(s))
    return out
