"""Volume segmentation of the reference frame by region tracking over the sequence.

For every segment and folded frame k, each reference hull voxel moved by the segment's
motion ``frame_k_from_ref`` must land inside the frame-k hull dilated by
``tolerance_voxels`` (the discretisation margin). A segment's candidate mask is the set
of hull voxels consistent in every folded frame (frames where the segment's own core is
mostly inconsistent are taken as a failed motion estimate and skipped, so one bad frame
cannot erase a segment), restricted to the connected components that hold the segment's
seeds (the voxels at its observation points). Masks only shrink as frames accrue, so the
region claimed by two segments near a joint shrinks. Labels (FORMAT.md): -1 outside the
hull, 0 unassigned, -2 ambiguous, k >= 1 segment k. Past the paper, a final resolution
gives every hull voxel one segment: the assignment under which the segments, moved by
their motions, best rebuild every folded frame's hull (``_resolve``). The labels also
break ties: a voxel several masks claim goes to the segments whose motions keep it well
inside every frame's hull by a stricter, anti-aliased test (``_tie_break``), when any
does. Points the rigidity clustering left undecided are placed at the end by the
segments' motions (``_place_points``).

The state is kept per segment as its motion history; masks are recomputed from that
history after each fold, from per-(segment, frame) consistency rows that are cached,
so a cluster that splits or a segment found later (from unclaimed volume, with no
observation points) joins the accumulation with its full history.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import torch

from .errors import TorchsegWarning, check_choice, check_flag, check_number
from .grid import VoxelGrid, nearest_index
from .hull import Views
from .labelling import connected_components
from .motion import RigidMotion
from .motion_search import (
    MotionSearchConfig,
    estimate_motion,
    refine_motion,
    refine_subvoxel,
    region_near_points,
    score_motion,
)
from .scoring import OccupancyTarget
from .triangulation import Tracks

#: FORMAT.md label values
OUTSIDE, UNASSIGNED, AMBIGUOUS = -1, 0, -2
REFINE_CHOICES = ("auto", "always", "never")


@dataclass(frozen=True)
class SegmentationConfig:
    """Tunables of the volume segmentation stage."""

    tolerance_voxels: int = 1
    """a moved voxel centre is inside when an occupied frame-k voxel centre is within this L-inf distance (voxels)"""
    connectivity: int = 26
    """voxel connectivity (6, 18 or 26) joining a segment's consistent voxels to its seeds"""
    seed_radius_voxels: float = 1.5
    """hull voxels within this many voxels of a segment's observation point seed its mask"""
    min_core_consistency: float = 0.6
    """a frame where less than this fraction of a segment's core stays consistent is skipped for it"""
    min_region_voxels: int = 30
    """below this many own voxels, motions are scored on the hull near the points instead"""
    refine_motions: str = "auto"
    """refine motions against the segment's own voxels: 'auto' (segments with < 3 points), 'always', 'never'"""
    new_segment_volume: float = 1.5e-4
    """an unclaimed connected region of at least this volume (m^3) becomes a segment without points"""
    new_segment_fraction: float = 0.01
    """... and of at least this fraction of the reference hull"""
    max_new_segments: int = 8
    """at most this many segments are created from unclaimed volume over a run"""
    resolution_iterations: int = 100
    """exponentiated-gradient steps of the final resolution (segments rebuilding every frame's hull)"""
    resolution_step: float = 3.0
    """step size of those iterations (in log-assignment per unit of coverage residual)"""
    resolution_smoothness: float = 0.1
    """weight of the resolution's smoothness term (neighbouring voxels alike), relative to the coverage term"""
    resolution_fractions: bool = True
    """the resolution rebuilds the frames' inside fractions, each reference voxel carrying its own fraction, where the
    hull stage computed them (``hull.fractions``); false: the bool hulls, every voxel of mass 1"""
    resolution_proximity: float = 0.0
    """weight of the resolution's proximity term: a voxel's cost of going to a segment grows by this much per voxel of
    distance from that segment's core beyond the nearest core's (decides where the motions cannot)"""
    resolution_proximity_margin: float = 4.0
    """voxels: the proximity term's dead zone; a core at most this much farther than the nearest costs nothing"""
    strict_share: float = 0.7
    """a voxel two segments claim goes to those that move it well inside every frame: to at least this share of its
    reference fraction inside (hull fractions; without them: the nearest voxel occupied); 0: no tie-break"""
    placement_distance: float = 0.02
    """metres: a point no cluster took joins the segment whose motions carry it within this RMS distance (0: never)"""
    placement_ratio: float = 2.0
    """... when every other segment's motions leave it at least this many times farther"""
    chunk_bytes: int = 256 * 2**20
    """memory budget (bytes) of the batched voxel-consistency test and of the resolution's splats"""

    def __post_init__(self):
        check_number("segmentation.placement_ratio", self.placement_ratio, minimum=1)
        check_choice("segmentation.refine_motions", self.refine_motions, REFINE_CHOICES)
        check_flag("segmentation.resolution_fractions", self.resolution_fractions)
        check_choice("segmentation.connectivity", self.connectivity, (6, 18, 26))
        for name in ("tolerance_voxels", "min_region_voxels", "max_new_segments", "resolution_iterations",
                     "chunk_bytes"):
            check_number(f"segmentation.{name}", getattr(self, name), integer=True, minimum=0)
        for name in ("seed_radius_voxels", "min_core_consistency", "new_segment_volume", "new_segment_fraction",
                     "resolution_step", "resolution_smoothness", "resolution_proximity",
                     "resolution_proximity_margin", "strict_share", "placement_distance"):
            check_number(f"segmentation.{name}", getattr(self, name), minimum=0)


