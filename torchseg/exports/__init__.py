"""Exports of the motion model for animation, robotics and physics tools: BVH, URDF, MJCF, glTF.

Each takes a ``Kinematics`` (``torchseg.kinematics.fit_kinematics``) and the segment
motions, batch (S, F) frame_f_from_ref; see each module for what the file holds.
``write_exports`` writes them all into a run folder under FORMAT.md's names.
"""

from __future__ import annotations

from pathlib import Path

from ..kinematics import Kinematics
from ..motion import RigidMotion
from .bvh import to_bvh, write_bvh
from .gltf import to_glb, write_glb
from .mjcf import to_mjcf, write_mjcf
from .physics import ExportConfig, physical_model, voxel_inertials
from .urdf import joint_values, to_urdf, write_joint_values, write_urdf

__all__ = ["ExportConfig", "joint_values", "physical_model", "to_bvh", "to_glb", "to_mjcf", "to_urdf",
           "voxel_inertials", "write_bvh", "write_exports", "write_glb", "write_joint_values", "write_mjcf",
           "write_urdf"]


def write_exports(run_dir: str | Path, kin: Kinematics, motions: RigidMotion, meshes, resolved, grid,
                  frame_time: float = 1 / 30, config: ExportConfig | None = None) -> dict[str, Path]:
    """Write every export into ``run_dir``; returns the paths by name.

    ``model.bvh``, ``model.glb``, ``model.urdf`` and ``model.xml`` (MuJoCo), ``joint_values.csv``
    (the joint angles that replay the motions), the visual meshes ``segments/<id>.obj`` (or
    ``.stl``, ``config.mesh_format``) and the convex collision pieces ``collision/<id>_<k>.obj``
    the two models refer to (relative paths). meshes: (S,) segment meshes at the reference
    frame, world coordinates, in the order of ``kin.ids``; resolved: (X, Y, Z) labels on
    ``grid`` (the inertials are computed from their voxels).
    """
    config = config or ExportConfig()
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    physics = physical_model(kin, motions, resolved, grid, meshes, config, frame_time)
    # simulators refuse an empty mesh file: a segment without voxels gets no visual geometry
    mesh_paths = [f"segments/{sid}.{config.mesh_format}" if len(mesh.faces) else None
                  for sid, mesh in zip(kin.ids, meshes)]
    (run_dir / "segments").mkdir(exist_ok=True)
    for file, mesh in zip(mesh_paths, meshes):
        if file is not None:
            mesh.export(run_dir / file)
    (run_dir / "collision").mkdir(exist_ok=True)
    for files, pieces in zip(physics.collision_paths, physics.collision_pieces):
        for file, piece in zip(files, pieces):
            piece.export(run_dir / file)
    return {
        "bvh": write_bvh(run_dir / "model.bvh", kin, motions, frame_time=frame_time),
        "urdf": write_urdf(run_dir / "model.urdf", kin, motions, mesh_paths=mesh_paths, physics=physics),
        "mjcf": write_mjcf(run_dir / "model.xml", kin, motions, physics, mesh_paths, meshes=meshes),
        "glb": write_glb(run_dir / "model.glb", kin, motions, meshes, frame_time=frame_time),
        "joint_values": write_joint_values(run_dir / "joint_values.csv", kin, motions, frame_time=frame_time),
    }
