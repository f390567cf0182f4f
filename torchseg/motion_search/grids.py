"""Candidate sets of the searches: signed ranges, balls and cubes of offsets, the uniform SO(3) grid.

Every set lists its candidates nearest zero (the initial guess) first, so that ties on a
plateau of the score keep the guess. ``like`` is anything with ``.device`` and ``.dtype``
(a ``_Scorer``): the sets are built where and as the scores are.
"""

from __future__ import annotations

import math

import torch

from ..errors import ShapeError

# super-Fibonacci spiral constants (Alexa, CVPR 2022): sqrt(2) and the root of x^4 = x + 4
_PHI = math.sqrt(2.0)
_PSI = 1.533751168755204288118041


def _signed_range(n: int, step: float, like) -> torch.Tensor:
    """(2n+1,) values 0, +step, -step, 2 step, ...: nearest zero first (ties keep the guess)."""
    k = torch.arange(1, n + 1, device=like.device, dtype=like.dtype)
    return torch.cat([torch.zeros(1, device=like.device, dtype=like.dtype),
                      torch.stack([k, -k], 1).reshape(-1)]) * step


def _cube(radius: float, step: float, like) -> torch.Tensor:
    """Grid points (T, 3) of spacing ``step`` in the cube [-radius, radius]^3, nearest 0 first."""
    n = int(math.floor(radius / step + 1e-9))
    axis = torch.arange(-n, n + 1, device=like.device, dtype=like.dtype) * step
    pts = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    return pts[torch.argsort(pts.norm(dim=-1), stable=True)]


def _ball(radius: float, step: float, like) -> torch.Tensor:
    """Grid points (M, 3) of spacing ``step`` within ``radius`` of 0, nearest 0 first."""
    pts = _cube(radius, step, like)  # a stable sort then a filter keeps the order of a filter then a stable sort
    return pts[pts.norm(dim=-1) <= radius + 1e-9]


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


def _so3_grid(n: int, like) -> torch.Tensor:
    return so3_grid(n, device=like.device, dtype=like.dtype)


def _quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (*, 4) as (x, y, z, w) to rotation matrices (*, 3, 3)."""
    x, y, z, w = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], -1).reshape(*q.shape[:-1], 3, 3)
