"""The pipeline-facing steps: fold one frame into the state (``fold_frame``), and after the
last, the labels, the resolution, every frame's motion and the placed points (``finish``,
``relabel``)."""

from __future__ import annotations

import math

import torch

from ..motion import RigidMotion
from ..motion_search import MotionSearchConfig
from .config import AMBIGUOUS, OUTSIDE, UNASSIGNED, SegmentationConfig
from .growth import _discover_segments, _follow_splits, _prune_pointless
from .masks import _update_masks
from .motions import _estimate
from .resolution import _resolve
from .state import Segmentation, SegmentationState, _scatter
from .tolerance import choose_tolerance, warn_if_raised


def fold_frame(state: SegmentationState, frame: int, hull: torch.Tensor, clusters: tuple[tuple[int, ...], ...],
               config: SegmentationConfig, motion_config: MotionSearchConfig,
               occupancy: torch.Tensor | None = None) -> SegmentationState:
    """Fold frame ``frame`` (its hull (X, Y, Z) bool and the updated point clusters) into the state.

    occupancy (X, Y, Z) float, optional: the frame's inside fractions, the target of its
    motion searches (more precise than the bool hull, which the voxel tests keep using).

    Splits segments whose cluster split, estimates every segment's motion ref -> frame
    (started from its motion at the previously folded neighbour frame), refines it
    against the segment's own voxels, sets the capture's tolerance from the hull noise
    (``choose_tolerance``), updates the masks, and turns large unclaimed regions into new
    segments without points.
    """
    state.hulls[frame] = hull
    if occupancy is not None:
        state.occupancy[frame] = occupancy
    _follow_splits(state, clusters, config, motion_config)
    state.folded.append(frame)
    for seg in state.segments:
        _estimate(state, seg, frame, config, motion_config)
    choose_tolerance(state, frame, hull, config)  # from the hull noise the point-fitted motions see
    _update_masks(state, config)
    _prune_pointless(state, config)
    _discover_segments(state, config, motion_config)
    return state


def finish(state: SegmentationState, frames: int, config: SegmentationConfig) -> Segmentation:
    """Final labels, resolution, and motions for all ``frames`` of the scene.

    A frame not folded (none, unless the caller folded a subset) gets the motion of the
    nearest folded frame. A segment without points whose own voxels fell below the size that
    created it is dropped first, as after every fold (``_prune_pointless``): the refinement after
    the last fold (``refine_history``) can hand its volume back to a segment with points.
    """
    warn_if_raised(state, config)
    _prune_pointless(state, config)
    S, F = len(state.segments), frames
    grid, dev = state.grid, state.ref_hull.device
    X, Y, Z = grid.shape
    labels = torch.full(grid.shape, OUTSIDE, dtype=torch.int16, device=dev)
    masks = state.label_masks
    claims = masks.sum(0)
    ids = torch.tensor([s.id for s in state.segments], dtype=torch.int16, device=dev)
    vox_label = torch.full((claims.shape[0],), UNASSIGNED, dtype=torch.int16, device=dev)
    if S:
        owner = masks.to(torch.int8).argmax(0)
        vox_label = torch.where(claims == 1, ids[owner], vox_label)
    vox_label = torch.where(claims >= 2, torch.full_like(vox_label, AMBIGUOUS), vox_label)
    _scatter(labels, state.hull_index, vox_label)
    membership = torch.zeros(S, X, Y, Z, dtype=torch.bool, device=dev)
    if S:
        idx = state.hull_index
        membership[:, idx[:, 0], idx[:, 1], idx[:, 2]] = masks
    resolved, confidence = _resolve(state, config)
    resolved_grid = torch.full(grid.shape, OUTSIDE, dtype=torch.int16, device=dev)
    _scatter(resolved_grid, state.hull_index, ids[resolved] if S else torch.full_like(resolved, OUTSIDE))
    confidence_grid = torch.zeros(grid.shape, dtype=torch.float32, device=dev)
    _scatter(confidence_grid, state.hull_index, confidence.float())
    motions, scores = _all_frames(state, F)
    return Segmentation(
        grid=grid, labels=labels, membership=membership, resolved=resolved_grid, confidence=confidence_grid,
        segment_ids=tuple(s.id for s in state.segments), segment_points=_place_points(state, motions, config),
        motions=motions, scores=scores, skipped=tuple(tuple(sorted(s.skipped)) for s in state.segments),
    )


