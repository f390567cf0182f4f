"""The entry points: ``estimate_motion`` dispatches on the number of present points, ``refine_motion``
polishes a motion against a segment's whole voxel set, ``score_motion`` scores one."""

from __future__ import annotations

import math

import torch

from ..grid import VoxelGrid
from ..motion import RigidMotion
from .config import MotionSearchConfig
from .points import _present_points
from .scorer import _check_init, _Scorer
from .solvers import _solve_many_points, search_axis, search_free, search_point
from .stencils import _stencil_free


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

