"""Volume segmentation of the reference frame by region tracking over the sequence.

For every segment and folded frame k, each reference hull voxel moved by the segment's
motion ``frame_k_from_ref`` must land inside the frame-k hull dilated by
``tolerance_voxels`` (the discretisation margin). A segment's candidate mask is the set
of hull voxels consistent in every folded frame (frames where the segment's own core is
mostly inconsistent are taken as a failed motion estimate and skipped, so one bad frame
cannot erase a segment), restricted to the connected components that hold the segment's
seeds (the voxels at its observation points). Masks only shrink as frames accrue, so the
region claimed by two segments near a joint shrinks. Labels (FORMAT.md): -1 outside the
hull, 0 unassigned, -2 ambiguous, k >= 1 segment k.

The state is kept per segment as its motion history; masks are recomputed from that
history after each fold, from per-(segment, frame) consistency rows that are cached,
so a cluster that splits or a segment found later (from unclaimed volume, with no
observation points) joins the accumulation with its full history.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from .errors import ConfigError
from .grid import VoxelGrid
from .labelling import connected_components
from .motion import RigidMotion
from .motion_search import MotionSearchConfig, estimate_motion, refine_motion, region_near_points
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
    chunk_bytes: int = 256 * 2**20
    """memory budget (bytes) of the batched voxel-consistency test"""

    def __post_init__(self):
        if self.refine_motions not in REFINE_CHOICES:
            raise ConfigError(f"segmentation.refine_motions: expected one of {REFINE_CHOICES}, "
                              f"got {self.refine_motions!r}")
        if self.connectivity not in (6, 18, 26):
            raise ConfigError(f"segmentation.connectivity: expected one of (6, 18, 26), got {self.connectivity!r}")
        for name in ("tolerance_voxels", "min_region_voxels", "max_new_segments", "chunk_bytes"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ConfigError(f"segmentation.{name}: expected an integer >= 0, got {v!r}")
        for name in ("seed_radius_voxels", "min_core_consistency", "new_segment_volume", "new_segment_fraction"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v >= 0 and math.isfinite(v)):
                raise ConfigError(f"segmentation.{name}: expected a finite number >= 0, got {v!r}")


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
    """(segment id, frame) -> (V,) bool cache"""
    hulls: dict = field(default_factory=dict)
    """frame -> hull (X, Y, Z) bool of each folded frame"""
    targets: dict = field(default_factory=dict)
    """frame -> ``tolerance_table`` of that hull"""

    @property
    def claims(self) -> torch.Tensor:
        """(V,) how many segments claim each reference hull voxel."""
        return self.masks.sum(0)


@dataclass(frozen=True)
class Segmentation:
    """The segmented reference frame and every segment's motion (FORMAT.md run outputs)."""

    grid: VoxelGrid
    labels: torch.Tensor
    """(X, Y, Z) int16: -1 outside, 0 unassigned, -2 ambiguous, k segment k"""
    membership: torch.Tensor
    """(S, X, Y, Z) bool candidate masks, in the order of ``segment_ids``"""
    resolved: torch.Tensor
    """(X, Y, Z) int16: every hull voxel's most consistent segment (-1 outside)"""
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
          clusters: tuple[tuple[int, ...], ...]) -> SegmentationState:
    """The state before any frame is folded: one segment per point cluster, claiming the hull."""
    index = ref_hull.nonzero()
    state = SegmentationState(
        grid=grid, reference_frame=reference_frame, ref_hull=ref_hull, hull_index=index,
        hull_points=grid.index_to_world(index.to(tracks.points.dtype)), tracks=tracks, segments=[],
        folded=[reference_frame], masks=torch.zeros(0, index.shape[0], dtype=torch.bool, device=ref_hull.device),
    )
    for points in clusters:
        _add_segment(state, points)
    return state


def fold_frame(state: SegmentationState, frame: int, hull: torch.Tensor, clusters: tuple[tuple[int, ...], ...],
               config: SegmentationConfig, motion_config: MotionSearchConfig) -> SegmentationState:
    """Fold frame ``frame`` (its hull (X, Y, Z) bool and the updated point clusters) into the state.

    Splits segments whose cluster split, estimates every segment's motion ref -> frame
    (started from its motion at the previously folded neighbour frame), refines it
    against the segment's own voxels, updates the masks, and turns large unclaimed
    regions into new segments without points.
    """
    state.hulls[frame] = hull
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
    claims = state.claims
    ids = torch.tensor([s.id for s in state.segments], dtype=torch.int16, device=dev)
    vox_label = torch.full((claims.shape[0],), UNASSIGNED, dtype=torch.int16, device=dev)
    if S:
        owner = state.masks.to(torch.int8).argmax(0)
        vox_label = torch.where(claims == 1, ids[owner], vox_label)
    vox_label = torch.where(claims >= 2, torch.full_like(vox_label, AMBIGUOUS), vox_label)
    _scatter(labels, state.hull_index, vox_label)
    membership = torch.zeros(S, X, Y, Z, dtype=torch.bool, device=dev)
    if S:
        idx = state.hull_index
        membership[:, idx[:, 0], idx[:, 1], idx[:, 2]] = state.masks
    resolved, confidence = _resolve(state, vox_label, ids, config)
    resolved_grid = torch.full(grid.shape, OUTSIDE, dtype=torch.int16, device=dev)
    _scatter(resolved_grid, state.hull_index, resolved)
    confidence_grid = torch.zeros(grid.shape, dtype=torch.float32, device=dev)
    _scatter(confidence_grid, state.hull_index, confidence.float())
    motions, scores = _all_frames(state, F)
    return Segmentation(
        grid=grid, labels=labels, membership=membership, resolved=resolved_grid, confidence=confidence_grid,
        segment_ids=tuple(s.id for s in state.segments), segment_points=tuple(s.points for s in state.segments),
        motions=motions, scores=scores, skipped=tuple(tuple(sorted(s.skipped)) for s in state.segments),
    )


