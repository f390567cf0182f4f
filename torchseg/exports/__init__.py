"""Exports of the motion model for animation and robotics tools: BVH, URDF and glTF.

Each takes a ``Kinematics`` (``torchseg.kinematics.fit_kinematics``) and the segment
motions, batch (S, F) frame_f_from_ref; see each module for what the file holds.
``write_exports`` writes all three into a run folder under FORMAT.md's names.
"""

from __future__ import annotations

from pathlib import Path

from ..kinematics import Kinematics
from ..motion import RigidMotion
from .bvh import to_bvh, write_bvh
from .gltf import to_glb, write_glb
from .urdf import joint_values, to_urdf, write_urdf

__all__ = ["joint_values", "to_bvh", "to_glb", "to_urdf", "write_bvh", "write_exports", "write_glb", "write_urdf"]


def write_exports(run_dir: str | Path, kin: Kinematics, motions: RigidMotion, meshes,
                  frame_time: float = 1 / 30) -> dict[str, Path]:
    """Write ``model.bvh``, ``model.urdf`` and ``model.glb`` into ``run_dir``.

    meshes: (S,) segment meshes at the reference frame, world coordinates, in the order of
    ``kin.ids``; the URDF refers to them as ``segments/<id>.ply``, which the caller writes.
    Returns the paths by format name.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    return {
        "bvh": write_bvh(run_dir / "model.bvh", kin, motions, frame_time=frame_time),
        "urdf": write_urdf(run_dir / "model.urdf", kin, motions),
        "glb": write_glb(run_dir / "model.glb", kin, motions, meshes, frame_time=frame_time),
    }
