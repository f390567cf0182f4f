"""Volume segmentation of the reference frame by region tracking over the sequence.

For every segment and folded frame k, each reference hull voxel moved by the segment's
motion ``frame_k_from_ref`` must land inside the frame-k hull dilated by
the capture's tolerance: ``tolerance_voxels`` (the discretisation margin) or ``tolerance_m`` (a
physical margin, 2 voxels at 1 cm), more where the hulls are noisier than that (``choose_tolerance``).
A segment's candidate mask is the set of hull voxels consistent in every folded frame
(frames where the segment's own core is mostly inconsistent are taken as a failed motion
estimate and skipped, so one bad frame cannot erase a segment), restricted to the connected
components that hold the segment's seeds (the voxels at its observation points). Masks only
shrink as frames accrue, so the region claimed by two segments near a joint shrinks. Labels
(FORMAT.md): -1 outside the hull, 0 unassigned, -2 ambiguous, k >= 1 segment k. Past the paper, a final resolution
gives every hull voxel one segment: the assignment under which the segments, moved by
their motions, best rebuild every folded frame's hull (``_resolve``); where several rebuild it as well (a joint
turning about a symmetric part), a random walk from the decided voxels and the segments' points settles the voxel
(``_settle_flat``). The labels also
break ties: a voxel several masks claim goes to the segments whose motions keep it well
inside every frame's hull by a stricter, anti-aliased test (``_tie_break``), when any
does. Points the rigidity clustering left undecided are placed at the end by the
segments' motions (``_place_points``).

The state is kept per segment as its motion history; masks are recomputed from that
history after each fold, from per-(segment, frame) consistency rows that are cached, and
their reduction over each segment's accepted frames is kept and only extended by the new
frame while those rows stand (a fold costs its own frame, not every folded frame again),
so a cluster that splits or a segment found later (from unclaimed volume, with no
observation points) joins the accumulation with its full history.

Layout, one concept a module; each imports only those above it in this list:

- ``config``: ``SegmentationConfig``, ``REFINE_CHOICES``, the label values
- ``state``: ``Segment``, ``SegmentationState`` (``start``, ``counts``), the result ``Segmentation``,
  the shared voxel helpers                                                       (config)
- ``consistency``: the voxel tests ``tolerance_table``, ``lands_inside``, ``_lands_well_inside``,
  the cached consistency rows and their kept reductions                          (imports none of these)
- ``masks``: the candidate masks from the histories, cores, components, tie-break  (consistency)
- ``tolerance``: the capture's tolerance from the hull noise (``choose_tolerance``)  (consistency, masks)
- ``motions``: each segment's motion per frame, ``refine_history``                 (config, state, masks)
- ``growth``: splits, segments found in unclaimed volume, their pruning            (state, masks, motions)
- ``resolution``: ``_resolve``, its terms (``CoverageFit``, ``_splat_corners``), ``_settle_flat``  (consistency, masks)
- ``finish``: ``fold_frame``, ``finish``, ``relabel``: what the pipeline calls     (all of the above)

Every name is importable from ``torchseg.segmentation`` as before the split, but ``_dilate`` and
``_ball``, now ``grid.dilate``.
"""

from ..frame_order import frame_order
from .config import AMBIGUOUS, OUTSIDE, REFINE_CHOICES, UNASSIGNED, SegmentationConfig
from .consistency import _consistent_rows, _gather_moved, _lands_well_inside, lands_inside, tolerance_table
from .finish import _all_frames, _place_points, finish, fold_frame, relabel
from .growth import _discover_segments, _follow_splits, _new_segment_minimum, _prune_pointless, _unplaced_point_voxels
from .masks import _components, _connected_to, _cores, _tie_break, _update_masks
from .motions import (
    _estimate,
    _neighbour_motions,
    _own_region,
    _own_region_to_score,
    _refine_subvoxel,
    _refined,
    _refined_here,
    _region,
    _set_motion,
    refine_history,
)
from .resolution import (
    CoverageFit,
    _allowed,
    _core_distances,
    _face_neighbours,
    _laplacian,
    _log_sum_per_voxel,
    _proximity,
    _resolution_frames,
    _resolve,
    _splat_corners,
)
from .state import (
    Segment,
    Segmentation,
    SegmentationState,
    _add_segment,
    _points,
    _present,
    _scatter,
    _search_target,
    counts,
    start,
)
from .tolerance import choose_tolerance, warn_if_raised

__all__ = [
    "AMBIGUOUS", "CoverageFit", "OUTSIDE", "REFINE_CHOICES", "Segment", "Segmentation", "SegmentationConfig",
    "SegmentationState", "UNASSIGNED", "counts", "finish", "fold_frame", "frame_order", "lands_inside",
    "choose_tolerance", "refine_history", "relabel", "start", "tolerance_table", "warn_if_raised",
    # private names, importable as before the split (tests reach some)
    "_add_segment", "_all_frames", "_allowed", "_components", "_connected_to", "_consistent_rows",
    "_core_distances", "_cores", "_discover_segments", "_estimate", "_face_neighbours", "_follow_splits",
    "_gather_moved", "_lands_well_inside", "_laplacian", "_log_sum_per_voxel", "_neighbour_motions",
    "_new_segment_minimum", "_own_region", "_own_region_to_score", "_place_points", "_points", "_present",
    "_proximity", "_prune_pointless", "_refine_subvoxel", "_refined", "_refined_here", "_region",
    "_resolution_frames", "_resolve", "_scatter", "_search_target", "_set_motion", "_splat_corners", "_tie_break",
    "_unplaced_point_voxels", "_update_masks",
]
