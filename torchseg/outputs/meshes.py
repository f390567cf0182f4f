"""Surface meshes of the segments at the reference frame (marching cubes through pyvista/VTK).

Each segment's voxel mask is cropped to its bounding box, padded by one empty voxel
so that the surface closes, and contoured at level 0.5 (VTK's flying edges). On a
binary mask that level puts flat faces exactly half a voxel from the voxel centres,
so a mesh's bounding box is its mask's voxel box. Vertices are in world metres
(voxel [i, j, k] centre = ``origin + voxel_size * (i, j, k)``).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import ShapeError, check_shape
from ..grid import VoxelGrid

#: Contour level of the 0/1 mask: the surface passes halfway between inside and outside centres.
CONTOUR_LEVEL = 0.5


@dataclass(frozen=True)
class MeshConfig:
    """How segment surfaces are extracted and smoothed."""

    smooth_iterations: int = 20
    """Taubin smoothing passes (volume-preserving, unlike plain Laplacian smoothing); 0 turns it off"""
    smooth_pass_band: float = 0.1
    """Taubin pass band in (0, 2): smaller removes more of the voxel staircase"""


def segment_meshes(
    resolved: torch.Tensor,
    grid: VoxelGrid,
    segment_ids: Sequence[int] | torch.Tensor,
    smooth: bool = True,
    config: MeshConfig | None = None,
):
    """A closed surface mesh per segment at the reference frame, in world coordinates.

    resolved: (X, Y, Z) int labels (FORMAT.md: ``k >= 1`` segment k, anything else is
    no segment); segment_ids: (S,) ids. Returns ``{id: trimesh.Trimesh}`` in the order of
    ``segment_ids``, outward-facing triangles; a segment without voxels gets an empty
    mesh. ``smooth`` applies light Taubin smoothing (``config``), which keeps the volume.
    """
    import trimesh

    config = config or MeshConfig()
    check_shape("resolved", resolved, grid.shape)
    if resolved.is_floating_point() or resolved.dtype == torch.bool:
        raise ShapeError(f"resolved: expected an integer label tensor, got dtype {resolved.dtype}")
    ids = _segment_id_list(segment_ids)
    if config.smooth_iterations < 0 or not 0 < config.smooth_pass_band < 2:
        raise ShapeError(
            f"MeshConfig: expected smooth_iterations >= 0 and 0 < smooth_pass_band < 2, got "
            f"{config.smooth_iterations} and {config.smooth_pass_band}"
        )
    meshes = {}
    origin = np.asarray(grid.origin, dtype=np.float64)
    for sid in ids:  # S ~ a dozen segments; each contour is one vectorised VTK call
        mask = resolved == sid
        if not bool(mask.any()):
            meshes[sid] = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), process=False)
            continue
        idx = mask.nonzero()
        lo = idx.min(0).values
        hi = idx.max(0).values + 1
        crop = mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        padded = torch.nn.functional.pad(crop.to(torch.float32), (1, 1, 1, 1, 1, 1))
        verts, faces = _contour(padded.cpu().numpy(), smooth and config.smooth_iterations > 0, config)
        # index space -> world in float64: vertex p of the padded crop sits at voxel lo - 1 + p
        start = lo.cpu().numpy().astype(np.float64) - 1
        world = origin + grid.voxel_size * (start + verts)
        mesh = trimesh.Trimesh(world, faces, process=False)
        if mesh.volume < 0:
            mesh.invert()
        meshes[sid] = mesh
    return meshes


def _segment_id_list(segment_ids) -> list[int]:
    if isinstance(segment_ids, torch.Tensor):
        check_shape("segment_ids", segment_ids, ("S",))
        ids = [int(v) for v in segment_ids.tolist()]
    else:
        ids = [int(v) for v in segment_ids]
    if any(v < 1 for v in ids) or len(set(ids)) != len(ids):
        raise ShapeError(f"segment_ids: expected distinct ids >= 1, got {ids}")
    return ids


def _contour(volume: np.ndarray, smooth: bool, config: MeshConfig) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (n, 3) in voxel index units and triangles (m, 3) of the 0.5 level of ``volume``."""
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    import pyvista as pv

    image = pv.ImageData(dimensions=volume.shape, spacing=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0))
    image.point_data["mask"] = volume.ravel(order="F")  # VTK point order: x fastest
    surface = image.contour([CONTOUR_LEVEL], scalars="mask", method="flying_edges").triangulate()
    if smooth and surface.n_points:
        surface = surface.smooth_taubin(n_iter=config.smooth_iterations, pass_band=config.smooth_pass_band)
    faces = np.asarray(surface.faces).reshape(-1, 4)[:, 1:].astype(np.int64)
    return np.asarray(surface.points, dtype=np.float64), faces
