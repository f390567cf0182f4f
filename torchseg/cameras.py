"""Calibrated cameras as batched tensors (OpenCV model), projection through kornia.

World to camera: ``x_cam = R @ X + t``; pixel = ``K @ distort(x_cam / z)``; pixel (0, 0)
is the centre of the top-left pixel, u to the right (column), v down (row).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from kornia.geometry.calibration import distort_points, undistort_points
from kornia.geometry.epipolar import KRt_from_projection, projection_from_KRt

from .errors import ShapeError, check_shape

#: OpenCV's accepted lengths of the distortion vector (k1, k2, p1, p2[, k3[, ...]]).
DIST_LENGTHS = (4, 5, 8, 12, 14)


@dataclass(frozen=True)
class Cameras:
    """C cameras: K (C, 3, 3), R (C, 3, 3), t (C, 3), dist (C, D) with D in 4, 5, 8, 12, 14.

    ``names`` (C,) and ``resolution`` (C,) of (width, height) are plain Python.
    """

    names: tuple[str, ...]
    K: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    dist: torch.Tensor
    resolution: tuple[tuple[int, int], ...]

    def __post_init__(self):
        C = len(self.names)
        check_shape("K", self.K, (C, 3, 3))
        check_shape("R", self.R, (C, 3, 3))
        check_shape("t", self.t, (C, 3))
        check_shape("dist", self.dist, (C, None))
        if self.dist.shape[1] not in DIST_LENGTHS:
            raise ShapeError(f"dist: expected (C, D) with D in {DIST_LENGTHS}, got {tuple(self.dist.shape)}")
        if len(self.resolution) != C:
            raise ShapeError(f"resolution: expected {C} (width, height) pairs, got {len(self.resolution)}")
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "resolution", tuple((int(w), int(h)) for w, h in self.resolution))

    # construction ------------------------------------------------------------------
    @classmethod
    def from_projection(cls, P: torch.Tensor, names, resolution, dist: torch.Tensor | None = None) -> Cameras:
        """Decompose projection matrices P (C, 3, 4) into K, R, t (kornia's RQ).

        The result has det R = +1, K[2, 2] = 1 and a positive focal length on both axes,
        so points in front of the camera have positive depth.
        """
        check_shape("P", P, ("C", 3, 4))
        K, R, t = KRt_from_projection(P)
        scale = K[:, 2:3, 2:3]
        K = K / scale
        if dist is None:
            dist = torch.zeros(P.shape[0], 5, device=P.device, dtype=P.dtype)
        return cls(tuple(names), K, R, t.squeeze(-1), dist, tuple(resolution))

    # basic properties --------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.names)

    @property
    def device(self) -> torch.device:
        return self.K.device

    @property
    def dtype(self) -> torch.dtype:
        return self.K.dtype

    @property
    def has_distortion(self) -> bool:
        return bool((self.dist != 0).any())

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W): the largest height and width over the cameras (silhouette tensors use it)."""
        return max(h for _, h in self.resolution), max(w for w, _ in self.resolution)

    def to(self, device=None, dtype=None) -> Cameras:
        m = {k: getattr(self, k).to(device=device, dtype=dtype) for k in ("K", "R", "t", "dist")}
        return Cameras(self.names, resolution=self.resolution, **m)

    def select(self, index) -> Cameras:
        """A subset of the cameras, by a list of indices."""
        index = list(index)
        return Cameras(
            tuple(self.names[i] for i in index), self.K[index], self.R[index], self.t[index],
            self.dist[index], tuple(self.resolution[i] for i in index),
        )

    def resolution_tensor(self) -> torch.Tensor:
        """(C, 2) of (width, height) on the cameras' device."""
        return torch.tensor(self.resolution, device=self.device, dtype=self.dtype)

    def projection_matrices(self) -> torch.Tensor:
        """P = K [R | t], (C, 3, 4), for undistorted pixels."""
        return projection_from_KRt(self.K, self.R, self.t.unsqueeze(-1))

    def centres(self) -> torch.Tensor:
        """Camera centres in world coordinates, (C, 3): ``-R^T t``."""
        return -(self.R.transpose(-1, -2) @ self.t.unsqueeze(-1)).squeeze(-1)

    # geometry ----------------------------------------------------------------------
    def to_camera(self, X: torch.Tensor) -> torch.Tensor:
        """World points X (*, N, 3) into every camera's frame: (*, C, N, 3)."""
        check_shape("X", X, ("*", "N", 3))
        R = self.R.to(X.dtype)
        t = self.t.to(X.dtype)
        return X.unsqueeze(-3) @ R.transpose(-1, -2) + t.unsqueeze(-2)  # (*, C, N, 3)

    def project(self, X: torch.Tensor, distort: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """Project world points X (*, N, 3) into all C views at once.

        Returns pixels (*, C, N, 2) (distorted when the cameras have distortion and
        ``distort``) and depths (*, C, N). Points at or behind a camera get finite but
        meaningless pixels; callers test ``depth > 0``.
        """
        Xc = self.to_camera(X)
        z = Xc[..., 2]
        zs = torch.where(z.abs() < 1e-12, torch.full_like(z, 1e-12), z)
        xn = Xc[..., :2] / zs.unsqueeze(-1)  # (*, C, N, 2) normalised image plane
        K = self.K.to(X.dtype)
        uv = xn * K[:, None, [0, 1], [0, 1]] + K[:, None, [0, 1], [2, 2]]  # fx x + cx, fy y + cy
        skew = torch.cat([xn[..., 1:2] * K[:, None, 0:1, 1], torch.zeros_like(xn[..., 1:2])], -1)
        uv = uv + skew  # u += s y
        if distort and self.has_distortion:
            uv = distort_points(uv, K, self.dist.to(X.dtype))
        return uv, z

    def undistort(self, uv: torch.Tensor, num_iters: int = 10) -> torch.Tensor:
        """Measured pixels (*, C, N, 2) to ideal pinhole pixels (*, C, N, 2) (kornia)."""
        check_shape("uv", uv, ("*", len(self), "N", 2))
        if not self.has_distortion:
            return uv
        return undistort_points(uv, self.K.to(uv.dtype), self.dist.to(uv.dtype), num_iters=num_iters)

    def pixel_rays(self, uv: torch.Tensor) -> torch.Tensor:
        """Unit world directions (C, N, 3) of the rays through measured pixels uv (C, N, 2)."""
        check_shape("uv", uv, (len(self), "N", 2))
        ideal = self.undistort(uv)
        K = self.K.to(uv.dtype)
        ones = torch.ones_like(ideal[..., :1])
        pix = torch.cat([ideal, ones], -1)  # (C, N, 3)
        d_cam = torch.linalg.solve(K.unsqueeze(1), pix.unsqueeze(-1)).squeeze(-1)
        d = d_cam @ self.R.to(uv.dtype)  # R^T d_cam, row form
        return d / d.norm(dim=-1, keepdim=True)

    def in_image(self, uv: torch.Tensor) -> torch.Tensor:
        """Whether pixels (*, C, N, 2) fall on each camera's image (rounded to the pixel grid)."""
        res = self.resolution_tensor().to(uv.dtype)  # (C, 2)
        r = torch.round(uv)
        return ((r >= 0) & (r <= res[:, None, :] - 1)).all(-1)


def look_at(eye: torch.Tensor, target: torch.Tensor, up: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """World-to-camera R (C, 3, 3), t (C, 3) for cameras at ``eye`` (C, 3) looking at ``target`` (C, 3).

    OpenCV axes: z forward, x right, y down; ``up`` (3,) is the world up direction.
    """
    check_shape("eye", eye, ("C", 3))
    check_shape("target", target, ("C", 3))
    z = target - eye
    z = z / z.norm(dim=-1, keepdim=True)
    up = up.to(eye).expand_as(z)
    x = torch.linalg.cross(-up, z)  # right = down x forward
    x = x / x.norm(dim=-1, keepdim=True)
    y = torch.linalg.cross(z, x)
    R = torch.stack([x, y, z], dim=-2)
    t = -(R @ eye.unsqueeze(-1)).squeeze(-1)
    return R, t
