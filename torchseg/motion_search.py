"""Rigid motion of a point cluster, reference frame -> frame k, from its points and the hull.

By the number of the cluster's points present in frame k:

- >= 3: weighted Kabsch in closed form, robust to one wrong point (leave-one-out);
- 2: the pair fixes 5 DoF; the angle about its axis is searched coarse to fine;
- 1: rotations about the point: around the initial guess first, a uniform SO(3) grid
  (super-Fibonacci) when the local best is poor, then a shrinking stencil;
- 0: a 6-DoF search around the initial guess (e.g. a neighbouring segment's motion).

Every candidate set is scored at once by the scorer of ``score_rigid_motions``. What is
scored is a *band*: the region's reference-frame voxels, which should land inside the
frame-k hull, and, given the reference hull, the empty voxels just around the region,
which should land outside it (voxels of the hull outside the region belong to other
segments and are left out). The score is the agreement ``1 - mean (s - v)^2`` of the
sampled hull s with those values v. Coarse stages use ``config.score_mode`` (nearest) on
the hull as given; fine stages ``config.fine_mode`` (trilinear) on hulls blurred by
``config.fine_blur_voxels``, smooth below the voxel size. Candidates are listed nearest the
initial guess first, so ties (plateaus of the score) keep the guess; the best few distinct
coarse candidates are refined. ``refine_motion`` polishes a motion against a segment's
whole voxel set; ``track_motions`` runs frame after frame, each started from the one before.

Accuracy is bounded by the hull, not the search: on hulls sampled at voxel centres the
best score sits up to a few degrees off the truth for thin segments a few voxels across
(the reference hull's aliasing is fixed, so the bias repeats over frames); on
anti-aliased (fractional) hulls the same searches reach about 0.1 degree on the toy, but
still about a degree on limbs 4-5 voxels across, and the best score sits there even for
the true occupancy of the meshes: the grid itself is the limit. ``refine_subvoxel``
therefore refines 1-2 point motions last against hulls carved from the silhouettes
``config.subvoxel_factor`` times finer, in a box around the segment only (the presets at
1 cm: 0.5-1.5 degrees at worst -> 0.14-0.77).
"""

from __future__ import annotations

import math
import warnings
import weakref
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .errors import ConfigError, ShapeError, TorchsegWarning, check_finite, check_shape
from .grid import VoxelGrid
from .hull import Views
from .motion import RigidMotion, axis_angle_to_matrix, kabsch
from .scoring import BACKENDS, DEFAULT_BLOCK_EVALUATIONS, DEFAULT_CHUNK_BYTES, MODES, OccupancyTarget

# super-Fibonacci spiral constants (Alexa, CVPR 2022): sqrt(2) and the root of x^4 = x + 4
_PHI = math.sqrt(2.0)
_PSI = 1.533751168755204288118041


