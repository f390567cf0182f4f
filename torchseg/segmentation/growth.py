"""Segments appearing and going: one per changed point cluster (``_follow_splits``), large
unclaimed regions turned into segments without points (``_discover_segments``), and such segments
dropped once others claim their volume back (``_prune_pointless``)."""

from __future__ import annotations

import torch

from ..labelling import label_counts
from ..motion_search import region_near_points
from .masks import _components, _update_masks
from .motions import _estimate, _estimate_or_follow
from .state import _add_segment, _forget


def _follow_splits(state, clusters, config, motion_config) -> None:
    """Make one segment per cluster: a changed cluster is a new segment with a fresh history, its
    searches also started from the motions of the segment that held most of its points."""
    by_points = {seg.points: seg for seg in state.segments if seg.points}
    wanted = set(clusters)
    if wanted == set(by_points):
        return
    keep = [seg for seg in state.segments if not seg.points or seg.points in wanted]
    removed = [seg for seg in state.segments if seg.points and seg.points not in wanted]
    rows = [i for i, seg in enumerate(state.segments) if seg in keep]
    state.segments = keep
    state.masks = state.masks[rows]
    state.exclusive = None
    for seg in removed:
        _forget(state, seg)
    for points in clusters:
        if points in by_points and by_points[points] in keep:
            continue
        seg = _add_segment(state, points)
        before = max(by_points.values(), key=lambda old: len(set(old.points) & set(points)), default=None)
        if before is not None and set(before.points) & set(points):
            seg.guesses = {f: m for f, m in before.motions.items() if f != state.reference_frame}
        for frame in state.folded[1:]:  # a fresh history over the frames folded so far, or the parent's where
            _estimate_or_follow(state, seg, frame, config, motion_config)  # the points still move with it
    _update_masks(state, config)


def _prune_pointless(state, config) -> None:
    """Drop segments without points whose own voxels fell below the size that created them.

    Such a segment came from volume that other segments' early, still-merged motions could
    not claim; once their clusters split, the real segments claim it back.
    """
    minimum = _new_segment_minimum(state, config)
    own = state.masks & (state.claims == 1)
    keep = [s for s, seg in enumerate(state.segments) if seg.points or int(own[s].sum()) >= minimum / 2]
    if len(keep) == len(state.segments):
        return
    for s in set(range(len(state.segments))) - set(keep):
        _forget(state, state.segments[s])
    state.segments = [state.segments[s] for s in keep]
    state.masks = state.masks[keep]
    state.exclusive = None
    _update_masks(state, config)


def _unplaced_point_voxels(state, config) -> torch.Tensor:
    """(V,) bool: the hull voxels near the reference position of a point in no segment's cluster."""
    points = state.tracks.points[state.reference_frame]  # (N, 3)
    placed = torch.zeros(points.shape[0], dtype=torch.bool, device=points.device)
    placed[[i for seg in state.segments for i in seg.points]] = True
    pts = points[~placed]
    return region_near_points(state.hull_points, pts, config.seed_radius_voxels * state.grid.voxel_size)


def _new_segment_minimum(state, config) -> float:
    """Voxels an unclaimed region needs to become a segment."""
    return max(config.new_segment_volume / state.grid.voxel_size**3,
               config.new_segment_fraction * state.hull_index.shape[0])


def _discover_segments(state, config, motion_config) -> None:
    """Turn large unclaimed connected regions into segments without points."""
    if state.created >= config.max_new_segments or not state.segments:
        return
    unclaimed = state.claims == 0
    if not bool(unclaimed.any()):
        return
    labels, n = _components(state, unclaimed, config.connectivity)
    sizes = label_counts(labels, n)
    sizes[0] = 0
    # a region that holds a point the clustering has not placed yet waits for that point's cluster
    sizes[labels[_unplaced_point_voxels(state, config)]] = 0
    minimum = _new_segment_minimum(state, config)
    big = [int(i) for i in (sizes >= minimum).nonzero().squeeze(1)]
    big.sort(key=lambda i: -int(sizes[i]))
    for comp in big[: config.max_new_segments - state.created]:
        seg = _add_segment(state, (), origin=labels == comp)
        state.created += 1
        for frame in state.folded[1:]:
            _estimate(state, seg, frame, config, motion_config)
    if big:
        _update_masks(state, config)
