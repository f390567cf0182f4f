"""Per-frame motion confidence: every segment's motion in every frame checked against all the evidence.

A post-pass after ``segmentation.finish``: the segmentation's motions (S, F) are weighed by
three pieces of evidence, each measured against the segment's *own* distribution over the
frames, as a robust z = (x - median) / max(1.4826 MAD, floor), so that one rule holds for
any capture (the floors are what one voxel of motion error does, not a constant of a preset):

- **volume**: the share of the segment's own reference voxels (``resolved``) that the motion
  moves out of frame f's hull (nearest voxel); floor: the share a one-voxel shift moves out
  of the reference hull (about the segment's surface share);
- **points** (segments with points): the median distance (m) of the segment's tracked points
  from where the motion takes their reference positions; floor: one voxel;
- **time**: how far the motion is from what the nearest unflagged frames predict (the line
  through the frames either side, or through two frames on one side: rotation by geodesic,
  the segment's centroid linearly), the closest prediction counting, in units of the
  segment's typical step between frames (rotation, and translation of its centroid; floors:
  a voxel at the segment's radius, and a voxel).

With ``c(z) = exp(-max(z, 0)^2 / (2 spread^2))`` and ``b`` the data's z (volume and points
together, ``hypot``), a motion's confidence is ``c(b) * (1 - (1 - c(z_time)) * c(b_alt - b))``:
a step the neighbours do not predict costs confidence only when the best supported prediction
``b_alt`` explains the data about as well (a true fast motion is what the hull and the points
say it is; a limb turned 178° about its one tracked point is hardly told apart by them, and is flagged).
A motion below ``threshold`` is flagged and, with ``replace``, takes the best supported of:
the line through the nearest unflagged frames (interpolated between them, or extrapolated
from two on one side), either nearest unflagged frame's motion, or the original, each scored
by the same confidence in one batched evaluation. Flags grow until stable (a flagged frame is
no longer a neighbour that predicts). The reference frame (identity by definition) is never
flagged. Every flagged frame is said in a ``TorchsegWarning``, one per segment.

**Undetermined** motions (``undetermined_deg``): a motion can be as well supported as its
neighbours and still not pinned down, when the evidence does not change if it turns: a
near-cylinder turned about its own axis, a small plate held by one point. Every kept motion is
turned by ``undetermined_deg`` about the segment's principal axes through its points seen in that
frame (and about the line that best fits them where two or more are seen: points along a line, a finger's
clicks, do not see a turn about it), both ways; where the best of these
turns is worse by less than one robust standard deviation of the segment's own evidence (its
spread over the frames, without the floors above), the motion is marked ``undetermined``: its
rotation is known no better than that. Nothing is replaced (there is nothing better supported),
and one warning per segment lists those frames. Measured at 1 cm: every frame of ``arm_hand``'s
hand (a 3 cm plate with one point, 6.4° off at worst), 31 of the humanoid's 110 motions (the
forearms about their axes, the one 5.8° off among them), none on ``arm`` and ``chain``.

**Spins completed** (``complete_spin``): where an undetermined segment sees no point in that frame,
its turn about its own long axis is whatever the volume search ended on; it takes instead the turn
that leaves it least turned against the determined neighbour it touches most (exact behind a hinge
across the segment), kept where the volume evidence stays within one robust standard deviation
(``_complete_spins``). The motion stays marked undetermined; one warning per segment.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass

import torch

from .errors import ShapeError, TorchsegWarning, check_flag, check_number, check_shape
from .grid import VoxelGrid
from .motion import RigidMotion, axis_angle_to_matrix, matrix_to_axis_angle, rotation_angle
from .segmentation import Segmentation
from .triangulation import Tracks

#: Candidate slots: the original, the three predictions (interpolated, from the left, from the right),
#: and the two nearest unflagged frames' own motions.
ORIGINAL, INTERPOLATED, FROM_LEFT, FROM_RIGHT, LEFT, RIGHT = range(6)
PREDICTIONS = (INTERPOLATED, FROM_LEFT, FROM_RIGHT)
#: the least spread (m) of the points' median distance the determinacy test assumes (noise-free clicks have none)
POINT_FLOOR_M = 1e-5
#: 1.4826 MAD is the standard deviation of a normal distribution
MAD_TO_SIGMA = 1.4826


@dataclass(frozen=True)
class MotionCheckConfig:
    """Per-frame confidence of every segment's motion, and what is done with a frame the evidence cannot support."""

    enabled: bool = True
    """check every motion against the evidence (false: no confidence is computed, nothing is flagged)"""
    threshold: float = 0.5
    """a motion whose confidence (in [0, 1]) is below this is flagged"""
    spread: float = 3.0
    """robust standard deviations (of the segment's own evidence over its frames) at which one piece of evidence's
    confidence has fallen to exp(-1/2)"""
    replace: bool = True
    """a flagged motion is replaced by the best supported of the interpolation between the nearest unflagged frames,
    their own motions and the original (false: flagged only)"""
    undetermined_deg: float = 5.0
    """a motion whose evidence tells it from one turned this many degrees (about the segment's principal axes,
    through its points) by less than one robust standard deviation is marked undetermined (0: not tested)"""
    complete_spin: bool = True
    """an undetermined motion of a segment that sees no point in that frame takes the turn about its long axis that
    leaves it least turned against its most touching determined neighbour, where its volume evidence stays within
    one robust standard deviation (false: left as the search found it)"""
    max_voxels: int = 4096
    """the volume evidence samples at most this many of a segment's own reference voxels (evenly)"""
    chunk_bytes: int = 256 * 2**20
    """memory budget (bytes) of the batched evaluation of the candidate motions"""

    def __post_init__(self):
        for name in ("enabled", "replace", "complete_spin"):
            check_flag(f"motion_check.{name}", getattr(self, name))
        check_number("motion_check.threshold", self.threshold, minimum=0, maximum=1)
        check_number("motion_check.spread", self.spread, above=0)
        check_number("motion_check.undetermined_deg", self.undetermined_deg, minimum=0, maximum=90)
        check_number("motion_check.max_voxels", self.max_voxels, integer=True, minimum=1)
        check_number("motion_check.chunk_bytes", self.chunk_bytes, integer=True, minimum=1)


