"""The candidate masks from the motion histories: consistent in every accepted frame and
connected to the segment's core (``_update_masks``), and the tie-break of contested voxels."""

from __future__ import annotations

import warnings

import torch

from ..errors import TorchsegWarning
from ..labelling import components_with, connected_components, label_counts
from ..motion_search import region_near_points
from .consistency import _consistent_in_accepted, _strict_in_accepted


def _update_masks(state, config) -> None:
    """Masks from the motion histories: consistent in every accepted frame and connected to the seeds.

    A voxel that several masks hold goes to the segments that also pass the strict test
    (``_lands_well_inside``) in all their accepted frames, when any does.
    """
    S = len(state.segments)
    state.exclusive = None
    if S == 0 or len(state.folded) < 2:
        return
    frames = state.folded[1:]
    core = _cores(state, config)  # (S, V) voxels each segment should keep
    keep, accepted = _consistent_in_accepted(state, config, core)  # (S, V), (S, T)
    masks = []
    for s, seg in enumerate(state.segments):  # a loop over segments (S ~ 10); voxels stay batched
        seg.skipped = {frames[t] for t in (~accepted[s]).nonzero()[:, 0].tolist()}
        masks.append(_connected_to(state, keep[s], core[s], config))
    state.masks = torch.stack(masks)
    state.exclusive = _tie_break(state, state.masks, core, accepted, config)


def _tie_break(state, masks: torch.Tensor, core: torch.Tensor, accepted: torch.Tensor, config) -> torch.Tensor:
    """(S, V) bool: ``masks`` where a voxel several hold is kept only by those that pass the strict test.

    A segment whose motions move a contested voxel only into the margin of some frame's hull
    (the tolerant test) loses it to the segments whose motions keep it well inside every
    accepted frame (``_lands_well_inside``); when none does, the voxel stays ambiguous.
    The candidate masks themselves (the resolution's choices) are left as they are.
    """
    S = masks.shape[0]
    if config.strict_share > 0 and S > 1:
        contested = masks.sum(0) >= 2
        if bool(contested.any()):
            strict = _strict_in_accepted(state, config, accepted)  # (S, V)
            holds = masks & strict
            lose = masks & contested & ~strict & (holds.sum(0) >= 1)
            if bool(lose.any()):
                masks = torch.stack([_connected_to(state, masks[s] & ~lose[s], core[s], config) if bool(lose[s].any())
                                     else masks[s] for s in range(S)])
    return masks


def _cores(state, config) -> torch.Tensor:
    """(S, V) bool: the voxels that must stay in each segment: at its points, or its origin region."""
    V = state.hull_points.shape[0]
    out = torch.zeros(len(state.segments), V, dtype=torch.bool, device=state.ref_hull.device)
    radius = config.seed_radius_voxels * state.grid.voxel_size
    for s, seg in enumerate(state.segments):
        if seg.core is None and seg.points:  # the points do not move at the reference frame: once
            pts = state.tracks.points[state.reference_frame, list(seg.points)]
            seg.core = region_near_points(state.hull_points, pts, radius)
            if not bool(seg.core.any()):  # points off the hull (noise): the nearest voxels seed
                p = pts[~torch.isnan(pts).any(-1)]
                if p.shape[0]:
                    seg.core[torch.cdist(p, state.hull_points).argmin(1)] = True
        elif seg.core is None and seg.origin is not None:
            seg.core = seg.origin
        if seg.core is not None:
            out[s] = seg.core
    return out


def _components(state, voxels: torch.Tensor, connectivity: int) -> tuple[torch.Tensor, int]:
    """Connected components of a subset (V,) bool of the reference hull voxels: (V,) labels, n.

    Labelled inside the hull's bounding box only, which is much smaller than the grid.
    """
    lo = state.hull_index.min(0).values
    local = state.hull_index - lo
    box = torch.zeros(*(local.max(0).values + 1).tolist(), dtype=torch.bool, device=voxels.device)
    box[local[:, 0], local[:, 1], local[:, 2]] = voxels
    labels, n = connected_components(box, connectivity)
    return labels[local[:, 0], local[:, 1], local[:, 2]].long(), n


def _connected_to(state, keep: torch.Tensor, seeds: torch.Tensor, config) -> torch.Tensor:
    """(V,) bool: the voxels of ``keep`` in connected components that hold a seed voxel.

    When every seed voxel was rejected (the seeds lie at the segment's points, on the surface, where mask noise
    carves first), the components nearest the seeds are kept (those within one voxel of the nearest), with a
    warning: never a component far from the segment, which would hand it another segment's voxels.
    """
    labels, n = _components(state, keep, config.connectivity)
    if n == 0:
        return keep
    hit = labels[seeds & keep]
    if hit.numel() == 0 and bool(seeds.any()):
        pts = state.hull_points / state.grid.voxel_size
        kept, seed_pts = keep.nonzero()[:, 0], pts[seeds]
        near = torch.cat([torch.cdist(p, seed_pts).min(1).values for p in pts[kept].split(8192)])
        closest = float(near.min())
        hit = labels[kept[near <= closest + 1]]
        picked = components_with(labels, hit, n)
        warnings.warn(f"segmentation: no seed voxel of a segment passed the consistency test; kept the component "
                      f"nearest its seeds ({int(picked.sum())} voxels, {closest:.1f} voxels from them)",
                      TorchsegWarning, stacklevel=2)
        return picked
    if hit.numel() == 0:  # no seeds at all: the largest component
        sizes = label_counts(labels, n)
        sizes[0] = 0
        warnings.warn(f"segmentation: a segment without seed voxels kept its largest component ({int(sizes.max())} "
                      "voxels), which may hold another's", TorchsegWarning, stacklevel=2)
        return labels == sizes.argmax()
    return components_with(labels, hit, n)
