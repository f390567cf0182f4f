"""Rigid motions ``X' = R @ X + t`` batched over any leading dimensions, and Kabsch.

Transforms are named by frame: ``frame_k_from_ref`` maps reference-frame world points
to frame k. ``a.compose(b)`` is ``a ∘ b`` (apply b first), as ``a_from_b ∘ b_from_c``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .errors import ShapeError, check_shape


@dataclass(frozen=True)
class RigidMotion:
    """Rotations R (*, 3, 3) and translations t (*, 3)."""

    R: torch.Tensor
    t: torch.Tensor

    def __post_init__(self):
        check_shape("R", self.R, ("*", 3, 3))
        check_shape("t", self.t, ("*", 3))
        if self.R.shape[:-2] != self.t.shape[:-1]:
            raise ShapeError(
                f"RigidMotion: R (*, 3, 3) and t (*, 3) need the same batch shape, "
                f"got {tuple(self.R.shape)} and {tuple(self.t.shape)}"
            )

    @classmethod
    def identity(cls, *batch: int, device=None, dtype=torch.float32) -> RigidMotion:
        R = torch.eye(3, device=device, dtype=dtype).expand(*batch, 3, 3).clone()
        return cls(R, torch.zeros(*batch, 3, device=device, dtype=dtype))

    @classmethod
    def from_matrix(cls, T: torch.Tensor) -> RigidMotion:
        """From homogeneous matrices (*, 4, 4) or (*, 3, 4)."""
        if T.shape[-2:] not in ((4, 4), (3, 4)):
            raise ShapeError(f"T: expected shape (*, 4, 4) or (*, 3, 4), got {tuple(T.shape)}")
        return cls(T[..., :3, :3], T[..., :3, 3])

    @property
    def batch_shape(self) -> torch.Size:
        return self.t.shape[:-1]

    @property
    def device(self) -> torch.device:
        return self.t.device

    @property
    def dtype(self) -> torch.dtype:
        return self.t.dtype

    def to(self, device=None, dtype=None) -> RigidMotion:
        return RigidMotion(self.R.to(device=device, dtype=dtype), self.t.to(device=device, dtype=dtype))

    def __getitem__(self, index) -> RigidMotion:
        if not isinstance(index, tuple):
            index = (index,)
        return RigidMotion(self.R[index], self.t[index])

    def matrix(self) -> torch.Tensor:
        """Homogeneous matrices (*, 4, 4)."""
        T = torch.zeros(*self.batch_shape, 4, 4, device=self.device, dtype=self.dtype)
        T[..., :3, :3] = self.R
        T[..., :3, 3] = self.t
        T[..., 3, 3] = 1
        return T

    def apply(self, X: torch.Tensor) -> torch.Tensor:
        """Move points X (*, N, 3) (batch broadcast against the motion's): R @ X + t."""
        return X @ self.R.transpose(-1, -2) + self.t.unsqueeze(-2)

    def compose(self, other: RigidMotion) -> RigidMotion:
        """``self ∘ other``: apply ``other`` first."""
        R = self.R @ other.R
        t = (self.R @ other.t.unsqueeze(-1)).squeeze(-1) + self.t
        return RigidMotion(R, t)

    def inverse(self) -> RigidMotion:
        Rt = self.R.transpose(-1, -2)
        return RigidMotion(Rt, -(Rt @ self.t.unsqueeze(-1)).squeeze(-1))

    def rotation_angle(self) -> torch.Tensor:
        """Rotation angle in radians, (*,)."""
        return rotation_angle(self.R)

    @staticmethod
    def stack(motions: list[RigidMotion], dim: int = 0) -> RigidMotion:
        return RigidMotion(torch.stack([m.R for m in motions], dim), torch.stack([m.t for m in motions], dim))


def rotation_angle(R: torch.Tensor) -> torch.Tensor:
    """Angle of rotations R (*, 3, 3) in radians (*,), stable near 0 and pi."""
    check_shape("R", R, ("*", 3, 3))
    cos = (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    skew = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = skew.norm(dim=-1) / 2
    return torch.atan2(sin, cos)


def motion_error(estimate: RigidMotion, truth: RigidMotion, centre: torch.Tensor | None = None):
    """Rotation error (radians) and translation error (metres) between two motions.

    The translation error is measured at ``centre`` (*, 3) when given (the segment's
    centroid: what a user sees), else at the world origin. Returns two (*,) tensors.
    """
    rot = rotation_angle(estimate.R.transpose(-1, -2) @ truth.R)
    if centre is None:
        trans = (estimate.t - truth.t).norm(dim=-1)
    else:
        c = centre.unsqueeze(-2)
        trans = (estimate.apply(c) - truth.apply(c)).squeeze(-2).norm(dim=-1)
    return rot, trans


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues: rotation vectors (*, 3) (axis * angle, radians) to matrices (*, 3, 3)."""
    check_shape("axis_angle", axis_angle, ("*", 3))
    angle = axis_angle.norm(dim=-1, keepdim=True)
    small = angle < 1e-8
    axis = axis_angle / torch.where(small, torch.ones_like(angle), angle)
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    Kx = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*axis.shape[:-1], 3, 3)
    s = torch.sin(angle)[..., None]
    c = torch.cos(angle)[..., None]
    eye = torch.eye(3, device=axis_angle.device, dtype=axis_angle.dtype)
    R = eye + s * Kx + (1 - c) * (Kx @ Kx)
    # first-order form near zero keeps the map differentiable there
    ax = axis_angle
    K0 = torch.stack(
        [zero, -ax[..., 2], ax[..., 1], ax[..., 2], zero, -ax[..., 0], -ax[..., 1], ax[..., 0], zero], -1
    ).reshape(*ax.shape[:-1], 3, 3)
    return torch.where(small[..., None], eye + K0, R)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (*, 3, 3) to rotation vectors (*, 3)."""
    check_shape("R", R, ("*", 3, 3))
    angle = rotation_angle(R)
    skew = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = torch.sin(angle)
    near_pi = angle > math.pi - 1e-3
    axis = skew / (2 * torch.where(sin.abs() < 1e-12, torch.ones_like(sin), sin))[..., None]
    # near pi the skew part vanishes: take the axis from the symmetric part instead
    sym = (R + torch.eye(3, device=R.device, dtype=R.dtype)) / 2
    col = sym.diagonal(dim1=-2, dim2=-1).argmax(-1)
    axis_pi = torch.gather(sym, -1, col[..., None, None].expand(*col.shape, 3, 1)).squeeze(-1)
    axis_pi = axis_pi / axis_pi.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    sign = torch.sign((axis_pi * skew).sum(-1, keepdim=True))
    axis_pi = axis_pi * torch.where(sign == 0, torch.ones_like(sign), sign)
    axis = torch.where(near_pi[..., None], axis_pi, axis)
    small = angle < 1e-8
    return torch.where(small[..., None], skew / 2, axis * angle[..., None])


def kabsch(source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None) -> RigidMotion:
    """Weighted least-squares rigid motion taking ``source`` onto ``target``.

    source, target: (*, N, 3); weights: (*, N) non-negative or None. Closed form by SVD,
    never a reflection. Returns a RigidMotion (*,) with ``target ≈ R @ source + t``.
    At least three non-collinear points with positive weight are needed for a unique
    answer; fewer give a valid but arbitrary rotation about the degenerate axis.
    """
    check_shape("source", source, ("*", "N", 3))
    check_shape("target", target, ("*", "N", 3))
    if source.shape != target.shape:
        raise ShapeError(f"kabsch: source and target must match, got {tuple(source.shape)} and {tuple(target.shape)}")
    if weights is None:
        weights = torch.ones(source.shape[:-1], device=source.device, dtype=source.dtype)
    check_shape("weights", weights, tuple(source.shape[:-1]))
    w = weights.to(source.dtype).clamp_min(0)
    wsum = w.sum(-1, keepdim=True).clamp_min(torch.finfo(source.dtype).tiny)
    mu_s = (w[..., None] * source).sum(-2) / wsum
    mu_t = (w[..., None] * target).sum(-2) / wsum
    S = source - mu_s[..., None, :]
    T = target - mu_t[..., None, :]
    H = (w[..., None] * S).transpose(-1, -2) @ T  # (*, 3, 3)
    U, _, Vh = torch.linalg.svd(H)
    V = Vh.transpose(-1, -2)
    d = torch.sign(torch.linalg.det(V @ U.transpose(-1, -2)))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    R = V @ D @ U.transpose(-1, -2)
    t = mu_t - (R @ mu_s.unsqueeze(-1)).squeeze(-1)
    return RigidMotion(R, t)
