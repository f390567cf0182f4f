"""``track_motions``: one cluster's motions over every frame, each search started from the frame before,
its region tracked as the paper tracks a segment."""

from __future__ import annotations

import torch

from ..errors import ShapeError, check_shape
from ..frame_order import frame_order, towards_reference
from ..grid import VoxelGrid
from ..hull import Views
from ..motion import RigidMotion
from ..scoring import OccupancyTarget
from .config import MotionSearchConfig
from .dispatch import estimate_motion, refine_motion, score_motion
from .subvoxel import refine_subvoxel


def track_motions(
    ref_points: torch.Tensor,
    points: torch.Tensor,
    region: torch.Tensor,
    targets: torch.Tensor,
    grid: VoxelGrid,
    reference_frame: int = 0,
    guesses: RigidMotion | None = None,
    config: MotionSearchConfig = MotionSearchConfig(),
    views: Views | None = None,
) -> tuple[RigidMotion, torch.Tensor]:
    """Motions frame_k_from_ref (F,) of one cluster over all frames, and their scores (F,).

    ref_points (P, 3) at the reference frame; points (F, P, 3) at every frame (NaN:
    missing); region (V, 3); targets (F, X, Y, Z) bool (or float) hulls on ``grid``, the
    reference frame's serving as ``ref_hull``; guesses: an optional RigidMotion (F,) per
    frame (e.g. a neighbouring segment's motions) tried besides the previous frame's motion
    and its constant-velocity prediction. Frames run outwards from the reference frame,
    each started from its neighbour towards it.

    With ``config.track_region`` (default) and at least one point, the region is tracked
    as the paper tracks a segment: after each frame, the region voxels its motion moves
    outside that frame's hull (trilinear sample below 0.5; a frame that would drop more
    than 70 % of what is left is not used) leave the region, so a region taken near the
    points sheds the neighbouring segments' voxels as they move away; then every frame's
    motion is refined against the final region, and the scores are those against it.
    Without points the region alone carries the motion and is kept whole.

    views (the cameras and the F frames' silhouettes), optional: then, with 1 or 2 points,
    every frame's motion is refined last against its hull carved
    ``config.subvoxel_factor`` times finer (``refine_subvoxel``) around the final region.
    """
    check_shape("points", points, ("F", "P", 3))
    check_shape("ref_points", ref_points, (points.shape[1], 3))
    if targets.ndim != 4:
        raise ShapeError(f"targets: expected shape (F, X, Y, Z), got {tuple(targets.shape)}")
    F = points.shape[0]
    if targets.shape[0] != F:
        raise ShapeError(f"targets: expected {F} frames like points, got {tuple(targets.shape)}")
    if not 0 <= reference_frame < F:
        raise ShapeError(f"reference_frame: expected 0 <= reference_frame < {F}, got {reference_frame}")
    if views is not None and (not isinstance(views, Views) or views.frames != F):
        got = f"{views.frames} frames" if isinstance(views, Views) else type(views).__name__
        raise ShapeError(f"views: expected a torchseg.hull.Views of {F} frames like points, got {got}")
    if guesses is not None and tuple(guesses.batch_shape) != (F,):
        raise ShapeError(f"guesses: expected a RigidMotion of batch shape ({F},), got {tuple(guesses.batch_shape)}")
    dtype = region.dtype if region.is_floating_point() else torch.float32
    region = region.to(device=targets.device, dtype=dtype)  # the searches and the region tracking run there
    motions: list[RigidMotion | None] = [None] * F
    scores = torch.zeros(F, dtype=dtype, device=targets.device)
    motions[reference_frame] = RigidMotion.identity(device=targets.device, dtype=dtype)
    ref_hull = targets[reference_frame]
    keep = torch.ones(region.shape[0], dtype=torch.bool, device=region.device)
    # without points the region alone carries the motion: shrinking it to fit a wrong motion would lock that in
    tracked = config.track_region and region.shape[0] > 0 and ref_points.shape[0] > 0
    for k in frame_order(F, reference_frame):
        neighbour = towards_reference(k, reference_frame)
        prev = motions[neighbour]
        inits = [prev]
        before = 2 * neighbour - k  # one frame further towards the reference (or past it)
        if 0 <= before < F and motions[before] is not None:
            # constant velocity: (k-1 from k-2) applied once more to k-1
            inits.append(prev.compose(motions[before].inverse()).compose(prev))
        if guesses is not None:
            inits.append(guesses[k].to(device=prev.device, dtype=prev.dtype))
        motion, score = estimate_motion(ref_points, points[k], region[keep], targets[k], grid,
                                        RigidMotion.stack(inits), config, ref_hull)
        motions[k] = motion
        scores[k] = score
        if tracked:
            target = OccupancyTarget(targets[k], grid.origin_tensor(region.device, dtype), grid.voxel_size, dtype)
            inside = target.sample(motion.apply(region)) >= 0.5
            if int((keep & inside).sum()) >= 0.3 * int(keep.sum()):
                keep &= inside
    if tracked and not bool(keep.all()):
        for k in range(F):
            if k != reference_frame:
                motions[k], scores[k] = refine_motion(region[keep], targets[k], grid, motions[k], config,
                                                      ref_hull=ref_hull, ref_points=ref_points, cur_points=points[k])
    motions = RigidMotion.stack(motions)
    if views is not None and config.subvoxel_factor > 1 and 1 <= ref_points.shape[0] <= 2:
        motions = refine_subvoxel(region[keep], motions, views, grid, reference_frame, config, ref_points, points)
        motions = motions.to(device=targets.device, dtype=dtype)
        for k in range(F):
            if k != reference_frame:
                scores[k] = score_motion(region[keep], targets[k], grid, motions[k], config, ref_hull)
    scores[reference_frame] = score_motion(region[keep], ref_hull, grid, motions[reference_frame], config, ref_hull)
    return motions, scores