def counts(state: SegmentationState) -> dict:
    """Ambiguous and unassigned voxel counts and the number of segments, now."""
    claims = state.claims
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
    state.masks = torch.cat([state.masks, state.ref_hull.new_ones(1, state.masks.shape[1])])
    return seg


def _follow_splits(state, clusters, config, motion_config) -> None:
    """Make one segment per cluster: a split cluster's parts are new segments with a fresh history."""
    by_points = {seg.points: seg for seg in state.segments if seg.points}
    wanted = set(clusters)
    if wanted == set(by_points):
        return
    keep = [seg for seg in state.segments if not seg.points or seg.points in wanted]
    removed = [seg for seg in state.segments if seg.points and seg.points not in wanted]
    rows = [i for i, seg in enumerate(state.segments) if seg in keep]
    state.segments = keep
    state.masks = state.masks[rows]
    for seg in removed:
        for k in [k for k in state.consistency if k[0] == seg.id]:
            del state.consistency[k]
    for points in clusters:
        if points in by_points and by_points[points] in keep:
            continue
        seg = _add_segment(state, points)
        for frame in state.folded[1:]:  # a fresh history over the frames folded so far
            _estimate(state, seg, frame, config, motion_config)
    _update_masks(state, config)


def _estimate(state, seg: Segment, frame: int, config, motion_config) -> None:
    """Motion of ``seg`` ref -> frame, started from its motion at the previously folded neighbour."""
    ref = state.reference_frame
    target = state.hulls[frame]
    neighbour = frame - 1 if frame > ref else frame + 1
    init = seg.motions.get(neighbour, seg.motions[ref])
    region = _region(state, seg, config, motion_config)
    pts = list(seg.points)
    tr = state.tracks
    ref_pts = tr.points[ref, pts] if pts else tr.points.new_zeros(0, 3)
    cur_pts = tr.points[frame, pts] if pts else tr.points.new_zeros(0, 3)
    inits = [init]
    if not pts:
        inits += _neighbour_motions(state, seg, frame)
    motion, score = estimate_motion(ref_pts, cur_pts, region, target, state.grid,
                                    init=RigidMotion.stack(inits), config=motion_config, ref_hull=state.ref_hull)
    present = int((~(torch.isnan(ref_pts).any(-1) | torch.isnan(cur_pts).any(-1))).sum()) if pts else 0
    if config.refine_motions == "always" or (config.refine_motions == "auto" and present < 3):
        own = _own_region(state, seg)
        if own is not None and own.shape[0] >= config.min_region_voxels:
            motion, score = refine_motion(own, target, state.grid, motion, config=motion_config,
                                          ref_hull=state.ref_hull, ref_points=ref_pts, cur_points=cur_pts)
    seg.motions[frame] = motion
    seg.scores[frame] = float(score)
    state.consistency.pop((seg.id, frame), None)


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

def _consistent_rows(state, config) -> torch.Tensor:
    """(S, T, V) bool: voxel consistency of each segment in each folded frame but the reference."""
    frames = state.folded[1:]
    S, V = len(state.segments), state.hull_points.shape[0]
    out = torch.ones(S, len(frames), V, dtype=torch.bool, device=state.ref_hull.device)
    todo = [(s, t) for s in range(S) for t in range(len(frames))
            if (state.segments[s].id, frames[t]) not in state.consistency]
    for t, frame in enumerate(frames):
        rows = [s for s, tt in todo if tt == t]
        if rows:
            motions = RigidMotion.stack([state.segments[s].motions[frame] for s in rows])
            inside = lands_inside(state.hull_points, motions, state.targets[frame], state.grid,
                                  config.tolerance_voxels, config.chunk_bytes)
            for s, row in zip(rows, inside):
                state.consistency[(state.segments[s].id, frame)] = row
        for s in range(S):
            out[s, t] = state.consistency[(state.segments[s].id, frame)]
    return out