@dataclass(frozen=True)
class Evidence:
    """What the check measured, per segment s and frame f (for reports and benchmarks)."""

    volume_z: torch.Tensor
    """(S, F) robust z of the share of own voxels moved out of the hull (0 where not measured)"""
    points_z: torch.Tensor
    """(S, F) robust z of the points' median distance (0 where no point is seen)"""
    time_z: torch.Tensor
    """(S, F) the deviation from the closest prediction of the nearest unflagged frames, in typical steps"""
    confidence: torch.Tensor
    """(S, F) of the original motions, before any replacement (of a flagged one: when it was flagged)"""


def check_motions(seg: Segmentation, hulls, grid: VoxelGrid, tracks: Tracks, reference_frame: int,
                  config: MotionCheckConfig | None = None) -> tuple[Segmentation, Evidence]:
    """Confidence (S, F) of every segment's motion, flags, and the flagged motions replaced.

    seg: the segmentation (motions (S, F) frame_f_from_ref, ``resolved`` labels on ``grid``,
    ``segment_points``); hulls: frame f -> (X, Y, Z) bool on ``grid`` (an (F, X, Y, Z) tensor or the
    pipeline's ``FrameStore``, decoded a frame at a time); tracks: points (F, N, 3), NaN
    where unseen. Returns the segmentation with ``motion_confidence`` (S, F) float32 in [0, 1]
    (of the motion it now holds), ``flagged`` (S, F) bool, ``replaced`` (S, F) bool, the
    replaced motions and their ``scores`` (the share of the segment's own voxels they keep
    inside the frame's hull), and the evidence of the original motions (the z's of the last
    round, with the flagged frames no longer predicting). Warns (``TorchsegWarning``) once per
    segment with flagged frames, with the frames and the original's confidence.
    """
    config = config or MotionCheckConfig()
    S, F = seg.motions.batch_shape
    if len(hulls) != F or (F and tuple(hulls[0].shape) != grid.shape):
        got = f"{len(hulls)} frames" + (f" of shape {tuple(hulls[0].shape)}" if len(hulls) else "")
        raise ShapeError(f"hulls: expected {F} frames of shape {grid.shape}, got {got}")
    check_shape("tracks.points", tracks.points, (F, None, 3))
    if not 0 <= reference_frame < max(F, 1):
        raise ShapeError(f"reference_frame: expected 0 <= reference_frame < {F}, got {reference_frame}")
    dev = seg.resolved.device
    if S == 0 or F == 0:
        empty = torch.zeros(S, F, device=dev)
        return (dataclasses.replace(seg, motion_confidence=empty + 1, flagged=empty.bool(), replaced=empty.bool(),
                                    undetermined=empty.bool()),
                Evidence(empty, empty, empty, empty + 1))
    motions = seg.motions.to(dev, torch.float64)
    own, own_mask = _own_voxels(seg, grid, config.max_voxels)  # (S, V, 3), (S, V)
    ref_pts, pts, pts_mask = _segment_tracks(seg, tracks, reference_frame)  # (S, P, 3), (S, F, P, 3), (S, F, P)
    centre = _masked_mean(own, own_mask)  # (S, 3)
    radius = _masked_mean(((own - centre[:, None]) ** 2).sum(-1, keepdim=True), own_mask).squeeze(-1).sqrt()
    h = grid.voxel_size
    ctx = _Context(hulls, grid, own, own_mask, ref_pts, pts, pts_mask, centre, reference_frame, config.chunk_bytes)

    # the segment's own distributions over its frames, from the original motions
    not_ref = torch.ones(F, dtype=torch.bool, device=dev)
    not_ref[reference_frame] = False
    out0, dist0 = ctx.evaluate(motions[:, :, None])  # (S, F, 1) each
    unit = ctx.shift_unit()  # (S,) share moved out by one voxel
    vol_stats = _robust(out0[..., 0], not_ref, unit)
    pts_stats = _robust(dist0[..., 0], not_ref, torch.full((S,), h, dtype=torch.float64, device=dev))
    step_rot, step_trans = _steps(motions, centre)  # (S, F - 1)
    # a single frame has no step: the floors stand alone
    rot_scale = torch.maximum(_nanmedian(step_rot).nan_to_num(0.0), h / radius.clamp_min(h))  # (S,)
    trans_scale = torch.maximum(_nanmedian(step_trans).nan_to_num(0.0), torch.full_like(rot_scale, h))
    scales = (vol_stats, pts_stats, rot_scale, trans_scale)

    flagged = torch.zeros(S, F, dtype=torch.bool, device=dev)
    when_flagged = torch.ones(S, F, dtype=torch.float64, device=dev)  # the original's confidence as it was flagged
    while True:  # flags only grow: at most F rounds, one or two in practice
        cand, valid = _candidates(motions, centre, ~flagged, reference_frame)  # (S, F, 6), (S, F, 6)
        conf, share, zs = _confidence(ctx, cand, valid, scales, config.spread)
        new = ~flagged & (conf[..., ORIGINAL] < config.threshold) & not_ref
        if not bool(new.any()):
            break
        when_flagged = torch.where(new, conf[..., ORIGINAL], when_flagged)
        flagged |= new
    original = torch.where(flagged, when_flagged, conf[..., ORIGINAL])

    chosen = torch.full((S, F), ORIGINAL, dtype=torch.long, device=dev)
    if config.replace:
        # ties keep the original: a candidate must be strictly better supported
        score = torch.where(valid, conf, torch.full_like(conf, -1.0))
        best = score.argmax(-1)
        better = score.gather(-1, best[..., None])[..., 0] > score[..., ORIGINAL]
        chosen = torch.where(flagged & better, best, chosen)
    final = _take_candidate(cand, chosen)
    replaced = chosen != ORIGINAL
    # a replaced motion's score: the share of the segment's own voxels it keeps inside the frame's hull
    kept = (1 - share.gather(-1, chosen[..., None])[..., 0]).to(seg.scores)
    scores = torch.where(replaced.to(seg.scores.device), kept.to(seg.scores.device), seg.scores)
    _warn(seg, flagged, replaced, original)
    undetermined = torch.zeros_like(flagged)
    if config.undetermined_deg > 0:
        undetermined, about_line = _undetermined(ctx, final, math.radians(config.undetermined_deg))
        undetermined, about_line = undetermined & not_ref, about_line & not_ref
        _warn_undetermined(seg, undetermined, config.undetermined_deg)
        if config.complete_spin:
            final, completed, partner = _complete_spins(ctx, final, undetermined, _contact(seg, grid),
                                                        leaning=about_line)
            _warn_completed(seg, completed, partner)
    out = dataclasses.replace(seg, motions=final.to(seg.motions.device, seg.motions.dtype), scores=scores,
                              motion_confidence=conf.gather(-1, chosen[..., None])[..., 0].clamp(0, 1).float(),
                              flagged=flagged, replaced=replaced, undetermined=undetermined)
    zv, zp, zt = (z[..., ORIGINAL].float() for z in zs)
    return out, Evidence(zv, zp, zt, original.float())