@dataclass
class Segment:
    """One segment while frames are folded: its points and its motion per folded frame."""

    id: int
    points: tuple[int, ...]
    """indices into the tracks' points (empty: found as unclaimed volume)"""
    motions: dict[int, RigidMotion] = field(default_factory=dict)
    """frame -> frame_k_from_ref ()"""
    scores: dict[int, float] = field(default_factory=dict)
    skipped: set[int] = field(default_factory=set)
    """folded frames whose motion this segment's core rejected"""
    core: torch.Tensor | None = None
    """(V,) bool: the hull voxels at its points (or its origin region), which seed its mask"""
    origin: torch.Tensor | None = None
    """(V,) bool over the reference hull voxels: the unclaimed region a point-less segment was found as"""
    guesses: dict[int, RigidMotion] = field(default_factory=dict)
    """frame -> motion of the segment this one came from (a split or a joined point), a start for its searches"""


@dataclass
class SegmentationState:
    """What the accumulation holds between folds (see ``start``, ``fold_frame``, ``finish``)."""

    grid: VoxelGrid
    reference_frame: int
    ref_hull: torch.Tensor
    """(X, Y, Z) bool"""
    hull_index: torch.Tensor
    """(V, 3) long: indices of the reference hull voxels"""
    hull_points: torch.Tensor
    """(V, 3): their world centres"""
    tracks: Tracks
    segments: list[Segment]
    folded: list[int]
    """frames folded so far, in order (the reference first)"""
    masks: torch.Tensor
    """(S, V) bool candidate masks over the reference hull voxels"""
    next_id: int = 1
    created: int = 0
    consistency: dict = field(default_factory=dict)
    """(segment id, frame, strict) -> (V,) bool cache of the tolerant and the strict consistency tests"""
    hulls: dict = field(default_factory=dict)
    """frame -> hull (X, Y, Z) bool of each folded frame"""
    targets: dict = field(default_factory=dict)
    """frame -> ``tolerance_table`` of that hull"""
    occupancy: dict = field(default_factory=dict)
    """frame -> (X, Y, Z) float fraction of each voxel inside the hull, the motion searches' target, where given"""

    exclusive: torch.Tensor | None = None
    """(S, V) bool: ``masks`` after the tie-break of contested voxels (the labels); None: as ``masks``"""

    @property
    def claims(self) -> torch.Tensor:
        """(V,) how many segments' candidate masks claim each reference hull voxel."""
        return self.masks.sum(0)

    @property
    def label_masks(self) -> torch.Tensor:
        """(S, V) bool: the masks the labels come from (after the tie-break)."""
        return self.masks if self.exclusive is None else self.exclusive


@dataclass(frozen=True)
class Segmentation:
    """The segmented reference frame and every segment's motion (FORMAT.md run outputs)."""

    grid: VoxelGrid
    labels: torch.Tensor
    """(X, Y, Z) int16: -1 outside, 0 unassigned, -2 ambiguous, k segment k"""
    membership: torch.Tensor
    """(S, X, Y, Z) bool candidate masks, in the order of ``segment_ids``"""
    resolved: torch.Tensor
    """(X, Y, Z) int16: every hull voxel's segment from the resolution (-1 outside; see ``_resolve``)"""
    confidence: torch.Tensor
    """(X, Y, Z) float32 in [0, 1]: the margin by which that segment wins"""
    segment_ids: tuple[int, ...]
    segment_points: tuple[tuple[int, ...], ...]
    """(S,) point indices of each segment"""
    motions: RigidMotion
    """batch (S, F): frame_f_from_ref of each segment, every frame of the scene"""
    scores: torch.Tensor
    """(S, F): the overlap score of each motion against its frame's hull (1 at the reference)"""
    skipped: tuple[tuple[int, ...], ...]
    """(S,) frames whose motion was rejected by the segment's own voxels"""
    motion_confidence: torch.Tensor | None = None
    """(S, F) float32 in [0, 1]: how well the evidence supports each motion (``motion_check``); None: not checked"""
    flagged: torch.Tensor | None = None
    """(S, F) bool: motions the evidence could not support (``motion_check``); None: not checked"""
    replaced: torch.Tensor | None = None
    """(S, F) bool: flagged motions replaced by a better supported estimate (``motion_check``)"""

    @property
    def ambiguous_voxels(self) -> int:
        return int((self.labels == AMBIGUOUS).sum())

    @property
    def unassigned_voxels(self) -> int:
        return int((self.labels == UNASSIGNED).sum())

    def voxel_counts(self) -> tuple[int, ...]:
        """Voxels labelled with each segment id (exclusive claims)."""
        return tuple(int((self.labels == i).sum()) for i in self.segment_ids)


def frame_order(frames: int, reference_frame: int) -> list[int]:
    """The order frames are folded in: onwards from the reference, then backwards from it."""
    return [*range(reference_frame + 1, frames), *range(reference_frame - 1, -1, -1)]


def start(ref_hull: torch.Tensor, grid: VoxelGrid, tracks: Tracks, reference_frame: int,
          clusters: tuple[tuple[int, ...], ...], ref_occupancy: torch.Tensor | None = None) -> SegmentationState:
    """The state before any frame is folded: one segment per point cluster, claiming the hull.

    ref_occupancy (X, Y, Z) float, optional: the reference hull's inside fractions
    (``hull.occupancy_fractions``), which the motion searches then score against.
    """
    index = ref_hull.nonzero()
    state = SegmentationState(
        grid=grid, reference_frame=reference_frame, ref_hull=ref_hull, hull_index=index,
        hull_points=grid.index_to_world(index.to(tracks.points.dtype)), tracks=tracks, segments=[],
        folded=[reference_frame], masks=torch.zeros(0, index.shape[0], dtype=torch.bool, device=ref_hull.device),
    )
    if ref_occupancy is not None:
        state.occupancy[reference_frame] = ref_occupancy
    for points in clusters:
        _add_segment(state, points)
    return state