def _update_masks(state, config) -> None:
    """Masks from the motion histories: consistent in every accepted frame and connected to the seeds."""
    S = len(state.segments)
    if S == 0 or len(state.folded) < 2:
        return
    rows = _consistent_rows(state, config)  # (S, T, V)
    frames = state.folded[1:]
    core = _cores(state, config)  # (S, V) voxels each segment should keep
    masks = []
    for s, seg in enumerate(state.segments):  # a loop over segments (S ~ 10); voxels stay batched
        core_count = int(core[s].sum())
        keep = torch.ones_like(core[s])
        seg.skipped = set()
        for t, frame in enumerate(frames):
            frac = float((rows[s, t] & core[s]).sum()) / max(core_count, 1)
            if core_count and frac < config.min_core_consistency:
                seg.skipped.add(frame)
                continue
            keep &= rows[s, t]
        masks.append(_connected_to(state, keep, core[s], config))
    state.masks = torch.stack(masks)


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
    _update_masks(state, config)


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

def _resolve(state, vox_label, ids, config) -> tuple[torch.Tensor, torch.Tensor]:
    """Every hull voxel's most consistent segment and the margin it wins by.

    Consistency = the fraction of the segment's accepted folded frames in which the voxel,
    moved by the segment's motion, lands in the hull, plus 1 where the segment's mask
    claims it (the masks add connectivity to the seeds). Ties, as near a joint where
    two segments explain a voxel in every frame, go to the segment whose exclusive voxels
    are nearest. Confidence: the consistency margin over the runner-up, or for a tie the
    relative distance margin ``(d2 - d1) / (d2 + d1)``.
    """
    S, V = len(state.segments), vox_label.shape[0]
    dev = vox_label.device
    if S == 0:
        return torch.full((V,), OUTSIDE, dtype=torch.int16, device=dev), torch.zeros(V, device=dev)
    frames = state.folded[1:]
    score = state.masks.float()
    if frames:
        rows = _consistent_rows(state, config).float()  # (S, T, V)
        accepted = torch.tensor([[f not in seg.skipped for f in frames] for seg in state.segments],
                                device=dev, dtype=rows.dtype)  # (S, T)
        score = score + (rows * accepted[..., None]).sum(1) / accepted.sum(1, keepdim=True).clamp_min(1)
    tied = score >= score.max(0).values - 1e-6  # (S, V)
    distance = torch.where(tied, _distance_to_own(state), torch.full_like(score, math.inf))
    resolved = ids[distance.argmin(0)]
    if S == 1:
        return resolved, torch.ones(V, device=dev)
    top = torch.topk(score, k=2, dim=0).values
    margin = (top[0] - top[1]).clamp(0, 1)
    d = torch.sort(distance, dim=0).values
    near = torch.where(torch.isfinite(d[1]), (d[1] - d[0]) / (d[1] + d[0]).clamp_min(1e-9), torch.ones_like(d[0]))
    return resolved, torch.where(margin > 0, margin, near).clamp(0, 1)


def _distance_to_own(state) -> torch.Tensor:
    """(S, V) distance (m) of every hull voxel to the voxels each segment claims alone (inf if none)."""
    S, V = len(state.segments), state.hull_points.shape[0]
    own = state.masks & (state.claims == 1)
    out = torch.full((S, V), math.inf, device=state.ref_hull.device, dtype=state.hull_points.dtype)
    out[own] = 0.0
    # the nearest own voxel of an outside voxel is on the own region's surface: only those are sources
    vol = torch.zeros(S, *state.grid.shape, device=own.device)
    idx = state.hull_index
    vol[:, idx[:, 0], idx[:, 1], idx[:, 2]] = own.float()
    interior = -torch.nn.functional.max_pool3d(-vol[:, None], 3, 1, 1)[:, 0] > 0
    surface = own & ~interior[:, idx[:, 0], idx[:, 1], idx[:, 2]]
    for s in range(S):  # a loop over segments; points are batched in chunks
        src = state.hull_points[surface[s]]
        need = ~own[s]
        if src.shape[0] == 0 or not bool(need.any()):
            continue
        step = max(1, (64 * 2**20) // (4 * src.shape[0]))
        d = torch.cat([torch.cdist(chunk, src).min(1).values for chunk in state.hull_points[need].split(step)])
        out[s, need] = d
    return out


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
    rounding = torch.floor if tolerance > 0 else torch.round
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


def _all_frames(state, F: int) -> tuple[RigidMotion, torch.Tensor]:
    """Motions (S, F) and their scores (S, F); a frame not folded takes the nearest folded frame's."""
    folded = sorted(state.folded)
    nearest = [min(folded, key=lambda g: (abs(g - f), g)) for f in range(F)]
    motions = RigidMotion.stack([RigidMotion.stack([seg.motions[g] for g in nearest]) for seg in state.segments])
    scores = torch.tensor([[seg.scores[g] for g in nearest] for seg in state.segments], dtype=torch.float32)
    return motions, scores.reshape(len(state.segments), F)