def relabel(seg: Segmentation) -> Segmentation:
    """Renumber segment ids to 1..S in order (ids grow with splits and discoveries)."""
    old = seg.segment_ids
    if old == tuple(range(1, len(old) + 1)):
        return seg
    lut = torch.arange(-2, max(old, default=0) + 1, dtype=torch.int16, device=seg.labels.device)
    for new, o in enumerate(old, start=1):  # S ~ 10 segments
        lut[o + 2] = new
    def remap(t):
        return lut[t.long() + 2]
    return Segmentation(
        grid=seg.grid, labels=remap(seg.labels), membership=seg.membership, resolved=remap(seg.resolved),
        confidence=seg.confidence, segment_ids=tuple(range(1, len(old) + 1)), segment_points=seg.segment_points,
        motions=seg.motions, scores=seg.scores, skipped=seg.skipped,
    )


def _place_points(state, motions: RigidMotion, config: SegmentationConfig) -> tuple[tuple[int, ...], ...]:
    """Each segment's points, with the points that no cluster took placed by the segments' motions.

    A point the rigidity test leaves undecided (near a joint its distances to two clusters
    stay within noise) is carried from its first present folded frame through the other
    folded frames by every segment's motions (S, F); it joins the segment that keeps it
    closest to its track (RMS over the frames it is present in) when that RMS is within
    ``placement_distance`` and every other segment's is ``placement_ratio`` times larger.
    The motions were estimated without it; a point that fits no segment stays unplaced.
    """
    own = [set(s.points) for s in state.segments]
    tracks = state.tracks
    taken = set().union(*own)
    free = [n for n in range(tracks.points.shape[1]) if n not in taken]
    if not free or not own or config.placement_distance == 0:
        return tuple(tuple(sorted(p)) for p in own)
    dev = tracks.points.device
    frames = torch.tensor(sorted(state.folded), device=dev)
    free_t = torch.tensor(free, device=dev)
    P = tracks.points[frames][:, free_t]  # (K, U, 3)
    present = tracks.present[frames][:, free_t]  # (K, U)
    U = len(free)
    anchor = present.to(torch.int8).argmax(0)  # (U,) the first present frame
    m = motions.to(dev, P.dtype)[:, frames]  # (S, K)
    seen = P[anchor, torch.arange(U, device=dev)]  # (U, 3) each point where first seen
    ref = m[:, anchor].inverse().apply(seen[:, None])  # (S, U, 1, 3): its reference position under each segment
    moved = m[:, :, None].apply(ref[:, None])[..., 0, :]  # (S, K, U, 3)
    used = present & (torch.arange(len(frames), device=dev)[:, None] != anchor)  # (K, U)
    squared = torch.where(used, (moved - P.nan_to_num()).square().sum(-1), 0).sum(1)  # (S, U)
    rms = (squared / used.sum(0).clamp(min=1)).sqrt()
    # with one segment only, the runner-up is "infinitely far"
    rms = torch.cat([rms, torch.full_like(rms[:1], math.inf)]) if rms.shape[0] == 1 else rms
    two = rms.topk(2, dim=0, largest=False)
    best, nearest, runner_up = two.values[0], two.indices[0], two.values[1]
    placed = used.any(0) & (best <= config.placement_distance) & (runner_up >= config.placement_ratio * best)
    for u in placed.nonzero()[:, 0].tolist():
        own[int(nearest[u])].add(free[u])
    return tuple(tuple(sorted(p)) for p in own)


def _all_frames(state, F: int) -> tuple[RigidMotion, torch.Tensor]:
    """Motions (S, F) and their scores (S, F); a frame not folded takes the nearest folded frame's."""
    folded = sorted(state.folded)
    nearest = [min(folded, key=lambda g: (abs(g - f), g)) for f in range(F)]
    motions = RigidMotion.stack([RigidMotion.stack([seg.motions[g] for g in nearest]) for seg in state.segments])
    scores = torch.tensor([[seg.scores[g] for g in nearest] for seg in state.segments], dtype=torch.float32)
    return motions, scores.reshape(len(state.segments), F)