def fold_frame(state: SegmentationState, frame: int, hull: torch.Tensor, clusters: tuple[tuple[int, ...], ...],
               config: SegmentationConfig, motion_config: MotionSearchConfig,
               occupancy: torch.Tensor | None = None) -> SegmentationState:
    """Fold frame ``frame`` (its hull (X, Y, Z) bool and the updated point clusters) into the state.

    occupancy (X, Y, Z) float, optional: the frame's inside fractions, the target of its
    motion searches (more precise than the bool hull, which the voxel tests keep using).

    Splits segments whose cluster split, estimates every segment's motion ref -> frame
    (started from its motion at the previously folded neighbour frame), refines it
    against the segment's own voxels, updates the masks, and turns large unclaimed
    regions into new segments without points.
    """
    state.hulls[frame] = hull
    if occupancy is not None:
        state.occupancy[frame] = occupancy
    state.targets[frame] = tolerance_table(hull, config.tolerance_voxels)
    _follow_splits(state, clusters, config, motion_config)
    state.folded.append(frame)
    for seg in state.segments:
        _estimate(state, seg, frame, config, motion_config)
    _update_masks(state, config)
    _prune_pointless(state, config)
    _discover_segments(state, config, motion_config)
    return state


def finish(state: SegmentationState, frames: int, config: SegmentationConfig) -> Segmentation:
    """Final labels, resolution, and motions for all ``frames`` of the scene.

    A frame not folded (none, unless the caller folded a subset) gets the motion of the
    nearest folded frame.
    """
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


def counts(state: SegmentationState) -> dict:
    """Ambiguous and unassigned voxel counts (of the labels) and the number of segments, now."""
    claims = state.label_masks.sum(0)
    return {"ambiguous_voxels": int((claims >= 2).sum()), "unassigned_voxels": int((claims == 0).sum()),
            "segments": len(state.segments)}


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


# segments ----------------------------------------------------------------------------

def _add_segment(state: SegmentationState, points: tuple[int, ...], origin=None) -> Segment:
    seg = Segment(state.next_id, tuple(points), origin=origin)
    seg.motions[state.reference_frame] = RigidMotion.identity(device=state.ref_hull.device,
                                                              dtype=state.hull_points.dtype)
    seg.scores[state.reference_frame] = 1.0
    state.next_id += 1
    state.segments.append(seg)
    # a segment claims the hull until its first masks are computed; one found as unclaimed volume claims that
    # region only, which its first searches then score
    row = state.ref_hull.new_ones(1, state.masks.shape[1]) if origin is None else origin[None]
    state.masks = torch.cat([state.masks, row])
    state.exclusive = None
    return seg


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
        for k in [k for k in state.consistency if k[0] == seg.id]:
            del state.consistency[k]
    for points in clusters:
        if points in by_points and by_points[points] in keep:
            continue
        seg = _add_segment(state, points)
        before = max(by_points.values(), key=lambda old: len(set(old.points) & set(points)), default=None)
        if before is not None and set(before.points) & set(points):
            seg.guesses = {f: m for f, m in before.motions.items() if f != state.reference_frame}
        for frame in state.folded[1:]:  # a fresh history over the frames folded so far
            _estimate(state, seg, frame, config, motion_config)
    _update_masks(state, config)


def refine_history(state: SegmentationState, config: SegmentationConfig,
                   motion_config: MotionSearchConfig, views: Views | None = None) -> SegmentationState:
    """Refine every folded frame's motion against each segment's final own voxels, then the masks.

    A frame folded early was searched on the hull near the points or on a region still
    shared with a neighbour, and each later fold only adds its own frame: once all frames
    have shrunk the segments to their own voxels, the motions ``refine_motions`` selects
    (segments with fewer than 3 points at "auto") are refined against those voxels,
    each started from itself. With ``views`` (the cameras and every frame's silhouettes)
    the frames with 1 or 2 points are then refined against hulls carved
    ``motion.subvoxel_factor`` times finer around the segment (``refine_subvoxel``).
    Called once, after the last fold.
    """
    if config.refine_motions == "never" or len(state.folded) < 2:
        return state
    changed = False
    for seg in state.segments:  # a loop over segments and frames (~10 x ~10); voxels stay batched
        own = _own_region(state, seg)
        if own is None or own.shape[0] < config.min_region_voxels:
            continue
        for frame in state.folded[1:]:
            motion, score = _refined(state, seg, frame, seg.motions[frame], own, config, motion_config)
            if motion is not None:
                _set_motion(state, seg, frame, motion, score)
                changed = True
        if views is not None and motion_config.subvoxel_factor > 1 and seg.points:
            changed |= _refine_subvoxel(state, seg, own, views, config, motion_config)
    if changed:
        _update_masks(state, config)
    return state


def _estimate(state, seg: Segment, frame: int, config, motion_config) -> None:
    """Motion of ``seg`` ref -> frame, started from its motion at the previously folded neighbour."""
    ref = state.reference_frame
    target = state.occupancy.get(frame, state.hulls[frame])
    ref_hull = state.occupancy.get(ref, state.ref_hull)
    neighbour = frame - 1 if frame > ref else frame + 1
    init = seg.motions.get(neighbour, seg.motions[ref])
    region = _region(state, seg, config, motion_config)
    ref_pts, cur_pts = _points(state, seg, frame)
    inits = [init] + ([seg.guesses[frame]] if frame in seg.guesses else [])
    if not seg.points:
        inits += _neighbour_motions(state, seg, frame)
    motion, score = estimate_motion(ref_pts, cur_pts, region, target, state.grid,
                                    init=RigidMotion.stack(inits), config=motion_config, ref_hull=ref_hull)
    own = _own_region(state, seg)
    if own is not None and own.shape[0] >= config.min_region_voxels:
        refined, refined_score = _refined(state, seg, frame, motion, own, config, motion_config)
        if refined is not None:
            motion, score = refined, refined_score
    _set_motion(state, seg, frame, motion, score)