@dataclass(frozen=True)
class MotionSearchConfig:
    """Rigid motion estimation of a cluster: solvers, search grids and scoring."""

    region_radius: float = 0.1
    """Metres: hull voxels this close to a cluster's points form its region while its voxels are unknown."""
    score_mode: str = "nearest"
    """Score of the coarse stages and of the returned scores: "nearest" or "trilinear"."""
    fine_mode: str = "trilinear"
    """Score of the stencil (fine) stages and of ``refine_motion``: "nearest" or "trilinear"."""
    fine_blur_voxels: float = 0.5
    """Gaussian blur (voxels) of a bool target and reference hull for the fine score; 0: none (fractions: never)."""
    backend: str = "eager"
    """Nearest-score kernel: "eager", or "compiled" (torch.compile: 3-5x faster, 5-30 s once per process)."""
    chunk_bytes: int = DEFAULT_CHUNK_BYTES
    """Memory budget of one chunk of scoring intermediates, in bytes."""
    block_evaluations: int = DEFAULT_BLOCK_EVALUATIONS
    """Candidate-point evaluations per eager scoring block (cache-sized)."""
    shell_voxels: int = 1
    """Voxels of empty space around the region (given a reference hull) scored as "should stay empty"."""
    shell_weight: float = 1.0
    """Weight of each shell point relative to a region point."""
    coarse_max_points: int = 2048
    """Region points used by the coarse stages (an even subsample of larger regions)."""
    inlier_distance: float = 0.02
    """Metres: a point farther than this from where the motion of the others puts it is an outlier."""
    degenerate_distance: float = 0.01
    """Metres: two points closer, or 3+ points spread less off their line, count as one / two points."""
    axis_coarse_step_deg: float = 2.0
    """2 points: coarse step of the angle about the pair's axis (full circle)."""
    axis_fine_step_deg: float = 0.1
    """2 points: fine step of the angle, searched around the coarse best."""
    axis_fine_span_deg: float = 6.0
    """2 points: the fine search covers this many degrees either side of the coarse best."""
    local_radius_deg: float = 30.0
    """1 and 0 points: rotations up to this far from the initial guess are searched first."""
    local_step_deg: float = 5.0
    """1 and 0 points: grid step of that local rotation search."""
    fallback_score: float = 0.75
    """1 point: a local best below this score (or on the rim of the local ball) also searches the SO(3) grid."""
    so3_grid_size: int = 4096
    """1 point: rotations of the uniform SO(3) grid (about 15 degrees apart at 4096)."""
    translation_radius: float = 2.0
    """0 points: translations up to this far from the initial guess, in voxels, per axis."""
    translation_step: float = 1.0
    """0 points: grid step of that translation search, in voxels."""
    refine_rotation_step_deg: float = 2.0
    """``refine_motion``: first rotation step of its stencil."""
    refine_translation_step: float = 0.5
    """``refine_motion``: first translation step of its stencil, in voxels."""
    final_rotation_step_deg: float = 0.1
    """Stencils halve their rotation step until it is below this."""
    final_translation_step: float = 0.05
    """Stencils halve their translation step (voxels) until it is below this."""
    refine_starts: int = 3
    """The best this many distinct coarse candidates (2 and 1 points) are refined; the best refined wins."""
    stencil_iterations: int = 12
    """Most moves of a stencil at one step size before the step is halved."""
    track_region: bool = True
    """``track_motions``: keep the region voxels each frame's motion moves inside its hull, and refine every frame
    against what is left (the region tracking of the paper, in one cluster's search)."""
    subvoxel_factor: int = 3
    """Given the cameras and silhouettes (``views``), every frame's motion of a cluster with 1 or 2 points is
    refined last against that frame's hull carved this many times finer than the grid around the moved region,
    and the region's voxels split as finely (at the grid's voxels alone a limb a few voxels across is placed to about
    a degree); 1: off."""
    subvoxel_margin: float = 2.0
    """Voxels (of the grid) of finer hull carved around the moved region for that refinement."""
    subvoxel_max_points: int = 65536
    """Most region points that refinement scores (an even subsample of the sub-voxels beyond it)."""

    def __post_init__(self):
        for name in ("score_mode", "fine_mode"):
            if getattr(self, name) not in MODES:
                raise ConfigError(f"motion.{name}: expected one of {list(MODES)}, got {getattr(self, name)!r}")
        if self.backend not in BACKENDS:
            raise ConfigError(f"motion.backend: expected one of {list(BACKENDS)}, got {self.backend!r}")
        positive = ("region_radius", "inlier_distance", "degenerate_distance", "axis_coarse_step_deg",
                    "axis_fine_step_deg", "axis_fine_span_deg", "local_step_deg", "translation_step",
                    "refine_rotation_step_deg", "refine_translation_step", "final_rotation_step_deg",
                    "final_translation_step")
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value > 0 and math.isfinite(value)):
                raise ConfigError(f"motion.{name}: expected a positive number, got {value!r}")
        for name in ("local_radius_deg", "translation_radius", "fallback_score", "shell_weight", "fine_blur_voxels"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value >= 0 and math.isfinite(value)):
                raise ConfigError(f"motion.{name}: expected a number >= 0, got {value!r}")
        for name in ("chunk_bytes", "block_evaluations", "coarse_max_points", "so3_grid_size", "refine_starts",
                     "stencil_iterations", "subvoxel_max_points"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"motion.{name}: expected an integer >= 1, got {value!r}")
        if not isinstance(self.subvoxel_factor, int) or isinstance(self.subvoxel_factor, bool) or \
                self.subvoxel_factor < 1:
            raise ConfigError(f"motion.subvoxel_factor: expected an integer >= 1, got {self.subvoxel_factor!r}")
        if not (isinstance(self.subvoxel_margin, (int, float)) and self.subvoxel_margin > 0
                and math.isfinite(self.subvoxel_margin)):
            raise ConfigError(f"motion.subvoxel_margin: expected a positive number, got {self.subvoxel_margin!r}")
        if not isinstance(self.track_region, bool):
            raise ConfigError(f"motion.track_region: expected true or false, got {self.track_region!r}")
        if not isinstance(self.shell_voxels, int) or isinstance(self.shell_voxels, bool) or self.shell_voxels < 0:
            raise ConfigError(f"motion.shell_voxels: expected an integer >= 0, got {self.shell_voxels!r}")


# public API ----------------------------------------------------------------------------


