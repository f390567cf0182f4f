"""Each segment's motion per folded frame: estimated from its neighbour frame's
(``_estimate``), refined against its own voxels, and the whole history refined once after the
last fold (``refine_history``)."""

from __future__ import annotations

import warnings

import torch

from ..errors import TorchsegWarning
from ..frame_order import towards_reference
from ..grid import dilate
from ..hull import Views
from ..motion import RigidMotion, kabsch
from ..motion_search import (
    MotionSearchConfig,
    estimate_motion,
    refine_motion,
    refine_subvoxel,
    region_near_points,
    score_motion,
)
from .config import SegmentationConfig
from .masks import _update_masks
from .state import Segment, SegmentationState, _points, _present, _scatter, _search_target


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
    for seg in state.segments:  # first the closed-form fits, to the points' body positions over every frame
        changed |= _refit_to_body(state, seg, config, motion_config)
    # the own regions are fixed until the masks are updated at the end, and each refinement reads only its own
    # segment's motion: frames outermost, so that each frame's hull is read and prepared once for every segment
    owns = [(seg, own) for seg in state.segments if (own := _own_region_to_score(state, seg, config)) is not None]
    for frame in state.folded[1:]:  # a loop over frames and segments (~10 x ~10); voxels stay batched
        for seg, own in owns:
            motion, score = _refined(state, seg, frame, seg.motions[frame], own, config, motion_config)
            if motion is not None:
                _set_motion(state, seg, frame, motion, score)
                changed = True
    for seg, own in owns:
        if views is not None and motion_config.subvoxel_factor > 1 and seg.points:
            changed |= _refine_subvoxel(state, seg, own, views, config, motion_config)
    if changed:
        _update_masks(state, config)
    return state


#: rounds of ``_refit_to_body`` (body positions, then the fits to them); the second and third change little
BODY_ROUNDS = 3


def _refit_to_body(state, seg: Segment, config, motion_config) -> bool:
    """Redo the closed-form fits of a segment with 3 points or more to its points' body positions: each point's
    position in reference coordinates averaged over the folded frames that saw it (its observation there moved
    back by the frame's motion), a round or three. Whether any frame was refitted.

    Each frame's fit took the points present in it from where they were clicked at the reference frame. Where
    some are missing (occluded, or seen by too few views), the fit rests on the reference clicks of the rest,
    which place the segment less well than all of them do: their noise turns it (a forearm's 3 points, 3 cm
    from its axis with 3-5 mm of noise, 5-8 degrees about its axis). Fitted to the body positions, every
    frame's subset stands in for the whole set (the body carries the pose of all its points at the reference).
    What stays is the error of the reference pose itself, which every frame shares: no other frame sees it
    (with every point in every frame this changes nothing but the averaged shape noise). The reference frame
    keeps the identity; an observation farther than ``inlier_distance`` from its body position (a wrong
    click) is left out of both; a frame refits where 3 such points remain and are not collinear
    (``degenerate_distance``, as ``estimate_motion`` decides), else keeps its motion. Each observation
    weighs by its inverse variance (``Tracks.sigma``, ``_precisions``) in both the body positions and the fits:
    a point seen by two cameras at a narrow angle, several millimetres uncertain, no longer turns the fit as much
    as one seen well."""
    if len(seg.points) < 3 or len(state.folded) < 2:
        return False
    frames = state.folded  # the reference first
    pts = state.tracks.points[frames][:, list(seg.points)].to(torch.float64)  # (T, P, 3)
    present = ~torch.isnan(pts).any(-1)
    observed = torch.nan_to_num(pts)
    motions = RigidMotion.stack([seg.motions[f] for f in frames]).to(dtype=torch.float64)
    refit = torch.zeros(len(frames), dtype=torch.bool, device=pts.device)
    precision = _precisions(state, seg, frames)  # (T, P) 1 / sigma^2 of every observation
    inlier = present
    for _ in range(BODY_ROUNDS):
        local = motions.inverse().apply(observed)  # (T, P, 3): every observation in reference coordinates
        w = inlier.to(pts.dtype) * precision
        body = (local * w[..., None]).sum(0) / w.sum(0).clamp_min(1e-30)[:, None]  # (P, 3)
        inlier = present & ((local - body).norm(dim=-1) <= motion_config.inlier_distance)
        w = inlier.to(pts.dtype)
        centred = (body - (body * w[..., None]).sum(1, keepdim=True) / w.sum(1).clamp_min(1)[:, None, None])
        spread = torch.linalg.svdvals(centred * w[..., None])[:, 1] / w.sum(1).clamp_min(1).sqrt()  # (T,)
        refit = (w.sum(1) >= 3) & (spread >= motion_config.degenerate_distance)
        refit[0] = False  # the reference frame
        if not bool(refit.any()):
            return False
        fit = kabsch(body.expand_as(observed), observed, w * precision)
        motions = RigidMotion(torch.where(refit[:, None, None], fit.R, motions.R),
                              torch.where(refit[:, None], fit.t, motions.t))
    region = _region(state, seg, config, motion_config)
    known = seg.motions[state.reference_frame]
    ref_target = _search_target(state, state.reference_frame)
    for k in refit.nonzero()[:, 0].tolist():  # a loop over frames (~10-300); voxels stay batched
        m = RigidMotion(motions.R[k], motions.t[k]).to(device=known.device, dtype=known.dtype)
        f = frames[k]
        _set_motion(state, seg, f, m, score_motion(region, _search_target(state, f), state.grid, m, motion_config,
                                                   ref_target))
    return True