def _refine_subvoxel(state, seg: Segment, own: torch.Tensor, views: Views, config, motion_config) -> bool:
    """``refine_subvoxel`` of the folded frames that ``refine_motions`` selects and where 1 or 2 of the segment's
    points are present (the others it leaves as they are); whether there were any."""
    ref = state.reference_frame
    frames = [f for f in state.folded[1:] if _refined_here(state, seg, f, config) and 1 <= _present(state, seg, f) <= 2]
    if not frames:
        return False
    F = state.tracks.points.shape[0]
    known = seg.motions[ref]
    motions = RigidMotion.stack([seg.motions.get(f, known) for f in range(F)])
    points = state.tracks.points[:, list(seg.points)]
    refined = refine_subvoxel(own, motions, views, state.grid, ref, motion_config, points[ref], points, frames)
    refined = refined.to(device=known.device, dtype=known.dtype)
    target_of = {f: state.occupancy.get(f, state.hulls[f]) for f in frames}
    ref_hull = state.occupancy.get(ref, state.ref_hull)
    for f in frames:
        _set_motion(state, seg, f, refined[f],
                    score_motion(own, target_of[f], state.grid, refined[f], motion_config, ref_hull))
    return True


def _refined_here(state, seg: Segment, frame: int, config) -> bool:
    """Whether ``refine_motions`` refines the segment's motion at ``frame`` (by its points present there)."""
    return config.refine_motions == "always" or (config.refine_motions == "auto" and _present(state, seg, frame) < 3)


def _present(state, seg: Segment, frame: int) -> int:
    """How many of the segment's points are present both at the reference frame and at ``frame``."""
    ref_pts, cur_pts = _points(state, seg, frame)
    return int((~(torch.isnan(ref_pts).any(-1) | torch.isnan(cur_pts).any(-1))).sum())