def _take_candidate(cand: RigidMotion, chosen: torch.Tensor) -> RigidMotion:
    """cand (S, F, K) at slot chosen (S, F) long: (S, F)."""
    S, F = chosen.shape
    idx = chosen[..., None, None]
    return RigidMotion(cand.R.gather(2, idx[..., None].expand(S, F, 1, 3, 3))[:, :, 0],
                       cand.t.gather(2, idx.expand(S, F, 1, 3))[:, :, 0])


# evidence -------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Context:
    """What every evaluation of candidate motions reads (see ``check_motions``)."""

    hulls: object
    """frame f -> (X, Y, Z) bool: a tensor (F, X, Y, Z), a ``FrameStore`` or a list"""
    grid: VoxelGrid
    own: torch.Tensor
    own_mask: torch.Tensor
    ref_pts: torch.Tensor
    pts: torch.Tensor
    pts_mask: torch.Tensor
    centre: torch.Tensor
    reference_frame: int
    chunk_bytes: int

    def evaluate(self, cand: RigidMotion) -> tuple[torch.Tensor, torch.Tensor]:
        """(S, F, K) share of own voxels moved out of frame f's hull (NaN without voxels) and the
        points' median distance (NaN without a point seen), for candidates (S, F, K)."""
        share = _share_out(self.own, self.own_mask, cand, self.hulls, self.grid, self.chunk_bytes)
        dist = (cand.apply(self.ref_pts[:, None, None]) - self.pts[:, :, None]).norm(dim=-1)  # (S, F, K, P)
        dist = dist.masked_fill(~self.pts_mask[:, :, None], math.nan)
        return share, _nanmedian(dist, -1)

    def shift_unit(self) -> torch.Tensor:
        """(S,) the share of own voxels that one voxel of shift (along +-x, +-y, +-z, averaged) moves out of
        the reference hull: what one voxel of motion error costs the volume evidence."""
        S = self.own.shape[0]
        shifts = torch.cat([torch.eye(3), -torch.eye(3)]).to(self.own) * self.grid.voxel_size  # (6, 3)
        R = torch.eye(3, dtype=self.own.dtype, device=self.own.device).expand(S, 1, 6, 3, 3)
        ref = self.reference_frame
        share = _share_out(self.own, self.own_mask, RigidMotion(R, shifts.expand(S, 1, 6, 3)),
                           [self.hulls[ref]], self.grid, self.chunk_bytes)
        return share[:, 0].mean(-1).nan_to_num(0.0)