def _precisions(state, seg: Segment, frames: list[int]) -> torch.Tensor:
    """(T, P) float64: the inverse variance 1 / sigma^2 of each of the segment's points in each of ``frames``
    (``Tracks.sigma``, its 3-D standard deviation along the worst direction), relative to their median (so that
    the weights are near 1); 1 where unknown (a track given without its uncertainty)."""
    sigma = state.tracks.sigma[frames][:, list(seg.points)].to(torch.float64)
    known = torch.isfinite(sigma) & (sigma > 0)
    if not bool(known.any()):
        return known.new_ones(sigma.shape, dtype=torch.float64)
    typical = sigma[known].median()
    return torch.where(known, (typical / sigma.clamp_min(1e-12)).square(), 1.0)


def _estimate(state, seg: Segment, frame: int, config, motion_config) -> None:
    """Motion of ``seg`` ref -> frame, started from its motion at the previously folded neighbour."""
    ref = state.reference_frame
    neighbour = towards_reference(frame, ref)
    init = seg.motions.get(neighbour, seg.motions[ref])
    region = _region(state, seg, config, motion_config)
    ref_pts, cur_pts = _points(state, seg, frame)
    inits = [init] + ([seg.guesses[frame]] if frame in seg.guesses else [])
    if not seg.points:
        inits += _neighbour_motions(state, seg, frame)
    motion, score = estimate_motion(ref_pts, cur_pts, region, _search_target(state, frame), state.grid,
                                    init=RigidMotion.stack(inits), config=motion_config,
                                    ref_hull=_search_target(state, ref))
    own = _own_region_to_score(state, seg, config)
    if own is not None:
        refined, refined_score = _refined(state, seg, frame, motion, own, config, motion_config)
        if refined is not None:
            motion, score = refined, refined_score
    _set_motion(state, seg, frame, motion, score)


#: a split-off segment keeps the motion of the segment it came from in a folded frame where its points moved with
#: that motion to within this many voxels (its clicks' noise is far less than a voxel at the presets' scale)
FOLLOW_VOXELS = 0.5


