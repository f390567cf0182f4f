"""The solvers, by the number of the cluster's points present in frame k.

- >= 3: robust Kabsch (``points.robust_kabsch``); collinear sets and three points that
  disagree go to the axis search;
- 2: ``search_axis``, the angle about the pair's axis, coarse (full circle) to fine;
- 1: ``search_point``, rotations about the point: a local ball around the guess, the SO(3)
  grid when that is poor, then rotation stencils from the best few distinct starts;
- 0: ``search_free``, rotations about the moved centroid times translations, then a 6-D stencil.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ..motion import RigidMotion, axis_angle_to_matrix
from .config import MotionSearchConfig
from .grids import _ball, _cube, _signed_range, _so3_grid
from .points import robust_kabsch
from .scorer import _pick, _Scorer
from .stencils import _distinct_best, _stencil_free, _stencil_rotation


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
    best = theta.index_select(0, scorer.fine(motions(theta)).argmax().reshape(1))
    return motions(best)[0]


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
    best = scores.argmax().reshape(1)
    local = scores.index_select(0, best)  # (1,)
    # one sync for both tests, in float64 as Python floats would compare them
    on_rim = omega.index_select(0, best).norm(dim=-1).double() > math.radians(config.local_radius_deg) - step
    if bool(((local.double() < config.fallback_score) | on_rim)[0]):
        grid = _so3_grid(config.so3_grid_size, scorer)
        global_scores = scorer.coarse(about(grid))
        g = global_scores.argmax().reshape(1)
        if bool((global_scores.index_select(0, g) > local)[0]):
            # search the grid cell of the global best as finely as the local grid
            spacing = (8 * math.pi**2 / config.so3_grid_size) ** (1 / 3)
            omega = _ball(spacing, step, scorer)
            candidates = axis_angle_to_matrix(omega) @ grid.index_select(0, g)[0]
            scores = scorer.coarse(about(candidates))
    starts = candidates[_distinct_best(scores, omega, 2 * step, config.refine_starts)]
    refined = torch.stack([_stencil_rotation(scorer, R, about, step / 2, config) for R in starts])
    return about(refined.index_select(0, scorer.fine(about(refined)).argmax().reshape(1)))[0]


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
    # coarse to fine: every candidate on a quarter of the coarse points, the best of them on all of those
    best = _pick(RigidMotion(R, t), scorer.screened(RigidMotion(R, t), config.screen_keep))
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
        return _pick(options, scorer.fine(options).argmax())
    return motion



def _align(v: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """The smallest rotation (3, 3) taking unit v (3,) to unit w (3,) (any half turn when opposite).

    Branch-free (``torch.where``): no host sync.
    """
    axis = torch.linalg.cross(v, w)
    s, c = axis.norm(), torch.dot(v, w)
    turn = axis_angle_to_matrix(axis / s * torch.atan2(s, c))  # NaN where s == 0: not chosen then
    # parallel: the identity; opposite: a half turn about an axis perpendicular to v
    e = F.one_hot(v.abs().argmin(), 3).to(v.dtype)
    perpendicular = torch.linalg.cross(v, e)
    half = axis_angle_to_matrix(perpendicular / perpendicular.norm() * math.pi)
    eye = torch.eye(3, device=v.device, dtype=v.dtype)
    return torch.where(s < 1e-9, torch.where(c > 0, eye, half), turn)
