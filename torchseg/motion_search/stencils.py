"""Local searches: distinct starts among scored candidates, and pattern searches (stencils) that halve their steps.

A stencil scores the centre and one step either way along each axis, moves to the best and
halves its step when the centre wins. The move is gathered on the device; the host syncs
only for the test "did the centre win", which ends the moves at a step size. A move made
after the centre has won scores the same candidates again and stays put, so on a device
(where a sync drains the queue) ``_moves_per_sync`` moves are queued per test, with the
same result; on the CPU a sync costs nothing and every move is tested.
"""

from __future__ import annotations

import math

import torch

from ..motion import RigidMotion, axis_angle_to_matrix
from .config import MotionSearchConfig
from .scorer import _pick, _Scorer

#: moves queued between two tests "did the centre win", by device type (others: ``_DEVICE_MOVES_PER_SYNC``)
_MOVES_PER_SYNC = {"cpu": 1}
_DEVICE_MOVES_PER_SYNC = 2


def _moves_per_sync(device: torch.device) -> int:
    return _MOVES_PER_SYNC.get(device.type, _DEVICE_MOVES_PER_SYNC)


def _batches(iterations: int, per_sync: int):
    """Moves per test: ``iterations`` moves in all, ``per_sync`` at a time (the last batch may be shorter)."""
    for done in range(0, iterations, per_sync):
        yield min(per_sync, iterations - done)


def _distinct_best(scores: torch.Tensor, params: torch.Tensor, separation: float, count: int) -> torch.Tensor:
    """Indices of up to ``count`` best candidates whose params (K, d) are ``separation`` apart, best first.

    Greedy on the device (each pick the best candidate far from every one picked before),
    one host sync for the list.
    """
    order = torch.argsort(scores, descending=True, stable=True)
    top = order[: count * 16]  # distinct peaks are found among the best few
    p = params[top]
    far = torch.cdist(p, p) >= separation  # (M, M)
    ok = far[0]  # (M,) far from every pick so far
    picks, found = [torch.zeros((), dtype=torch.long, device=scores.device)], []
    for _ in range(count - 1):  # count ~ 3 starts
        j = ok.to(torch.uint8).argmax()  # the first candidate still far from all picks (0 when none is)
        found.append(ok[j])
        picks.append(j)
        ok = ok & (far[j] | ~ok[j])  # no pick: stays as it was (all False, so nothing is found later either)
    valid = torch.stack([torch.ones((), dtype=torch.bool, device=scores.device), *found])
    chosen = torch.stack(picks)[valid.tolist()]
    return top[chosen]


def _stencil_rotation(scorer: _Scorer, R: torch.Tensor, motions, step: float,
                      config: MotionSearchConfig) -> torch.Tensor:
    """Pattern search over rotations E @ R, steps halved to the final step.

    A star of 7 offsets (the centre and one step either way about each axis) rather than
    all 3^3 = 27: on the presets' 1-point searches as exact (within 0.1 degree either
    way) for half the time.
    """
    eye = torch.eye(3, device=scorer.device, dtype=scorer.dtype)
    offsets = torch.cat([torch.zeros(1, 3, device=scorer.device, dtype=scorer.dtype), eye, -eye])  # (7, 3)
    final = math.radians(config.final_rotation_step_deg)
    per_sync = _moves_per_sync(scorer.device)
    while True:
        for moves in _batches(config.stencil_iterations, per_sync):
            for _ in range(moves):
                candidates = axis_angle_to_matrix(offsets * step) @ R
                best = scorer.fine(motions(candidates)).argmax().reshape(1)
                R = candidates.index_select(0, best)[0]
            if not bool(best):  # the centre won: converged at this step (the moves after it stayed put)
                break
        if step <= final:
            return R
        step = max(step / 2, final)


def _stencil_free(scorer: _Scorer, motion: RigidMotion, rot_step: float, trans_step: float,
                  config: MotionSearchConfig) -> RigidMotion:
    """6-D pattern search: rotations about the moved centroid and translations, halving steps.

    A star of 13 offsets (the centre and one step either way along each axis) rather than
    all 3^6 = 729: one move per iteration, but 56 times fewer (trilinear) evaluations.
    """
    eye = torch.eye(6, device=scorer.device, dtype=scorer.dtype)
    offsets = torch.cat([torch.zeros(1, 6, device=scorer.device, dtype=scorer.dtype), eye, -eye])  # (13, 6)
    final_rot = math.radians(config.final_rotation_step_deg)
    final_trans = config.final_translation_step * scorer.voxel_size
    per_sync = _moves_per_sync(scorer.device)
    while True:
        for moves in _batches(config.stencil_iterations, per_sync):
            for _ in range(moves):
                centre = motion.apply(scorer.centroid[None])[0]
                E = axis_angle_to_matrix(offsets[:, :3] * rot_step)
                R = E @ motion.R
                t = E @ (motion.t - centre) + centre + offsets[:, 3:] * trans_step
                best = scorer.fine(RigidMotion(R, t)).argmax()
                motion = _pick(RigidMotion(R, t), best)
            if not bool(best):  # the centre won (the moves after it stayed put)
                break
        if rot_step <= final_rot and trans_step <= final_trans:
            return motion
        rot_step = max(rot_step / 2, final_rot)
        trans_step = max(trans_step / 2, final_trans)