def estimate_motion(
    ref_points: torch.Tensor,
    cur_points: torch.Tensor,
    region: torch.Tensor,
    target: torch.Tensor,
    grid: VoxelGrid,
    init: RigidMotion | None = None,
    config: MotionSearchConfig = MotionSearchConfig(),
    ref_hull: torch.Tensor | None = None,
) -> tuple[RigidMotion, float]:
    """Motion frame_k_from_ref of a cluster and its score.

    ref_points (P, 3) the cluster's points at the reference frame, cur_points (P, 3) the
    same points at frame k (NaN rows: missing, ignored); region (V, 3) reference-frame
    voxel centres of the segment (or near its points); target (X, Y, Z) bool (or float
    occupancy in [0, 1]) frame-k hull on ``grid``; init: a RigidMotion () or (M,) of
    guesses (e.g. the previous frame's), the best-scoring one starts the searches
    (identity if None); ref_hull (X, Y, Z) the reference-frame hull: when given, the empty
    voxels around the region are scored too (they must stay empty), which makes the
    searches markedly more precise. Dispatches on the number of present points: >= 3
    robust Kabsch, 2 axis search, 1 point search, 0 6-DoF search. Returns a RigidMotion ()
    and its ``config.score_mode`` score: the agreement of region and shell with the target.
    """
    scorer = _Scorer.build(region, target, grid, config, ref_hull=ref_hull)
    inits = _check_init(init, scorer)
    ref, cur = _present_points(ref_points, cur_points, scorer)
    if ref.shape[0] >= 3:
        motion = _solve_many_points(ref, cur, scorer, inits, config)
        return motion, scorer.score_one(motion)
    start = scorer.best_of(inits)
    if ref.shape[0] == 2:
        motion = search_axis(ref, cur, scorer, start, config)
    elif ref.shape[0] == 1:
        motion = search_point(ref[0], cur[0], scorer, start, config)
    else:
        motion = search_free(scorer, start, config)
    return motion, scorer.score_one(motion)


def refine_motion(
    region: torch.Tensor,
    target: torch.Tensor,
    grid: VoxelGrid,
    init: RigidMotion,
    config: MotionSearchConfig = MotionSearchConfig(),
    weights: torch.Tensor | None = None,
    ref_hull: torch.Tensor | None = None,
    ref_points: torch.Tensor | None = None,
    cur_points: torch.Tensor | None = None,
) -> tuple[RigidMotion, float]:
    """Local refinement of ``init`` () (or the best of (M,)) against a segment's whole voxel set.

    region (V, 3) reference-frame voxel centres of the segment; target (X, Y, Z) bool (or
    float) frame-k hull on ``grid``; weights (V,) or None; ref_hull (X, Y, Z) or None as in
    ``estimate_motion``. Without points: a pattern search over rotations (about the moved
    centroid) and translations, ``config.fine_mode`` score, steps halved from
    ``refine_*_step`` to ``final_*_step``. With the cluster's points ref_points, cur_points
    (P, 3) (NaN rows missing) the refinement keeps them in place, since a volume alone
    leaves near-symmetric segments free to turn: 2 present points refine the angle about
    their axis, 1 the rotation about it, 3 or more fix the motion (returned as is).
    Returns the motion () and its ``config.score_mode`` score.
    """
    scorer = _Scorer.build(region, target, grid, config, weights, ref_hull)
    start = scorer.best_of(_check_init(init, scorer))
    ref, cur = _present_points(ref_points, cur_points, scorer)
    motion = _refine(scorer, start, ref, cur, config)
    return motion, scorer.score_one(motion)


def score_motion(
    region: torch.Tensor,
    target: torch.Tensor,
    grid: VoxelGrid,
    motion: RigidMotion,
    config: MotionSearchConfig = MotionSearchConfig(),
    ref_hull: torch.Tensor | None = None,
) -> float:
    """The ``config.score_mode`` score of one motion () as ``estimate_motion`` scores it: region (V, 3) and, given
    ref_hull (X, Y, Z), its empty shell, against the frame-k hull ``target`` (X, Y, Z) on ``grid``."""
    scorer = _Scorer.build(region, target, grid, config, ref_hull=ref_hull)
    return scorer.score_one(_check_init(motion, scorer)[0])


def _refine(scorer: _Scorer, start: RigidMotion, ref: torch.Tensor, cur: torch.Tensor,
            config: MotionSearchConfig) -> RigidMotion:
    """The local refinement of ``refine_motion`` for the present points ref, cur (P, 3)."""
    if ref.shape[0] >= 3:
        return start
    if ref.shape[0] == 2:
        return search_axis(ref, cur, scorer, start, config, coarse=False)
    if ref.shape[0] == 1:
        return search_point(ref[0], cur[0], scorer, start, config, coarse=False)
    return _stencil_free(scorer, start, math.radians(config.refine_rotation_step_deg),
                         config.refine_translation_step * scorer.voxel_size, config)


def _present_points(ref_points, cur_points, scorer) -> tuple[torch.Tensor, torch.Tensor]:
    """The rows (P', 3) present in both, on the scorer's device and dtype, degenerate pairs merged."""
    if ref_points is None and cur_points is None:
        empty = torch.zeros(0, 3, device=scorer.device, dtype=scorer.dtype)
        return empty, empty
    if ref_points is None or cur_points is None:
        raise ShapeError("ref_points and cur_points: expected both or neither")
    check_shape("ref_points", ref_points, ("P", 3))
    check_shape("cur_points", cur_points, (ref_points.shape[0], 3))
    cur_points = cur_points.to(ref_points.device)
    present = ~(torch.isnan(ref_points).any(-1) | torch.isnan(cur_points).any(-1))
    ref = ref_points[present].to(device=scorer.device, dtype=scorer.dtype)
    cur = cur_points[present].to(device=scorer.device, dtype=scorer.dtype)
    check_finite("ref_points", ref)
    check_finite("cur_points", cur)
    if ref.shape[0] == 2 and float((ref[1] - ref[0]).norm()) < scorer.config.degenerate_distance:
        ref, cur = ref.mean(0, keepdim=True), cur.mean(0, keepdim=True)
    return ref, cur