def _share_out(own: torch.Tensor, own_mask: torch.Tensor, cand: RigidMotion, hulls, grid: VoxelGrid,
               chunk_bytes: int) -> torch.Tensor:
    """(S, F, K): the share of each segment's points own (S, V, 3) (mask (S, V)) that candidate (S, F, K) moves
    out of frame f's hull hulls[f] (X, Y, Z) bool (a tensor (F, X, Y, Z) or a ``FrameStore``; the voxel a point
    lands in by ``grid.voxel_of``; beyond the grid is out); NaN without points."""
    S, F, K = cand.batch_shape
    V = own.shape[1]
    dev = own.device
    out = torch.full((S, F, K), math.nan, dtype=own.dtype, device=dev)
    n = own_mask.sum(-1)[:, None]  # (S, 1)
    size = torch.tensor(grid.shape, device=dev)
    strides = torch.tensor([grid.shape[1] * grid.shape[2], grid.shape[2], 1], device=dev)
    step = max(1, chunk_bytes // max(1, S * K * V * 3 * 8 * 3))  # moved points and their indices, per chunk
    for f in range(F):  # one frame's hull decoded at a time; candidates and segments batched
        flat = hulls[f].to(dev).reshape(-1)
        for k0 in range(0, K, step):
            k1 = min(K, k0 + step)
            moved = cand[:, f, k0:k1].apply(own[:, None])  # (S, k, V, 3)
            idx = grid.voxel_of(moved)
            ok = ((idx >= 0) & (idx < size)).all(-1)
            lin = (torch.minimum(idx.clamp_min(0), size - 1) * strides).sum(-1)
            inside = ok & flat[lin] & own_mask[:, None]
            share = 1 - inside.sum(-1).to(own.dtype) / n.clamp_min(1)
            out[:, f, k0:k1] = torch.where(n > 0, share, out[:, f, k0:k1])
    return out


def _confidence(ctx: _Context, cand: RigidMotion, valid: torch.Tensor, scales, spread: float):
    """(S, F, K) confidence of every candidate, its share of own voxels out of the hull, and its (volume,
    points, time) z."""
    (vol_med, vol_scale), (pts_med, pts_scale), rot_scale, trans_scale = scales
    share, dist = ctx.evaluate(cand)
    zv = ((share - vol_med[:, None, None]) / vol_scale[:, None, None]).nan_to_num(0.0)
    zp = ((dist - pts_med[:, None, None]) / pts_scale[:, None, None]).nan_to_num(0.0)
    b = torch.hypot(zv.clamp_min(0), zp.clamp_min(0))  # (S, F, K)
    # time: each candidate against each prediction of the unflagged neighbours, the closest counting
    preds = cand[:, :, list(PREDICTIONS)]  # (S, F, 3)
    rot = rotation_angle(cand.R[:, :, :, None] @ preds.R[:, :, None].transpose(-1, -2))  # (S, F, K, 3)
    c = ctx.centre[:, None, None, None, :]  # (S, 1, 1, 1, 3)
    moved = RigidMotion(cand.R[:, :, :, None], cand.t[:, :, :, None]).apply(c[..., None, :])[..., 0, :]
    pmoved = RigidMotion(preds.R[:, :, None], preds.t[:, :, None]).apply(c[..., None, :])[..., 0, :]
    trans = (moved - pmoved).norm(dim=-1)
    zt_each = torch.maximum(rot / rot_scale[:, None, None, None], trans / trans_scale[:, None, None, None])
    pred_valid = valid[:, :, list(PREDICTIONS)]  # (S, F, 3)
    zt = zt_each.masked_fill(~pred_valid[:, :, None], math.inf).amin(-1)  # (S, F, K)
    zt = torch.where(pred_valid.any(-1, keepdim=True), zt, torch.zeros_like(zt))  # no neighbour: no time evidence
    b_alt = b[:, :, list(PREDICTIONS)].masked_fill(~pred_valid, math.inf).amin(-1, keepdim=True)  # (S, F, 1)
    b_alt = torch.where(torch.isfinite(b_alt), b_alt, b)

    def conf(z):
        return torch.exp(-0.5 * (z.clamp_min(0) / spread) ** 2)

    time_factor = 1 - (1 - conf(zt)) * conf(b_alt - b)
    confidence = conf(b) * time_factor
    # the reference frame's motion is the identity by definition: nothing to weigh, nothing to replace it with
    ref = ctx.reference_frame
    confidence[:, ref] = torch.where(torch.arange(cand.batch_shape[2], device=b.device) == ORIGINAL, 1.0, 0.0)
    for z in (zv, zp, zt):
        z[:, ref] = 0.0
    return confidence, share, (zv, zp, zt)


def _robust(x: torch.Tensor, frames: torch.Tensor, floor: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Median (S,) and scale (S,) = max(1.4826 MAD, floor) of x (S, F) over ``frames`` (F,) bool, NaN ignored."""
    x = x.masked_fill(~frames, math.nan)
    med = _nanmedian(x)
    mad = _nanmedian((x - med[:, None]).abs())
    return med.nan_to_num(0.0), torch.maximum((MAD_TO_SIGMA * mad).nan_to_num(0.0), floor).clamp_min(1e-12)


def _nanmedian(x: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Lower median along ``dim`` ignoring NaN (NaN where every value is)."""
    if x.shape[dim] == 0:
        return x.sum(dim) * math.nan
    return torch.nanmedian(x, dim).values


def _steps(motions: RigidMotion, centre: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(S, F - 1) rotation (rad) and centroid displacement (m) between consecutive frames."""
    a, b = motions[:, :-1], motions[:, 1:]
    rot = rotation_angle(b.R @ a.R.transpose(-1, -2))
    c = centre[:, None, None, :]
    trans = (b.apply(c) - a.apply(c)).squeeze(-2).norm(dim=-1)
    return rot, trans


# determinacy ----------------------------------------------------------------------------

def _undetermined(ctx: _Context, motions: RigidMotion, angle: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(S, F) bool: motions the evidence does not tell from the same motion turned by ``angle`` (rad); and
    (S, F) bool: those of them where only the turn about the line of three or more points seen is not told.

    Each motion is turned about the segment's pivot in that frame (the mean of the reference positions of
    its points seen there; its voxels' centroid without any), about each principal axis of its own voxels,
    both ways, and, where two or more of its points are seen, about the line that best fits them (a turn that
    points along a line cannot see): (S, F, 8) perturbations, evaluated in one batch as the check's own
    candidates. Each piece of evidence is scaled by the segment's own spread over its frames (1.4826 MAD of
    the motions' share of voxels out of the hull, and of the points' median distance), without the check's
    floors of one voxel: those say what a voxel of error costs, this asks whether the data, at its own
    noise, sees the turn. Floors, against a spread of zero only: one voxel of the segment (of the share)
    and ``POINT_FLOOR_M`` (of the distance; noise-free clicks). A motion is undetermined when its best
    perturbation is worse by less than one of those standard deviations in both (their hypot)."""
    S, F = motions.batch_shape
    ref = ctx.reference_frame
    seen = ctx.pts_mask  # (S, F, P): seen in the frame and at the reference
    count = seen.sum(-1)  # (S, F)
    ref_pts = ctx.ref_pts[:, None].expand(-1, F, -1, -1)  # (S, F, P, 3)
    mean = (ref_pts * seen[..., None]).sum(2) / count.clamp_min(1)[..., None]
    pivot = torch.where((count > 0)[..., None], mean, ctx.centre[:, None])  # (S, F, 3)
    turned = _turned(motions, pivot, _turn_axes(ctx, ref_pts - mean[:, :, None], seen, count), angle)  # (S, F, K)
    cand = RigidMotion(torch.cat([motions.R[:, :, None], turned.R], 2), torch.cat([motions.t[:, :, None], turned.t], 2))
    share, dist = ctx.evaluate(cand)  # (S, F, 1 + K)
    not_ref = torch.ones(F, dtype=torch.bool, device=share.device)
    not_ref[ref] = False
    voxel = 1 / ctx.own_mask.sum(-1).clamp_min(1).to(share.dtype)  # one voxel of the segment
    _, vol_scale = _robust(share[..., 0], not_ref, voxel)
    _, pts_scale = _robust(dist[..., 0], not_ref, torch.full_like(voxel, POINT_FLOOR_M))
    dv = ((share[..., 1:] - share[..., :1]) / vol_scale[:, None, None]).nan_to_num(0.0)
    dp = ((dist[..., 1:] - dist[..., :1]) / pts_scale[:, None, None]).nan_to_num(0.0)
    gap = torch.hypot(dv.clamp_min(0), dp.clamp_min(0))  # (S, F, 8): turns about the 4 axes, then back
    axis_gap = gap.view(S, F, 2, 4).amin(2)  # (S, F, 4) the least telling way about each axis
    undetermined = axis_gap.amin(-1) < 1
    # the 4th axis is the points' line; from 3 points on it is not one the principal turns (and 2 points) cover
    principal = torch.where(count >= 3, axis_gap[..., :3].amin(-1), axis_gap.amin(-1)) < 1
    return undetermined, undetermined & ~principal


def _contact(seg: Segmentation, grid: VoxelGrid) -> torch.Tensor:
    """(S, S) how many face-neighbouring voxel pairs of the resolved labels each two segments share."""
    from .kinematics import segment_adjacency

    return segment_adjacency(seg.resolved, grid, seg.segment_ids).contact.to(seg.resolved.device)


def _complete_spins(ctx: _Context, motions: RigidMotion, undetermined: torch.Tensor, contact: torch.Tensor,
                    leaning: torch.Tensor | None = None) -> tuple[RigidMotion, torch.Tensor, torch.Tensor]:
    """Undetermined motions of segments that see no point, completed about their long axis from a neighbour.

    A limb-like segment without a point in a frame is placed by its volume alone, and a near-cylinder's volume does
    not change as it turns about its own (long) axis: that turn is whatever the search ended on. Its joints say more:
    a hinge across the segment, or a ball joint that does not twist, leaves it least turned against its neighbour.
    So each such motion (S, F) takes the turn phi about the long principal axis of its own voxels, through their
    centroid, that maximises trace(R_n^T R Rot(a, phi)) (closed form: the least rotation relative to the neighbour
    n), n the determined neighbour it touches most (``contact`` (S, S)); a segment completed in one round is a
    neighbour in the next. The turned motion is kept only where its share of voxels out of the hull stays within
    one robust standard deviation of the original's (the determinacy test's scale): the volume did not see the turn.
    ``leaning`` (S, F) bool, optional: undetermined motions that are neighbours all the same, those whose one unseen
    turn is about the line of their three or more points (``_undetermined``); every turn about their principal axes
    is seen, so they pin the hinge as a determined neighbour does (measured: leaving them out turned three frames
    of a pointless leg of a held-out quadruped 10-46 degrees off, from under 3).

    Returns the motions, (S, F) bool completed, and (S, F) long the neighbour each completed motion followed (-1)."""
    S, F = motions.batch_shape
    dev = motions.R.device
    completed = torch.zeros(S, F, dtype=torch.bool, device=dev)
    partner = torch.full((S, F), -1, dtype=torch.long, device=dev)
    open_ = undetermined & (ctx.pts_mask.sum(-1) == 0) & ctx.own_mask.any(-1)[:, None]  # (S, F)
    if S < 2 or not bool(open_.any()):
        return motions, completed, partner
    axis = _principal_axes(ctx)[:, 2]  # (S, 3) the long axis
    not_ref = torch.ones(F, dtype=torch.bool, device=dev)
    not_ref[ctx.reference_frame] = False
    share0, _ = ctx.evaluate(RigidMotion(motions.R[:, :, None], motions.t[:, :, None]))
    voxel = 1 / ctx.own_mask.sum(-1).clamp_min(1).to(share0.dtype)
    _, vol_scale = _robust(share0[..., 0], not_ref, voxel)
    touching = (contact > 0) & ~torch.eye(S, dtype=torch.bool, device=dev)
    leaning = torch.zeros_like(undetermined) if leaning is None else leaning
    for _ in range(S):  # rounds: a completed segment becomes a neighbour; S ~ 10, one or two rounds in practice
        known = ~undetermined | completed | leaning  # (S, F)
        weight = torch.where(touching[:, None, :] & known.T[None], contact[:, None, :].to(share0.dtype), -1.0)
        best, n = weight.max(-1)  # (S, F) the most touching determined neighbour
        todo = open_ & ~completed & (best > 0)
        if not bool(todo.any()):
            break
        A = motions.R[n, torch.arange(F, device=dev)[None]].transpose(-1, -2) @ motions.R  # (S, F, 3, 3)
        a = axis[:, None].expand(S, F, 3)
        cross = _skew(a)
        sin = (A @ cross).diagonal(dim1=-2, dim2=-1).sum(-1)
        cos = A.diagonal(dim1=-2, dim2=-1).sum(-1) - (a[..., None, :] @ A @ a[..., None])[..., 0, 0]
        phi = torch.atan2(sin, cos)  # (S, F) maximises trace(A Rot(a, phi))
        turn = axis_angle_to_matrix(a * phi[..., None])  # (S, F, 3, 3) about the axis through the centroid
        c = ctx.centre[:, None, :, None]
        turned = RigidMotion(motions.R @ turn, (motions.R @ (c - turn @ c))[..., 0] + motions.t)
        share, _ = ctx.evaluate(RigidMotion(turned.R[:, :, None], turned.t[:, :, None]))
        flat = ((share[..., 0] - share0[..., 0]) / vol_scale[:, None]).nan_to_num(math.inf) < 1
        take = todo & flat
        if not bool(take.any()):
            break
        motions = RigidMotion(torch.where(take[..., None, None], turned.R, motions.R),
                              torch.where(take[..., None], turned.t, motions.t))
        completed |= take
        partner = torch.where(take, n, partner)
        open_ &= ~todo  # tried once: a refused turn is not retried against another neighbour
    return motions, completed, partner


def _skew(a: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) the cross-product matrix of (..., 3)."""
    z = torch.zeros_like(a[..., 0])
    return torch.stack([torch.stack([z, -a[..., 2], a[..., 1]], -1), torch.stack([a[..., 2], z, -a[..., 0]], -1),
                        torch.stack([-a[..., 1], a[..., 0], z], -1)], -2)


def _turned(motions: RigidMotion, pivot: torch.Tensor, axes: torch.Tensor, angle: float) -> RigidMotion:
    """(S, F, 2A): each motion (S, F) preceded by a turn of ``angle`` (rad) about each axis (S, F, A, 3) unit,
    both ways, through the pivot (S, F, 3) in the reference: the pivot goes where the motion takes it."""
    turns = axis_angle_to_matrix(torch.cat([axes, -axes], 2) * angle)  # (S, F, K, 3, 3)
    R = motions.R[:, :, None] @ turns
    p = pivot[:, :, None, :, None]
    t = (motions.R[:, :, None] @ (p - turns @ p))[..., 0] + motions.t[:, :, None]
    return RigidMotion(R, t)


def _principal_axes(ctx: _Context) -> torch.Tensor:
    """(S, 3, 3): each segment's principal axes of its own voxels about their centroid, as rows, the longest last."""
    X = torch.where(ctx.own_mask[..., None], ctx.own - ctx.centre[:, None], 0.0)  # (S, V, 3)
    return torch.linalg.eigh(X.transpose(1, 2) @ X).eigenvectors.transpose(1, 2)


def _turn_axes(ctx: _Context, offsets: torch.Tensor, seen: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
    """(S, F, 4, 3) unit axes to turn each segment about in each frame: the principal axes of its own voxels,
    and the line that best fits its points seen there, where two or more are (else the first principal axis
    again): points along a line, however many, do not see a turn about it. offsets (S, F, P, 3): the points'
    reference positions less the mean of those seen (``seen`` (S, F, P), ``count`` (S, F) of them)."""
    axes = _principal_axes(ctx)  # (S, 3, 3) rows
    axes = axes[:, None].expand(-1, count.shape[1], -1, -1)  # (S, F, 3, 3)
    X = offsets * seen[..., None]  # (S, F, P, 3), the unseen rows 0
    line = torch.linalg.eigh(X.transpose(-1, -2) @ X).eigenvectors[..., -1]  # (S, F, 3) the points' longest axis
    spread = X.square().sum((-1, -2))
    extra = torch.where(((count >= 2) & (spread > 0))[..., None], line, axes[:, :, 0])
    return torch.cat([axes, extra[:, :, None]], 2)


# candidates -----------------------------------------------------------------------------

def _candidates(motions: RigidMotion, centre: torch.Tensor, usable: torch.Tensor, ref: int):
    """(S, F, 6) candidate motions and (S, F, 6) bool validity: the original, the line through the nearest
    usable frames either side (interpolated), through the two nearest on the left (extrapolated), on the
    right, and the nearest usable left and right frames' own motions."""
    S, F = motions.batch_shape
    dev = motions.device
    usable = usable.clone()
    usable[:, ref] = True
    ar = torch.arange(F, device=dev).expand(S, F)
    left = _shift_right(torch.cummax(torch.where(usable, ar, -1), 1).values)  # nearest usable < f; -1: none
    right = _shift_left(torch.cummin(torch.where(usable, ar, F).flip(1), 1).values.flip(1), F)  # > f; F: none
    left2 = torch.where(left >= 0, left.gather(1, left.clamp_min(0)), left)
    right2 = torch.where(right < F, right.gather(1, right.clamp_max(F - 1)), right)
    R, t, ok = [motions.R], [motions.t], [torch.ones(S, F, dtype=torch.bool, device=dev)]
    for a, b in ((left, right), (left2, left), (right2, right)):  # interpolated, from the left, from the right
        good = (a >= 0) & (a < F) & (b >= 0) & (b < F)
        ai, bi = a.clamp(0, F - 1), b.clamp(0, F - 1)
        w = (ar - ai).double() / torch.where(bi == ai, torch.ones_like(bi), bi - ai).double()
        line = _line(motions, centre, ai, bi, w.to(motions.dtype))
        R.append(line.R)
        t.append(line.t)
        ok.append(good)
    for n in (left, right):
        m = _take(motions, n.clamp(0, F - 1))
        R.append(m.R)
        t.append(m.t)
        ok.append((n >= 0) & (n < F))
    return RigidMotion(torch.stack(R, 2), torch.stack(t, 2)), torch.stack(ok, 2)


def _line(motions: RigidMotion, centre: torch.Tensor, a: torch.Tensor, b: torch.Tensor,
          w: torch.Tensor) -> RigidMotion:
    """Motions at position w along the line from frame a (w = 0) to frame b (w = 1), (S, F) each: the
    rotation by the geodesic ``exp(w log(R_b R_a^T)) R_a``, the centroid linearly."""
    ma, mb = _take(motions, a), _take(motions, b)
    rel = matrix_to_axis_angle(mb.R @ ma.R.transpose(-1, -2))  # (S, F, 3)
    R = axis_angle_to_matrix(rel * w[..., None]) @ ma.R
    c = centre[:, None, None, :]  # (S, 1, 1, 3)
    ca, cb = ma.apply(c).squeeze(-2), mb.apply(c).squeeze(-2)  # (S, F, 3)
    cw = ca + w[..., None] * (cb - ca)
    return RigidMotion(R, cw - (R @ centre[:, None, :, None]).squeeze(-1))


def _take(motions: RigidMotion, frames: torch.Tensor) -> RigidMotion:
    """motions (S, F) at frames (S, F) long: row s, frame frames[s, f]."""
    S, F = frames.shape
    R = motions.R.gather(1, frames[..., None, None].expand(S, F, 3, 3))
    t = motions.t.gather(1, frames[..., None].expand(S, F, 3))
    return RigidMotion(R, t)


def _shift_right(x: torch.Tensor) -> torch.Tensor:
    """x[:, f - 1] at f, -1 at 0."""
    return torch.cat([torch.full_like(x[:, :1], -1), x[:, :-1]], 1)


def _shift_left(x: torch.Tensor, fill: int) -> torch.Tensor:
    """x[:, f + 1] at f, ``fill`` at the last frame."""
    return torch.cat([x[:, 1:], torch.full_like(x[:, :1], fill)], 1)


# inputs ---------------------------------------------------------------------------------

def _own_voxels(seg: Segmentation, grid: VoxelGrid, max_voxels: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(S, V, 3) float64 world centres of each segment's resolved reference voxels (an even subsample of at
    most ``max_voxels``), padded, and the (S, V) mask of the real ones."""
    resolved = seg.resolved
    ids = torch.tensor(seg.segment_ids, device=resolved.device, dtype=resolved.dtype)
    index = (resolved >= 1).nonzero()  # (U, 3)
    owner = resolved[index[:, 0], index[:, 1], index[:, 2]]
    members = owner[None, :] == ids[:, None]  # (S, U)
    counts = members.sum(-1)
    V = int(min(max_voxels, int(counts.max()) if len(counts) else 0))
    rank = members.cumsum(-1) - 1  # (S, U) rank of each voxel within its segment
    stride = (counts.double() / max(V, 1)).clamp_min(1)  # (S,) even subsample
    slot = torch.floor(rank.double() / stride[:, None]).long()
    keep = members & (torch.remainder(rank.double(), stride[:, None]) < 1) & (slot < V)
    points = torch.zeros(len(ids), max(V, 1), 3, dtype=torch.float64, device=resolved.device)
    mask = torch.zeros(len(ids), max(V, 1), dtype=torch.bool, device=resolved.device)
    s, u = keep.nonzero(as_tuple=True)
    points[s, slot[s, u]] = grid.index_to_world(index[u].double())
    mask[s, slot[s, u]] = True
    return points, mask


def _segment_tracks(seg: Segmentation, tracks: Tracks, ref: int):
    """Each segment's points: reference positions (S, P, 3), positions (S, F, P, 3) and (S, F, P) bool
    where seen in that frame and at the reference, padded to the largest segment's P."""
    S = len(seg.segment_ids)
    dev = seg.resolved.device
    P = max((len(p) for p in seg.segment_points), default=0)
    index = torch.zeros(S, P, dtype=torch.long, device=dev)
    real = torch.zeros(S, P, dtype=torch.bool, device=dev)
    for s, members in enumerate(seg.segment_points):  # S ~ 10 segments
        index[s, : len(members)] = torch.tensor(members, dtype=torch.long, device=dev)
        real[s, : len(members)] = True
    points = tracks.points.to(dev, torch.float64)[:, index]  # (F, S, P, 3)
    points = points.permute(1, 0, 2, 3)  # (S, F, P, 3)
    ref_pts = points[:, ref]
    seen = torch.isfinite(points).all(-1) & torch.isfinite(ref_pts).all(-1)[:, None] & real[:, None]
    return ref_pts.nan_to_num(0.0), points.nan_to_num(0.0), seen


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of x (S, V, D) over mask (S, V), (S, D); 0 where the mask is empty."""
    w = mask.to(x.dtype)[..., None]
    return (x * w).sum(1) / w.sum(1).clamp_min(1)


def _warn_undetermined(seg: Segmentation, undetermined: torch.Tensor, degrees: float) -> None:
    for s, sid in enumerate(seg.segment_ids):  # S ~ 10 segments
        frames = undetermined[s].nonzero()[:, 0].tolist()
        if frames:
            warnings.warn(f"segment {sid}: the evidence does not tell the motion of {len(frames)} frame(s) from one "
                          f"turned {degrees:g} degrees (a near-symmetric shape, or too few points): "
                          f"{', '.join(map(str, frames))}", TorchsegWarning, stacklevel=3)


def _warn_completed(seg: Segmentation, completed: torch.Tensor, partner: torch.Tensor) -> None:
    for s, sid in enumerate(seg.segment_ids):  # S ~ 10 segments
        frames = completed[s].nonzero()[:, 0].tolist()
        if frames:
            followed = sorted({seg.segment_ids[int(partner[s, f])] for f in frames})
            warnings.warn(f"segment {sid}: the turn about its long axis of {len(frames)} undetermined frame(s) (no "
                          f"point seen) is taken from its neighbour{'s' if len(followed) > 1 else ''} "
                          f"{', '.join(map(str, followed))}, the least turned against it: "
                          f"{', '.join(map(str, frames))}", TorchsegWarning, stacklevel=3)


def _warn(seg: Segmentation, flagged: torch.Tensor, replaced: torch.Tensor, confidence: torch.Tensor) -> None:
    for s, sid in enumerate(seg.segment_ids):  # S ~ 10 segments
        frames = flagged[s].nonzero()[:, 0].tolist()
        if not frames:
            continue
        said = ", ".join(f"{f} ({float(confidence[s, f]):.2f}{', replaced' if bool(replaced[s, f]) else ''})"
                         for f in frames)
        warnings.warn(f"segment {sid}: the motion of {len(frames)} frame(s) is not supported by the evidence "
                      f"(frame (confidence)): {said}", TorchsegWarning, stacklevel=3)
