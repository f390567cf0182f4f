"""Sub-voxel refinement: 1-2 point motions refined against hulls carved finer than the grid around the segment."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..errors import ShapeError, check_finite, check_shape
from ..grid import VoxelGrid, dilate
from ..hull import Views
from ..motion import RigidMotion
from .config import MotionSearchConfig
from .dispatch import _refine
from .points import _present_points
from .scorer import _band, _Scorer


def refine_subvoxel(
    region: torch.Tensor,
    motions: RigidMotion,
    views: Views,
    grid: VoxelGrid,
    reference_frame: int = 0,
    config: MotionSearchConfig = MotionSearchConfig(),
    ref_points: torch.Tensor | None = None,
    points: torch.Tensor | None = None,
    frames: Sequence[int] | None = None,
) -> RigidMotion:
    """Every frame's motion refined against that frame's hull carved ``config.subvoxel_factor`` times finer.

    region (V, 3) reference-frame voxel centres of a segment on ``grid``; motions (F,) frame_k_from_ref; views:
    the cameras and the F frames' silhouettes; ref_points (P, 3) and points (F, P, 3) the cluster's points (NaN:
    missing), or None; frames: those to refine (default: all but the reference). The region voxels near the hull's
    surface are split into factor^3 sub-voxels and those inside the reference frame's finer hull kept (deeper
    voxels keep their centre), with their empty shell, as ``estimate_motion`` scores a band. Each frame's hull
    is carved as finely in a box around the band moved by its motion (``subvoxel_margin`` voxels more on every
    side; carved again around the result if it left the box) and the motion refined locally as
    ``refine_motion`` refines it: 2 points present the angle about their axis, 1 the rotations about it. A
    frame with 3 or more points present is fixed by them, one with none is kept (on the thin hand of
    ``arm_hand`` the 6-DoF refinement of the volume alone came out worse, 3.0 -> 3.9 degrees). Returns the
    motions (F,).
    """
    if not isinstance(views, Views):
        raise ShapeError(f"views: expected a torchseg.hull.Views, got {type(views).__name__}")
    if not isinstance(motions, RigidMotion) or motions.R.ndim != 3:
        raise ShapeError("motions: expected a RigidMotion of batch shape (F,)")
    F_ = motions.batch_shape[0]
    if views.frames != F_:
        raise ShapeError(f"views: expected the silhouettes of {F_} frames like motions, got {views.frames}")
    if not 0 <= reference_frame < F_:
        raise ShapeError(f"reference_frame: expected 0 <= reference_frame < {F_}, got {reference_frame}")
    check_shape("region", region, ("V", 3))
    if points is not None:
        check_shape("points", points, (F_, "P", 3))
    factor = config.subvoxel_factor
    if factor == 1 or region.shape[0] == 0 or ref_points is None or points is None:
        return motions
    device = views.silhouettes.device
    dtype = region.dtype if region.is_floating_point() else torch.float32
    region = region.to(device=device, dtype=dtype)
    check_finite("region", region)
    band = _subvoxel_band(region, views, grid, reference_frame, factor, config)
    if band is None:
        return motions
    moved = motions.to(device=device, dtype=dtype)
    out = [moved[i] for i in range(F_)]
    for k in range(F_) if frames is None else frames:
        if k == reference_frame:
            continue
        present = ~(torch.isnan(ref_points).any(-1) | torch.isnan(points[k].to(ref_points.device)).any(-1))
        if not 1 <= int(present.sum()) <= 2:
            continue
        motion = out[k]
        for _ in range(2):  # once more around the result if it moved the band out of the box
            box, occupancy = views.carve_box(k, grid, *_box_around(motion.apply(band[0]), grid,
                                                                   config.subvoxel_margin), factor)
            scorer = _Scorer(band[0], occupancy.to(dtype), box, config, None, None, band=band)
            ref, cur = _present_points(ref_points, points[k], scorer)
            motion = _refine(scorer, motion, ref, cur, config)
            index = box.world_to_index(motion.apply(band[0]))
            size = torch.tensor(box.shape, device=device, dtype=dtype)
            if bool(((index >= factor) & (index <= size - 1 - factor)).all()):
                break
        out[k] = motion
    return RigidMotion.stack(out)


def _subvoxel_band(region, views: Views, grid: VoxelGrid, reference_frame: int, factor: int, config):
    """The band of ``refine_subvoxel`` on the reference frame's finer hull: (points, weights, values) or None."""
    index = grid.world_to_index(region)
    box, occupancy = views.carve_box(reference_frame, grid, torch.floor(index.min(0).values).long() - 2,
                                     torch.ceil(index.max(0).values).long() + 3, factor)
    # deep inside: every fine voxel within one grid voxel is occupied, so a local move leaves the point inside
    deep = ~dilate(~occupancy, factor)
    size = torch.tensor(box.shape, device=region.device)

    def at(volume, p):
        i = torch.minimum(box.voxel_of(p).clamp_min(0), size - 1)
        return volume[i.unbind(-1)]

    interior = at(deep, region)
    o = ((torch.arange(factor, device=region.device, dtype=region.dtype) + 0.5) / factor - 0.5) * grid.voxel_size
    offsets = torch.stack(torch.meshgrid(o, o, o, indexing="ij"), -1).reshape(-1, 3)  # (factor^3, 3)
    split = (region[~interior][:, None] + offsets).reshape(-1, 3)
    split = split[at(occupancy, split)]
    points = torch.cat([region[interior], split])
    if points.shape[0] == 0:
        return None
    points = points[::-(-points.shape[0] // config.subvoxel_max_points)]  # a large segment: an even subsample
    return _band(points, box, occupancy, config, None)


def _box_around(points: torch.Tensor, grid: VoxelGrid, margin: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Grid voxel bounds [lo, hi) (3,) of the points (n, 3) grown by ``margin`` voxels."""
    index = grid.world_to_index(points)
    return (torch.floor(index.min(0).values - margin).long(),
            torch.ceil(index.max(0).values + margin).long() + 1)