def region_near_points(ref_hull_points: torch.Tensor, points: torch.Tensor, radius: float,
                       chunk_bytes: int = DEFAULT_CHUNK_BYTES) -> torch.Tensor:
    """(V,) bool: hull points (V, 3) within ``radius`` (m) of any of ``points`` (P, 3) (NaN rows ignored)."""
    check_shape("ref_hull_points", ref_hull_points, ("V", 3))
    check_shape("points", points, ("P", 3))
    if not (isinstance(radius, (int, float)) and radius >= 0 and math.isfinite(radius)):
        raise ShapeError(f"radius: expected a finite number >= 0, got {radius!r}")
    p = points[~torch.isnan(points).any(-1)].to(device=ref_hull_points.device, dtype=ref_hull_points.dtype)
    V = ref_hull_points.shape[0]
    if p.shape[0] == 0 or V == 0:
        return torch.zeros(V, dtype=torch.bool, device=ref_hull_points.device)
    step = max(1, chunk_bytes // (p.shape[0] * ref_hull_points.element_size()))
    out = [torch.cdist(h, p).min(-1).values <= radius for h in ref_hull_points.split(step)]
    return torch.cat(out)


def robust_kabsch(source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None,
                  inlier_distance: float = 0.02) -> tuple[RigidMotion, torch.Tensor]:
    """Kabsch that survives one wrong point: source, target (P, 3), weights (P,) or None.

    With every residual under ``inlier_distance`` (m) this is plain weighted Kabsch. Else,
    for P >= 4, the P leave-one-out fits are solved in one batch, the one whose kept points
    fit best is taken, and the points within ``inlier_distance`` of it are refitted. Returns
    the motion () and the inlier mask (P,) bool (all True when nothing could be rejected;
    with P == 3 a wrong point cannot be told from the points alone).
    """
    check_shape("source", source, ("P", 3))
    check_shape("target", target, ("P", 3))
    P = source.shape[0]
    if P < 3:
        raise ShapeError(f"source: expected at least 3 points, got {P}")
    w = torch.ones(P, device=source.device, dtype=source.dtype) if weights is None else weights.to(source)
    check_shape("weights", w, (P,))
    full = kabsch(source, target, w)
    residual = (full.apply(source) - target).norm(dim=-1)
    inliers = torch.ones(P, dtype=torch.bool, device=source.device)
    if P < 4 or float(residual.max()) <= inlier_distance:
        return full, inliers
    keep = ~torch.eye(P, dtype=torch.bool, device=source.device)  # (P, P): fit j drops point j
    loo = kabsch(source.expand(P, P, 3), target.expand(P, P, 3), w * keep)
    r = (loo.apply(source.expand(P, P, 3)) - target).norm(dim=-1)  # (P fits, P points)
    cost = (w * keep * r.square()).sum(-1)
    best = int(cost.argmin())
    inliers = r[best] <= inlier_distance
    if int(inliers.sum()) < 3:
        warnings.warn(f"robust_kabsch: no 3-point fit has 3 of the {P} points within {inlier_distance} m; "
                      "the plain fit of all of them is used", TorchsegWarning, stacklevel=2)
        return full, torch.ones(P, dtype=torch.bool, device=source.device)
    return kabsch(source, target, w * inliers), inliers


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
    for order in (range(reference_frame + 1, F), range(reference_frame - 1, -1, -1)):
        step = 1 if order.step > 0 else -1
        for k in order:
            prev = motions[k - step]
            inits = [prev]
            before = k - 2 * step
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
    empty = (~occupancy).to(region.dtype)[None, None]
    deep = F.max_pool3d(empty, 2 * factor + 1, 1, factor)[0, 0] == 0
    size = torch.tensor(box.shape, device=region.device)

    def at(volume, p):
        i = torch.minimum(torch.round(box.world_to_index(p)).long().clamp_min(0), size - 1)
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


# solvers -------------------------------------------------------------------------------


def search_axis(ref: torch.Tensor, cur: torch.Tensor, scorer: _Scorer, init: RigidMotion,
                config: MotionSearchConfig, coarse: bool = True) -> RigidMotion:
    """2 points ref, cur (2, 3): the angle about the pair's frame-k axis, coarse (full circle) to fine."""
    u = ref[1] - ref[0]
    u = u / u.norm()
    u_cur = cur[1] - cur[0]
    u_cur = u_cur / u_cur.norm()
    R0 = _align(init.R @ u, u_cur) @ init.R  # the rotation nearest the guess that aligns the pair
    mid, mid_cur = ref.mean(0), cur.mean(0)

    def motions(theta: torch.Tensor) -> RigidMotion:
        R = axis_angle_to_matrix(theta[:, None] * u_cur) @ R0  # (K, 3, 3)
        return RigidMotion(R, mid_cur - R @ mid)

    starts = torch.zeros(1, device=scorer.device, dtype=scorer.dtype)
    if coarse:
        step = math.radians(config.axis_coarse_step_deg)
        theta = _signed_range(int(math.ceil(math.pi / step)), step, scorer)  # full circle, nearest the guess first
        scores = scorer.coarse(motions(theta))
        starts = theta[_distinct_best(scores, theta[:, None], 2 * step, config.refine_starts)]
    fine = math.radians(config.axis_fine_step_deg)
    m = int(math.ceil(math.radians(config.axis_fine_span_deg) / fine))
    theta = (starts[:, None] + _signed_range(m, fine, scorer)).reshape(-1)  # every start's fine range
    best = theta[int(scorer.fine(motions(theta)).argmax())]
    return motions(best.reshape(1))[0]


def search_point(ref: torch.Tensor, cur: torch.Tensor, scorer: _Scorer, init: RigidMotion,
                 config: MotionSearchConfig, coarse: bool = True) -> RigidMotion:
    """1 point ref, cur (3,): rotations about it, locally around ``init``, SO(3) grid as fallback."""

    def about(R: torch.Tensor) -> RigidMotion:
        return RigidMotion(R, cur - R @ ref)

    if not coarse:
        R = _stencil_rotation(scorer, init.R, about, math.radians(config.refine_rotation_step_deg), config)
        return about(R[None])[0]
    step = math.radians(config.local_step_deg)
    omega = _ball(math.radians(config.local_radius_deg), step, scorer)  # (M, 3)
    candidates = axis_angle_to_matrix(omega) @ init.R
    scores = scorer.coarse(about(candidates))
    best = int(scores.argmax())
    on_rim = float(omega[best].norm()) > math.radians(config.local_radius_deg) - step
    if float(scores[best]) < config.fallback_score or on_rim:
        grid = _so3_grid(config.so3_grid_size, scorer)
        global_scores = scorer.coarse(about(grid))
        g = int(global_scores.argmax())
        if float(global_scores[g]) > float(scores[best]):
            # search the grid cell of the global best as finely as the local grid
            spacing = (8 * math.pi**2 / config.so3_grid_size) ** (1 / 3)
            omega = _ball(spacing, step, scorer)
            candidates = axis_angle_to_matrix(omega) @ grid[g]
            scores = scorer.coarse(about(candidates))
    starts = candidates[_distinct_best(scores, omega, 2 * step, config.refine_starts)]
    refined = torch.stack([_stencil_rotation(scorer, R, about, step / 2, config) for R in starts])
    return about(refined[int(scorer.fine(about(refined)).argmax())][None])[0]


def search_free(scorer: _Scorer, init: RigidMotion, config: MotionSearchConfig) -> RigidMotion:
    """0 points: rotations about the moved centroid times translations around ``init``, then a 6-D stencil."""
    step = math.radians(config.local_step_deg)
    E = axis_angle_to_matrix(_ball(math.radians(config.local_radius_deg), step, scorer))  # (M, 3, 3)
    vs = scorer.voxel_size
    shift = _cube(config.translation_radius * vs, config.translation_step * vs, scorer)  # (T, 3)
    M, T = E.shape[0], shift.shape[0]
    centre = init.apply(scorer.centroid[None])[0]
    R = (E @ init.R).repeat_interleave(T, 0)  # (M*T, 3, 3)
    t = (E @ (init.t - centre) + centre).repeat_interleave(T, 0) + shift.repeat(M, 1)
    best = int(scorer.coarse(RigidMotion(R, t)).argmax())
    best = RigidMotion(R[best], t[best])
    return _stencil_free(scorer, best, step / 2, config.translation_step / 2 * vs, config)


def _solve_many_points(ref, cur, scorer, inits, config) -> RigidMotion:
    """>= 3 points: robust Kabsch; degenerate (collinear) sets go to the axis search."""
    centred = ref - ref.mean(0)
    spread = torch.linalg.svdvals(centred)
    if float(spread[1]) / math.sqrt(ref.shape[0]) < config.degenerate_distance:
        direction = torch.linalg.svd(centred).Vh[0]
        along = centred @ direction
        ends = torch.stack([along.argmin(), along.argmax()])
        return search_axis(ref[ends], cur[ends], scorer, scorer.best_of(inits), config)
    motion, inliers = robust_kabsch(ref, cur, inlier_distance=config.inlier_distance)
    residual = (motion.apply(ref) - cur).norm(dim=-1)
    if ref.shape[0] == 3 and float(residual.max()) > config.inlier_distance:
        # three points that disagree: each pair with the axis search, the region decides
        start = scorer.best_of(inits)
        options = [search_axis(ref[[i, j]], cur[[i, j]], scorer, start, config) for i, j in ((0, 1), (0, 2), (1, 2))]
        options = RigidMotion.stack(options)
        return options[int(scorer.fine(options).argmax())]
    return motion


# stencils ------------------------------------------------------------------------------


def _distinct_best(scores: torch.Tensor, params: torch.Tensor, separation: float, count: int) -> torch.Tensor:
    """Indices of up to ``count`` best candidates whose params (K, d) are ``separation`` apart, best first."""
    order = torch.argsort(scores, descending=True, stable=True)
    top = order[: count * 16]  # distinct peaks are found among the best few
    p = params[top]
    far = torch.cdist(p, p) >= separation  # (M, M)
    chosen = [0]
    for _ in range(count - 1):  # count ~ 3 starts
        ok = far[chosen].all(0)
        if not bool(ok.any()):
            break
        chosen.append(int(ok.nonzero()[0]))
    return top[chosen]


def _stencil_rotation(scorer, R, motions, step, config) -> torch.Tensor:
    """Pattern search over rotations E @ R, steps halved to the final step.

    A star of 7 offsets (the centre and one step either way about each axis) rather than
    all 3^3 = 27: on the presets' 1-point searches as exact (within 0.1 degree either
    way) for half the time.
    """
    eye = torch.eye(3, device=scorer.device, dtype=scorer.dtype)
    offsets = torch.cat([torch.zeros(1, 3, device=scorer.device, dtype=scorer.dtype), eye, -eye])  # (7, 3)
    final = math.radians(config.final_rotation_step_deg)
    while True:
        for _ in range(config.stencil_iterations):
            candidates = axis_angle_to_matrix(offsets * step) @ R
            best = int(scorer.fine(motions(candidates)).argmax())
            R = candidates[best]
            if best == 0:
                break
        if step <= final:
            return R
        step = max(step / 2, final)


def _stencil_free(scorer, motion: RigidMotion, rot_step: float, trans_step: float, config) -> RigidMotion:
    """6-D pattern search: rotations about the moved centroid and translations, halving steps.

    A star of 13 offsets (the centre and one step either way along each axis) rather than
    all 3^6 = 729: one move per iteration, but 56 times fewer (trilinear) evaluations.
    """
    eye = torch.eye(6, device=scorer.device, dtype=scorer.dtype)
    offsets = torch.cat([torch.zeros(1, 6, device=scorer.device, dtype=scorer.dtype), eye, -eye])  # (13, 6)
    final_rot = math.radians(config.final_rotation_step_deg)
    final_trans = config.final_translation_step * scorer.voxel_size
    while True:
        for _ in range(config.stencil_iterations):
            centre = motion.apply(scorer.centroid[None])[0]
            E = axis_angle_to_matrix(offsets[:, :3] * rot_step)
            R = E @ motion.R
            t = E @ (motion.t - centre) + centre + offsets[:, 3:] * trans_step
            best = int(scorer.fine(RigidMotion(R, t)).argmax())
            motion = RigidMotion(R[best], t[best])
            if best == 0:
                break
        if rot_step <= final_rot and trans_step <= final_trans:
            return motion
        rot_step = max(rot_step / 2, final_rot)
        trans_step = max(trans_step / 2, final_trans)


# scoring and grids ---------------------------------------------------------------------


class _Scorer:
    """A band (region plus its empty shell) and a target prepared once, scored two ways.

    Coarse: ``score_mode`` on the target as given. Fine: ``fine_mode`` on a bool target blurred
    by ``fine_blur_voxels``, against the reference hull blurred the same way (sampled at the
    band points), so the fine score compares two smooth fields; a float target (fractions)
    is scored as given against the reference fractions.
    """

    def __init__(self, region, target, grid: VoxelGrid, config: MotionSearchConfig, weights, ref_hull, band=None):
        self.config = config
        dtype = region.dtype
        # band: (points, weights, values) prepared by the caller (the sub-voxel refinement's, on another grid)
        points, weights, values = _band(region, grid, ref_hull, config, weights) if band is None else band
        # a frame's hull serves many searches and is kept; a box carved for one refinement is not
        prepare = OccupancyTarget.cached if band is None else OccupancyTarget
        coarse = prepare(target, grid.origin, grid.voxel_size, dtype=dtype)
        self.full = coarse.region(points, weights, values)
        V = points.shape[0]
        stride = -(-V // config.coarse_max_points) if V else 1
        if stride == 1:
            self.sub = self.full
        else:
            self.sub = coarse.region(points[::stride], None if weights is None else weights[::stride],
                                     values[::stride])
        # fractions are already smooth below the voxel size; blurring them only loses detail
        sigma = config.fine_blur_voxels if target.dtype == torch.bool else 0.0
        if sigma > 0:
            fine = OccupancyTarget.cached(_blur(target, sigma, dtype), grid.origin, grid.voxel_size, dtype=dtype)
            if ref_hull is not None:
                blurred = OccupancyTarget.cached(_blur(ref_hull.to(target.device), sigma, dtype),
                                                 grid.origin, grid.voxel_size, dtype=dtype)
                values = blurred.sample(points, config.fine_mode)
            self.fine_region = fine.region(points, weights, values)
        else:
            self.fine_region = self.full
        self.centroid = self.full.centroid
        self.voxel_size = grid.voxel_size
        self.dtype = dtype
        self.device = target.device

    @classmethod
    def build(cls, region, target, grid, config, weights=None, ref_hull=None) -> _Scorer:
        if not isinstance(grid, VoxelGrid):
            raise ShapeError(f"grid: expected a torchseg.VoxelGrid, got {type(grid).__name__}")
        if not isinstance(config, MotionSearchConfig):
            raise ConfigError(f"config: expected a MotionSearchConfig, got {type(config).__name__}")
        check_shape("region", region, ("V", 3))
        _check_hull("target", target, grid)
        if ref_hull is not None:
            _check_hull("ref_hull", ref_hull, grid)
        if weights is not None:
            check_shape("weights", weights, (region.shape[0],))
        dtype = region.dtype if region.is_floating_point() else torch.float32
        region = region.to(device=target.device, dtype=dtype)
        check_finite("region", region)
        return cls(region, target, grid, config, weights, ref_hull)

    def _score(self, region, motion: RigidMotion, mode: str) -> torch.Tensor:
        c = self.config
        return region.score(motion.R, motion.t, mode, chunk_bytes=c.chunk_bytes, backend=c.backend,
                            block_evaluations=c.block_evaluations)

    def coarse(self, motion: RigidMotion) -> torch.Tensor:
        return self._score(self.sub, motion, self.config.score_mode)

    def fine(self, motion: RigidMotion) -> torch.Tensor:
        return self._score(self.fine_region, motion, self.config.fine_mode)

    def score_one(self, motion: RigidMotion) -> float:
        return float(self._score(self.full, RigidMotion(motion.R[None], motion.t[None]), self.config.score_mode)[0])

    def best_of(self, inits: RigidMotion) -> RigidMotion:
        """The best-scoring of guesses (M,); the first on ties."""
        if inits.batch_shape[0] == 1:
            return inits[0]
        return inits[int(self.fine(inits).argmax())]


def _blur(occupancy: torch.Tensor, sigma: float, dtype: torch.dtype) -> torch.Tensor:
    """Separable Gaussian blur (sigma in voxels) of an occupancy (X, Y, Z) in ``dtype``, zero outside the grid.

    A search blurs the same hulls again and again (every segment, every frame): the last
    few results are kept, keyed by the very tensor object and its version counter.
    """
    key = (id(occupancy), occupancy._version, float(sigma), dtype)
    hit = _BLURRED.get(key)
    if hit is not None and hit[0]() is occupancy:
        return hit[1]
    out = _blur_uncached(occupancy.to(dtype), sigma)
    if len(_BLURRED) >= _BLUR_CACHE_SIZE:
        _BLURRED.pop(next(iter(_BLURRED)))
    _BLURRED[key] = (weakref.ref(occupancy), out)
    return out


_BLUR_CACHE_SIZE = 16
_BLURRED: dict = {}


def _blur_uncached(occupancy: torch.Tensor, sigma: float) -> torch.Tensor:
    r = max(1, int(math.ceil(3 * sigma)))
    x = torch.arange(-r, r + 1, device=occupancy.device, dtype=occupancy.dtype)
    g = torch.exp(-x.square() / (2 * sigma**2))
    g = g / g.sum()
    v = occupancy[None, None]
    v = F.conv3d(F.pad(v, (0, 0, 0, 0, r, r)), g.view(1, 1, -1, 1, 1))
    v = F.conv3d(F.pad(v, (0, 0, r, r, 0, 0)), g.view(1, 1, 1, -1, 1))
    v = F.conv3d(F.pad(v, (r, r, 0, 0, 0, 0)), g.view(1, 1, 1, 1, -1))
    return v[0, 0].clamp(0, 1)


def _check_hull(name: str, hull, grid: VoxelGrid) -> None:
    check_shape(name, hull, grid.shape)
    if hull.dtype != torch.bool and not hull.is_floating_point():
        raise ShapeError(f"{name}: expected dtype bool (or float occupancy in [0, 1]), got {hull.dtype}")


def _band(region, grid: VoxelGrid, ref_hull, config: MotionSearchConfig, weights):
    """Scored points (B, 3), weights (B,) or None and values (B,): the region, then its empty shell.

    A region point should find the occupancy the reference hull has there (1 for a bool
    hull); the voxels within ``config.shell_voxels`` of the region that the reference hull
    leaves empty should stay empty. Voxels of the hull outside the region belong to other
    segments and are left out.
    """
    V = region.shape[0]
    device, dtype = region.device, region.dtype
    if ref_hull is None:
        return region, weights, torch.ones(V, device=device, dtype=dtype)
    ref_hull = ref_hull.to(device)
    size = torch.tensor(grid.shape, device=device)
    idx = torch.round(grid.world_to_index(region)).long()
    idx = torch.minimum(idx.clamp_min(0), size - 1)
    values = torch.ones(V, device=device, dtype=dtype)
    if ref_hull.is_floating_point():
        values = ref_hull[idx.unbind(-1)].to(dtype).clamp(0, 1)
        occupied = ref_hull >= 0.5
    else:
        occupied = ref_hull
    r = config.shell_voxels
    if r == 0 or V == 0:
        return region, weights, values
    # the shell lies within r voxels of the region: dilate inside the region's box grown by r only
    lo = (idx.min(0).values - r).clamp_min(0)
    hi = torch.minimum(idx.max(0).values + r + 1, size)
    (x0, y0, z0), (x1, y1, z1) = lo.tolist(), hi.tolist()
    mask = torch.zeros((x1 - x0, y1 - y0, z1 - z0), dtype=torch.bool, device=device)
    mask[(idx - lo).unbind(-1)] = True
    grown = F.max_pool3d(mask[None, None].to(dtype), 2 * r + 1, 1, r)[0, 0] > 0
    shell = grown & ~mask & ~occupied[x0:x1, y0:y1, z0:z1]
    shell_idx = shell.nonzero() + lo
    shell_points = grid.index_to_world(shell_idx.to(dtype))
    shell_values = torch.zeros(shell_points.shape[0], device=device, dtype=dtype)
    if ref_hull.is_floating_point():
        shell_values = ref_hull[shell_idx.unbind(-1)].to(dtype).clamp(0, 1)
    if weights is not None:
        shell_w = torch.full((shell_points.shape[0],), config.shell_weight, device=device, dtype=dtype)
        weights = torch.cat([weights.to(device=device, dtype=dtype), shell_w])
    elif config.shell_weight != 1:
        weights = torch.cat([torch.ones(V, device=device, dtype=dtype),
                             torch.full((shell_points.shape[0],), config.shell_weight, device=device, dtype=dtype)])
    return torch.cat([region, shell_points]), weights, torch.cat([values, shell_values])


def _check_init(init, scorer: _Scorer) -> RigidMotion:
    if init is None:
        return RigidMotion.identity(1, device=scorer.device, dtype=scorer.dtype)
    if not isinstance(init, RigidMotion):
        raise ShapeError(f"init: expected a RigidMotion, got {type(init).__name__}")
    if init.R.ndim == 2:
        init = RigidMotion(init.R[None], init.t[None])
    if init.R.ndim != 3 or init.batch_shape[0] < 1:
        raise ShapeError(f"init: expected a RigidMotion of batch shape () or (M,), got {tuple(init.batch_shape)}")
    check_finite("init.R", init.R)
    check_finite("init.t", init.t)
    return init.to(device=scorer.device, dtype=scorer.dtype)


def _align(v: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """The smallest rotation (3, 3) taking unit v (3,) to unit w (3,) (any half turn when opposite)."""
    axis = torch.linalg.cross(v, w)
    s, c = axis.norm(), torch.dot(v, w)
    if float(s) < 1e-9:
        if float(c) > 0:
            return torch.eye(3, device=v.device, dtype=v.dtype)
        e = torch.zeros_like(v)
        e[int(v.abs().argmin())] = 1
        axis = torch.linalg.cross(v, e)
        return axis_angle_to_matrix(axis / axis.norm() * math.pi)
    return axis_angle_to_matrix(axis / s * torch.atan2(s, c))


def _signed_range(n: int, step: float, scorer: _Scorer) -> torch.Tensor:
    """(2n+1,) values 0, +step, -step, 2 step, ...: nearest zero first (ties keep the guess)."""
    k = torch.arange(1, n + 1, device=scorer.device, dtype=scorer.dtype)
    return torch.cat([torch.zeros(1, device=scorer.device, dtype=scorer.dtype),
                      torch.stack([k, -k], 1).reshape(-1)]) * step


def _ball(radius: float, step: float, scorer: _Scorer) -> torch.Tensor:
    """Grid points (M, 3) of spacing ``step`` within ``radius`` of 0, nearest 0 first."""
    n = int(math.floor(radius / step + 1e-9))
    axis = torch.arange(-n, n + 1, device=scorer.device, dtype=scorer.dtype) * step
    pts = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    norm = pts.norm(dim=-1)
    pts = pts[norm <= radius + 1e-9]
    return pts[torch.argsort(pts.norm(dim=-1), stable=True)]


def _cube(radius: float, step: float, scorer: _Scorer) -> torch.Tensor:
    """Grid points (T, 3) of spacing ``step`` in the cube [-radius, radius]^3, nearest 0 first."""
    n = int(math.floor(radius / step + 1e-9))
    axis = torch.arange(-n, n + 1, device=scorer.device, dtype=scorer.dtype) * step
    pts = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    return pts[torch.argsort(pts.norm(dim=-1), stable=True)]


def so3_grid(n: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """A near-uniform set of n rotations (n, 3, 3): the super-Fibonacci spiral (Alexa 2022)."""
    if not isinstance(n, int) or n < 1:
        raise ShapeError(f"n: expected an integer >= 1, got {n!r}")
    s = torch.arange(n, device=device, dtype=torch.float64) + 0.5
    r = torch.sqrt(s / n)
    R = torch.sqrt(1 - s / n)
    alpha = 2 * math.pi * s / _PHI
    beta = 2 * math.pi * s / _PSI
    q = torch.stack([r * torch.sin(alpha), r * torch.cos(alpha), R * torch.sin(beta), R * torch.cos(beta)], -1)
    return _quaternion_to_matrix(q).to(dtype)


def _so3_grid(n: int, scorer: _Scorer) -> torch.Tensor:
    return so3_grid(n, device=scorer.device, dtype=scorer.dtype)


def _quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (*, 4) as (x, y, z, w) to rotation matrices (*, 3, 3)."""
    x, y, z, w = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], -1).reshape(*q.shape[:-1], 3, 3)