def _points(state, seg: Segment, frame: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The segment's points (P, 3) at the reference frame and at ``frame`` (NaN rows: missing)."""
    pts, tr = list(seg.points), state.tracks
    if not pts:
        empty = tr.points.new_zeros(0, 3)
        return empty, empty
    return tr.points[state.reference_frame, pts], tr.points[frame, pts]


def _refined(state, seg: Segment, frame: int, motion: RigidMotion, own: torch.Tensor, config, motion_config):
    """``motion`` refined against the voxels ``own``, with its score; (None, None) where not refined
    (``refine_motions``: "never", or "auto" with 3 or more points present in the frame)."""
    if not _refined_here(state, seg, frame, config):
        return None, None
    ref_pts, cur_pts = _points(state, seg, frame)
    ref = state.reference_frame
    return refine_motion(own, state.occupancy.get(frame, state.hulls[frame]), state.grid, motion,
                         config=motion_config, ref_hull=state.occupancy.get(ref, state.ref_hull),
                         ref_points=ref_pts, cur_points=cur_pts)


def _set_motion(state, seg: Segment, frame: int, motion: RigidMotion, score) -> None:
    seg.motions[frame] = motion
    seg.scores[frame] = float(score)
    for strict in (False, True):  # the consistency rows of the old motion
        state.consistency.pop((seg.id, frame, strict), None)


def _region(state, seg: Segment, config, motion_config) -> torch.Tensor:
    """Reference voxels that score a segment's motions: its own voxels, else the hull near its points."""
    own = _own_region(state, seg)
    if own is not None and own.shape[0] >= config.min_region_voxels:
        return own
    if seg.points:
        pts = state.tracks.points[state.reference_frame, list(seg.points)]
        near = region_near_points(state.hull_points, pts, motion_config.region_radius)
        if int(near.sum()) > 0:
            return state.hull_points[near]
    if seg.origin is not None:
        return state.hull_points[seg.origin]
    warnings.warn(f"segmentation: segment {seg.id} has no voxels of its own, no point on the hull and no origin "
                  "region; its motion is scored against the whole hull", TorchsegWarning, stacklevel=2)
    return state.hull_points


def _own_region(state, seg: Segment) -> torch.Tensor | None:
    """World centres of the voxels only this segment claims, or None before any fold."""
    if len(state.folded) < 2:
        return None
    row = [s.id for s in state.segments].index(seg.id)
    own = state.masks[row] & (state.claims == 1)
    return state.hull_points[own]


def _neighbour_motions(state, seg: Segment, frame: int) -> list[RigidMotion]:
    """Motions at ``frame`` of the segments touching a point-less segment's region (0-point search starts)."""
    if seg.origin is None:
        return []
    vol = torch.zeros(state.grid.shape, dtype=torch.bool, device=seg.origin.device)
    _scatter(vol, state.hull_index, seg.origin)
    near = _dilate(vol, 1)[tuple(state.hull_index.unbind(1))]
    out = []
    touching = (state.masks & near).sum(1)
    for row in touching.argsort(descending=True).tolist():
        other = state.segments[row]
        if other is not seg and touching[row] > 0 and frame in other.motions:
            out.append(other.motions[frame])
    return out[:3]


# masks -------------------------------------------------------------------------------

def _consistent_rows(state, config, strict: bool = False) -> torch.Tensor:
    """(S, T, V) bool: voxel consistency of each segment in each folded frame but the reference.

    strict: the tie-break test (``_lands_well_inside``) instead of the tolerant one.
    """
    frames = state.folded[1:]
    S, V = len(state.segments), state.hull_points.shape[0]
    out = torch.ones(S, len(frames), V, dtype=torch.bool, device=state.ref_hull.device)
    todo = [(s, t) for s in range(S) for t in range(len(frames))
            if (state.segments[s].id, frames[t], strict) not in state.consistency]
    for t, frame in enumerate(frames):
        rows = [s for s, tt in todo if tt == t]
        if rows:
            motions = RigidMotion.stack([state.segments[s].motions[frame] for s in rows])
            if strict:
                inside = _lands_well_inside(state, motions, frame, config)
            else:
                inside = lands_inside(state.hull_points, motions, state.targets[frame], state.grid,
                                      config.tolerance_voxels, config.chunk_bytes)
            for s, row in zip(rows, inside):
                state.consistency[(state.segments[s].id, frame, strict)] = row
        for s in range(S):
            out[s, t] = state.consistency[(state.segments[s].id, frame, strict)]
    return out


def _lands_well_inside(state, motions: RigidMotion, frame: int, config) -> torch.Tensor:
    """(K, V) bool: the reference hull voxels that motions (K,) move well inside the frame's hull.

    With the hull fractions of the reference and the frame: the frame's trilinear fraction
    at the moved centre is at least ``strict_share`` times the voxel's own reference
    fraction (an interior voxel must land 70 % inside at the default, a voxel the surface
    cuts less). Without them: the nearest voxel of the frame's hull is occupied.
    """
    if frame not in state.occupancy or state.reference_frame not in state.occupancy:
        return lands_inside(state.hull_points, motions, state.hulls[frame], state.grid, 0, config.chunk_bytes)
    idx = state.hull_index
    own = state.occupancy[state.reference_frame][idx[:, 0], idx[:, 1], idx[:, 2]].to(state.hull_points.dtype)
    points = state.hull_points
    target = OccupancyTarget.cached(state.occupancy[frame], state.grid.origin, state.grid.voxel_size, points.dtype)
    K, V = motions.batch_shape[0], points.shape[0]
    out = torch.zeros(K, V, dtype=torch.bool, device=own.device)
    step = max(1, config.chunk_bytes // max(1, V * 16 * points.element_size()))  # moved points and samples
    for k0 in range(0, K, step):  # all motions at once unless the budget says otherwise
        moved = motions[k0:k0 + step].to(points.device, points.dtype).apply(points)  # (k, V, 3)
        out[k0:k0 + step] = target.sample(moved.reshape(-1, 3)).reshape(-1, V) >= config.strict_share * own
    return out


def _update_masks(state, config) -> None:
    """Masks from the motion histories: consistent in every accepted frame and connected to the seeds.

    A voxel that several masks hold goes to the segments that also pass the strict test
    (``_lands_well_inside``) in all their accepted frames, when any does.
    """
    S = len(state.segments)
    state.exclusive = None
    if S == 0 or len(state.folded) < 2:
        return
    rows = _consistent_rows(state, config)  # (S, T, V)
    frames = state.folded[1:]
    core = _cores(state, config)  # (S, V) voxels each segment should keep
    core_count = core.sum(1)  # (S,)
    frac = (rows & core[:, None]).sum(-1) / core_count.clamp_min(1)[:, None]  # (S, T) share of the core kept
    accepted = ~((core_count[:, None] > 0) & (frac < config.min_core_consistency))  # (S, T)
    masks = []
    for s, seg in enumerate(state.segments):  # a loop over segments (S ~ 10); voxels stay batched
        seg.skipped = {frames[t] for t in (~accepted[s]).nonzero()[:, 0].tolist()}
        keep = (rows[s] | ~accepted[s, :, None]).all(0)
        masks.append(_connected_to(state, keep, core[s], config))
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
            strict = (_consistent_rows(state, config, strict=True) | ~accepted[:, :, None]).all(1)  # (S, V)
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
    """(V,) bool: the voxels of ``keep`` in connected components that hold a seed voxel."""
    labels, n = _components(state, keep, config.connectivity)
    if n == 0:
        return keep
    hit = labels[seeds & keep]
    if hit.numel() == 0:  # the seeds were all rejected: keep the largest component
        sizes = torch.bincount(labels, minlength=n + 1)
        sizes[0] = 0
        warnings.warn(f"segmentation: no seed voxel of a segment passed the consistency test; kept its largest "
                      f"component ({int(sizes.max())} voxels), which may hold another's", TorchsegWarning, stacklevel=2)
        return labels == sizes.argmax()
    chosen = torch.zeros(n + 1, dtype=torch.bool, device=keep.device)
    chosen[hit] = True
    chosen[0] = False
    return chosen[labels]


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
    sizes = torch.bincount(labels, minlength=n + 1)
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


# resolution --------------------------------------------------------------------------

def _resolve(state, config) -> tuple[torch.Tensor, torch.Tensor]:
    """(V,) the segment index of every reference hull voxel, and (V,) the confidence of it.

    Rigid motions preserve volume: under the right assignment the segments, moved by their
    motions, rebuild every folded frame's hull once over. Each voxel gets a soft assignment
    q (S, V) over the segments allowed to take it (``_allowed``), minimising the convex

        E(q) = 1/(2T) sum_k |D_k(q) - H_k|^2  +  smoothness/2 sum_(u~v) |q_u - q_v|^2
               +  proximity sum_(s,v) q_sv max(0, g_sv - min_s' g_s'v - margin)

    where D_k is the trilinear splat of every voxel, weighted by q, moved by its segments'
    motions to frame k, H_k the frame-k hull, and u~v face neighbours in the hull. A voxel
    given to the wrong segment lands where another segment already is and leaves a hole
    where it belongs, in every frame where the motions differ; near a joint, where both
    motions put it in the same place, the data term is flat and the smoothness term
    extends the decided regions. The proximity term (g: the distance in voxels from a voxel to
    each segment's core, ``_core_distances``) settles what neither decides: where a joint turns
    about a segment's own axis or a symmetric part, the motions put a voxel in the same place
    under either segment in every frame, and it goes to the nearer segment. Minimised by
    exponentiated gradient from the uniform assignment; confidence is the margin of the top
    q over the runner-up.
    """
    S, V = len(state.segments), state.hull_points.shape[0]
    dev = state.ref_hull.device
    if S <= 1:
        return torch.zeros(V, dtype=torch.long, device=dev), torch.full((V,), float(S), device=dev)
    allowed = _allowed(state, config)
    frames = _resolution_frames(state)
    pairs = allowed.nonzero()  # (P, 2): segment, voxel
    seg_of, vox_of = pairs[:, 0], pairs[:, 1]
    log_q = -torch.log(allowed.sum(0).to(state.hull_points.dtype))[vox_of]
    coverage = None
    if frames:
        mass = None
        if config.resolution_fractions and all(f in state.occupancy for f in [state.reference_frame, *frames]):
            # each voxel's share inside the hull is the mass it carries and the mass each frame holds
            hulls = torch.stack([state.occupancy[f] for f in frames])
            idx = state.hull_index
            mass = state.occupancy[state.reference_frame][idx[:, 0], idx[:, 1], idx[:, 2]].to(state.hull_points.dtype)
        else:
            hulls = torch.stack([state.hulls[f] for f in frames])
        motions = RigidMotion.stack([RigidMotion.stack([seg.motions[f] for f in frames]) for seg in state.segments])
        single = (allowed.sum(0) == 1)[vox_of]  # pairs whose weight stays 1
        coverage = CoverageFit(state.hull_points, motions, hulls, state.grid, seg_of, vox_of, config.chunk_bytes,
                               fixed=single, mass=mass)
    neighbours = _face_neighbours(state)
    proximity = None
    if config.resolution_proximity:
        proximity = _proximity(state, config, seg_of, vox_of)
    for _ in range(config.resolution_iterations):
        q = log_q.exp()
        grad = coverage.gradient(q) if coverage is not None else torch.zeros_like(q)
        if proximity is not None:
            grad = grad + proximity
        if config.resolution_smoothness:
            dense = torch.zeros(S, V, dtype=q.dtype, device=dev).index_put_((seg_of, vox_of), q)
            grad += config.resolution_smoothness * _laplacian(dense, neighbours)[seg_of, vox_of]
        log_q = log_q - config.resolution_step * grad
        log_q = log_q - _log_sum_per_voxel(log_q, vox_of, V)
    q = torch.zeros(S, V, dtype=log_q.dtype, device=dev).index_put_((seg_of, vox_of), log_q.exp())
    top = torch.topk(q, k=2, dim=0)
    return top.indices[0], (top.values[0] - top.values[1]).clamp(0, 1)


def _proximity(state, config, seg_of: torch.Tensor, vox_of: torch.Tensor) -> torch.Tensor:
    """(P,) the proximity term's gradient of each (segment, voxel) pair: ``resolution_proximity`` times
    how much farther (voxels) that segment's core is than the nearest allowed core, less the dead zone
    ``resolution_proximity_margin`` (near a joint both cores are about as far: the motions decide there)."""
    V = state.hull_points.shape[0]
    g = _core_distances(state, config)[seg_of, vox_of]  # (P,)
    nearest = torch.full((V,), math.inf, dtype=g.dtype, device=g.device).scatter_reduce(0, vox_of, g, "amin")
    return config.resolution_proximity * (g - nearest[vox_of] - config.resolution_proximity_margin).clamp_min(0)


def _core_distances(state, config, chunk: int = 4096) -> torch.Tensor:
    """(S, V): Euclidean distance (voxels) from every reference hull voxel to each segment's core."""
    core = _cores(state, config)
    pts = state.hull_points
    out = torch.full(core.shape, math.inf, dtype=pts.dtype, device=pts.device)
    for s in range(core.shape[0]):  # a loop over segments (S ~ 10); voxels stay batched
        c = pts[core[s]]
        if c.shape[0]:
            out[s] = torch.cat([torch.cdist(p, c).min(1).values for p in pts.split(chunk)])
    return out.clamp_max(1e3 * state.grid.voxel_size) / state.grid.voxel_size


def _allowed(state, config) -> torch.Tensor:
    """(S, V) bool: the segments a voxel may be resolved to: those whose mask claims it, or,
    for a voxel no mask claims, the segments it lands in the hull with in most folded frames."""
    allowed = state.masks.clone()
    free = state.claims == 0
    if bool(free.any()):
        if len(state.folded) > 1:
            rows = _consistent_rows(state, config)[:, :, free].float().mean(1)  # (S, V free)
            allowed[:, free] = rows >= rows.max(0).values - 1e-6
        else:
            allowed[:, free] = True
    return allowed


def _resolution_frames(state) -> list[int]:
    """The folded frames the resolution fits: those where no segment's motion was rejected (all if none)."""
    frames = state.folded[1:]
    good = [f for f in frames if not any(f in seg.skipped for seg in state.segments)]
    return good or frames


class CoverageFit:
    """The coverage term of the resolution: ``1/(2T) sum_k |D_k - H_k|^2`` and its gradient in q.

    points (V, 3) reference voxel centres; motions (S, T) frame_k_from_ref; hulls (T, X, Y,
    Z) bool on ``grid``; the P assignment pairs give voxel[p] to segment[p]. D_k is the
    trilinear splat (the adjoint of trilinear sampling, voxel centres on the integer
    indices) of every pair's moved point weighted by q (P,); mass splatted beyond the grid
    counts as over-covering, with a residual of 1. The splat corners are computed once and
    kept when they fit ``chunk_bytes``, else recomputed chunk by chunk at each call.

    fixed (P,) bool, optional: pairs whose weight stays 1 (a voxel only one segment may
    take). Their splat is taken off the targets once, so each call splats and gathers only
    the other pairs; their gradient entries are 0.
    """

    PAIR_BYTES = 512  # corner indices, weights and their intermediates per pair

    def __init__(self, points: torch.Tensor, motions: RigidMotion, hulls: torch.Tensor, grid: VoxelGrid,
                 segment: torch.Tensor, voxel: torch.Tensor, chunk_bytes: int = 256 * 2**20,
                 fixed: torch.Tensor | None = None, mass: torch.Tensor | None = None):
        self.points, self.motions, self.grid = points, motions, grid
        self.mass = mass
        self.free = None if fixed is None else (~fixed).nonzero()[:, 0]
        self.cells = hulls[0].numel()
        T = hulls.shape[0]
        # the hull of each frame, with one cell more for everything beyond the grid
        self.targets = torch.cat([hulls.reshape(T, -1), hulls.new_zeros(T, 1)], 1).to(points.dtype)
        self.frames = T
        step = max(1, chunk_bytes // self.PAIR_BYTES)
        if fixed is not None:  # the fixed pairs' coverage, taken off the targets once
            self.segment, self.voxel = segment[fixed], voxel[fixed]
            for t in range(T):
                for c in torch.arange(self.segment.shape[0], device=segment.device).split(step):
                    lin, w = self._corners(t, c)
                    self.targets[t].index_add_(0, lin.reshape(-1), -w.reshape(-1))
            segment, voxel = segment[self.free], voxel[self.free]
        self.segment, self.voxel = segment, voxel
        self.chunks = torch.arange(segment.shape[0], device=segment.device).split(step)
        kept = segment.shape[0] * T * 8 * 2 * (8 + points.element_size()) <= chunk_bytes
        self._kept = [self._compact(t) for t in range(T)] if kept else None

    def _corners(self, t: int, chunk: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        R = self.motions.R[:, t].to(self.points.dtype)
        off = self.motions.t[:, t].to(self.points.dtype)
        lin, w = _splat_corners(self.points, R, off, self.grid, self.segment[chunk], self.voxel[chunk], self.cells)
        return lin, (w if self.mass is None else w * self.mass[self.voxel[chunk]][:, None])

    def _compact(self, t: int):
        """Frame t over only the cells the pairs reach: (target (U,), beyond (U,) bool, [(index, w)] per chunk)."""
        corners = [self._corners(t, c) for c in self.chunks]
        cells, inverse = torch.unique(torch.cat([lin.reshape(-1) for lin, _ in corners]), return_inverse=True)
        sizes = [lin.numel() for lin, _ in corners]
        local = [(i.reshape(-1, 8), w) for i, (_, w) in zip(inverse.split(sizes), corners)]
        return self.targets[t, cells], cells == self.cells, local

    def _whole(self, t: int):
        """Frame t over the whole grid, its corners recomputed chunk by chunk as they are read."""
        beyond = torch.arange(self.cells + 1, device=self.targets.device) == self.cells
        return self.targets[t], beyond, (self._corners(t, c) for c in self.chunks)

    def gradient(self, q: torch.Tensor) -> torch.Tensor:
        """(P,) the gradient of the coverage term at the assignment weights q (P,)."""
        if self.free is not None:
            out = torch.zeros_like(q)
            out[self.free] = self._gradient(q[self.free])
            return out
        return self._gradient(q)

    def _gradient(self, q: torch.Tensor) -> torch.Tensor:
        grad = torch.zeros_like(q)
        for t in range(self.frames):  # a loop over frames; pairs are batched in chunks
            target, beyond, corners = self._kept[t] if self._kept is not None else self._whole(t)
            cover = torch.zeros_like(target)
            for (lin, w), c in zip(corners, self.chunks):
                cover.index_add_(0, lin.reshape(-1), (w * q[c, None]).reshape(-1))
            residual = torch.where(beyond, 1.0, cover - target)
            if self._kept is None:  # the generator is spent: recompute the corners for the gather
                corners = (self._corners(t, c) for c in self.chunks)
            for (lin, w), c in zip(corners, self.chunks):
                grad[c] += (residual[lin] * w).sum(1)
        return grad / self.frames


def _splat_corners(points, R, t, grid: VoxelGrid, segment, voxel, beyond: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(P, 8) flat grid indices (``beyond`` where off the grid) and trilinear weights of moved points."""
    x = (R[segment] @ points[voxel][..., None])[..., 0] + t[segment]
    q = grid.world_to_index(x)
    base = torch.floor(q)
    frac = q - base
    bits = torch.tensor([[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)], device=q.device)
    idx = base.long()[:, None, :] + bits  # (P, 8, 3)
    w = torch.where(bits.bool(), frac[:, None, :], 1 - frac[:, None, :]).prod(-1)
    size = torch.tensor(grid.shape, device=q.device)
    inside = ((idx >= 0) & (idx < size)).all(-1)
    lin = (idx[..., 0] * size[1] + idx[..., 1]) * size[2] + idx[..., 2]
    return torch.where(inside, lin, beyond), w


def _face_neighbours(state) -> torch.Tensor:
    """(V, 6) index of each hull voxel's face neighbour in the hull, -1 where there is none."""
    idx = state.hull_index
    lookup = torch.full(state.grid.shape, -1, dtype=torch.long, device=idx.device)
    lookup[idx[:, 0], idx[:, 1], idx[:, 2]] = torch.arange(idx.shape[0], device=idx.device)
    size = torch.tensor(state.grid.shape, device=idx.device)
    steps = torch.tensor([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], device=idx.device)
    j = idx[:, None, :] + steps  # (V, 6, 3)
    inside = ((j >= 0) & (j < size)).all(-1)
    j = torch.where(inside[..., None], j, 0)
    return torch.where(inside, lookup[j[..., 0], j[..., 1], j[..., 2]], -1)


def _laplacian(q: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
    """(S, V): sum over each voxel's hull neighbours u of q_v - q_u (the gradient of the smoothness term)."""
    has = neighbours >= 0
    around = torch.where(has, q[:, neighbours.clamp_min(0)], 0.0).sum(-1)  # (S, V)
    return has.sum(1) * q - around


def _log_sum_per_voxel(log_q: torch.Tensor, voxel: torch.Tensor, V: int) -> torch.Tensor:
    """(P,) log of the sum of exp(log_q) over each pair's voxel."""
    top = torch.full((V,), -math.inf, dtype=log_q.dtype, device=log_q.device)
    top = top.scatter_reduce(0, voxel, log_q, "amax")
    total = torch.zeros(V, dtype=log_q.dtype, device=log_q.device).index_add_(0, voxel, (log_q - top[voxel]).exp())
    return (top + total.log())[voxel]


# voxel tests -------------------------------------------------------------------------

def tolerance_table(hull: torch.Tensor, tolerance: int) -> torch.Tensor:
    """(X + 1, Y + 1, Z + 1) bool: ``table[floor(q) + 1]`` says whether an occupied voxel centre
    of ``hull`` (X, Y, Z) lies within L-infinity distance < ``tolerance`` voxels of the point q.

    With ``tolerance`` 1 this is "the trilinear sample of the hull is > 0": one of the 8
    voxel centres around q is occupied. ``tolerance`` 0 is exact nearest-voxel lookup
    (then ``table[round(q)]``, no padding).
    """
    if tolerance <= 0:
        return hull
    t = int(tolerance)
    padded = torch.nn.functional.pad(hull.float()[None, None], (t, t) * 3)
    return torch.nn.functional.max_pool3d(padded, 2 * t, 1)[0, 0] > 0


def lands_inside(points: torch.Tensor, motions: RigidMotion, table: torch.Tensor, grid: VoxelGrid,
                 tolerance: int = 0, chunk_bytes: int = 256 * 2**20) -> torch.Tensor:
    """(K, V) bool: whether points (V, 3) moved by motions (K,) land in the hull.

    ``table`` is ``tolerance_table(hull, tolerance)`` of a hull on ``grid``: with tolerance
    0 the nearest voxel must be occupied, else an occupied voxel centre must lie within
    L-infinity distance < tolerance voxels. Beyond the grid is outside.
    """
    shift = 1 if tolerance > 0 else 0
    rounding = torch.floor if tolerance > 0 else nearest_index
    return _gather_moved(table, grid, points, motions, False, rounding, shift, chunk_bytes)


def _gather_moved(table, grid, points, motions, fill, rounding, shift, chunk_bytes) -> torch.Tensor:
    """table[rounding(index of R p + t) + shift] for all K motions and V points, ``fill`` outside."""
    K, V = motions.batch_shape[0], points.shape[0]
    out = torch.full((K, V), fill, dtype=table.dtype, device=points.device)
    if K == 0 or V == 0:
        return out
    size = torch.tensor(table.shape, device=points.device)
    strides = torch.tensor([table.shape[1] * table.shape[2], table.shape[2], 1], device=points.device)
    flat = table.reshape(-1)
    q = grid.world_to_index(points)  # (V, 3) continuous index
    o = grid.origin_tensor(points.device, points.dtype)
    step = max(1, chunk_bytes // (V * 3 * 4 * 3))
    for k0 in range(0, K, step):
        R = motions.R[k0 : k0 + step].to(points.dtype)
        t = motions.t[k0 : k0 + step].to(points.dtype)
        # in index units: q' = R q + (R o + t - o) / voxel_size
        offset = ((R @ o) + t - o) / grid.voxel_size  # (k, 3)
        idx = (rounding(q @ R.transpose(-1, -2) + offset[:, None, :]) + shift).long()  # (k, V, 3)
        ok = ((idx >= 0) & (idx < size)).all(-1)
        lin = (idx.clamp_min(0) * strides).sum(-1).clamp_max(flat.numel() - 1)
        out[k0 : k0 + step] = torch.where(ok, flat[lin], out[k0 : k0 + step])
    return out


def _ball(r: float, device) -> torch.Tensor:
    n = int(math.floor(r + 1e-9))
    ax = torch.arange(-n, n + 1, device=device, dtype=torch.float32)
    d2 = ax[:, None, None] ** 2 + ax[None, :, None] ** 2 + ax[None, None, :] ** 2
    return (d2 <= r * r + 1e-6).float()


def _dilate(mask: torch.Tensor, r: float) -> torch.Tensor:
    """Voxels within Euclidean distance ``r`` (voxels) of ``mask`` (X, Y, Z) bool."""
    if r < 1:
        return mask
    kernel = _ball(r, mask.device)
    n = kernel.shape[0] // 2
    out = torch.nn.functional.conv3d(mask.float()[None, None], kernel[None, None], padding=n)
    return out[0, 0] > 0.5


def _scatter(volume: torch.Tensor, index: torch.Tensor, values: torch.Tensor) -> None:
    volume[index[:, 0], index[:, 1], index[:, 2]] = values.to(volume.dtype)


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