def _estimate_or_follow(state, seg: Segment, frame: int, config, motion_config) -> bool:
    """``_estimate``, except in a frame where the segment's 1 or 2 present points both moved with its guess (the
    motion of the segment it split from) to within ``FOLLOW_VOXELS``: there the guess is kept and scored, without
    the axis or point search. Whether it was kept. (With 3 points or more the closed-form fit to its own points is
    made as before: the parent's, fitted to the other piece's points too, can be off by up to ``FOLLOW_VOXELS``.)

    A cluster splits once its points' distances have changed past their noise, which on slow motion comes many
    folds after the pieces began to part: in the frames before, the parent's motion, fitted to all its points, is
    the pieces' own, and searching each piece afresh in every folded frame made a late split cost a search per
    frame (63 s for one split at fold 127 of the 300-frame humanoid)."""
    guess = seg.guesses.get(frame)
    ref_pts, cur_pts = _points(state, seg, frame)
    present = ~(torch.isnan(ref_pts).any(-1) | torch.isnan(cur_pts).any(-1))
    follows = guess is not None and 1 <= int(present.sum()) <= 2  # 3 points or more: its own closed-form fit
    if follows:
        guess = guess.to(device=ref_pts.device, dtype=ref_pts.dtype)
        off = guess.apply(ref_pts[present]) - cur_pts[present]
        follows = float(off.norm(dim=-1).max()) <= FOLLOW_VOXELS * state.grid.voxel_size
    if not follows:
        _estimate(state, seg, frame, config, motion_config)
        return False
    region = _region(state, seg, config, motion_config)
    score = score_motion(region, _search_target(state, frame), state.grid, guess, motion_config,
                         _search_target(state, state.reference_frame))
    _set_motion(state, seg, frame, guess, score)
    return True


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
    ref_hull = _search_target(state, ref)
    for f in frames:
        _set_motion(state, seg, f, refined[f],
                    score_motion(own, _search_target(state, f), state.grid, refined[f], motion_config, ref_hull))
    return True


def _refined_here(state, seg: Segment, frame: int, config) -> bool:
    """Whether ``refine_motions`` refines the segment's motion at ``frame`` (by its points present there)."""
    return config.refine_motions == "always" or (config.refine_motions == "auto" and _present(state, seg, frame) < 3)


def _refined(state, seg: Segment, frame: int, motion: RigidMotion, own: torch.Tensor, config, motion_config):
    """``motion`` refined against the voxels ``own``, with its score; (None, None) where not refined
    (``refine_motions``: "never", or "auto" with 3 or more points present in the frame)."""
    if not _refined_here(state, seg, frame, config):
        return None, None
    ref_pts, cur_pts = _points(state, seg, frame)
    return refine_motion(own, _search_target(state, frame), state.grid, motion, config=motion_config,
                         ref_hull=_search_target(state, state.reference_frame), ref_points=ref_pts, cur_points=cur_pts)


def _set_motion(state, seg: Segment, frame: int, motion: RigidMotion, score) -> None:
    seg.motions[frame] = motion
    seg.scores[frame] = float(score)
    for strict in (False, True):  # the consistency rows of the old motion
        state.consistency.pop((seg.id, frame, strict), None)


def _region(state, seg: Segment, config, motion_config) -> torch.Tensor:
    """Reference voxels that score a segment's motions: its own voxels, else the hull near its points."""
    own = _own_region_to_score(state, seg, config)
    if own is not None:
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


def _own_region_to_score(state, seg: Segment, config) -> torch.Tensor | None:
    """``_own_region`` where it holds enough voxels (``min_region_voxels``) to score the motions, else None."""
    own = _own_region(state, seg)
    return own if own is not None and own.shape[0] >= config.min_region_voxels else None


def _neighbour_motions(state, seg: Segment, frame: int) -> list[RigidMotion]:
    """Motions at ``frame`` of the segments touching a point-less segment's region (0-point search starts)."""
    if seg.origin is None:
        return []
    vol = torch.zeros(state.grid.shape, dtype=torch.bool, device=seg.origin.device)
    _scatter(vol, state.hull_index, seg.origin)
    near = dilate(vol, 1, ball=True)[tuple(state.hull_index.unbind(1))]
    out = []
    touching = (state.masks & near).sum(1)
    for row in touching.argsort(descending=True).tolist():
        other = state.segments[row]
        if other is not seg and touching[row] > 0 and frame in other.motions:
            out.append(other.motions[frame])
    return out[:3]
