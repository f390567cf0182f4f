"""Scenes: calibration, silhouettes and observations of one capture, as tensors.

The folder layout is FORMAT.md's (``read_scene`` / ``write_scene``); the AMA-style
layout (``calibration/Camera{c}.Pmat.cal``, ``silhouettes/Silhouette{c}_{f:04d}.png``)
loads through the same ``read_scene``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import torch

from .cameras import Cameras
from .errors import ShapeError, check_shape


@dataclass(frozen=True)
class Scene:
    """One capture: F frames seen by C cameras, N observation points.

    - ``silhouettes`` (F, C, H, W) bool, (H, W) = ``cameras.image_size``; a camera with a
      smaller resolution is padded with False beyond its image.
    - ``point_ids`` (N,) strings; ``uv`` (F, C, N, 2) measured (distorted) pixels, NaN
      where not seen; ``visible`` (F, C, N) bool.
    - ``points3d`` (F, N, 3) or None: 3-D tracks given directly (``points3d.csv``), NaN
      where missing; used instead of triangulation when present.
    - ``bounds`` ((x0, y0, z0), (x1, y1, z1)) world box or None.
    """

    name: str
    frames: int
    reference_frame: int
    cameras: Cameras
    silhouettes: torch.Tensor
    point_ids: tuple[str, ...]
    uv: torch.Tensor
    visible: torch.Tensor
    points3d: torch.Tensor | None = None
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    path: Path | None = None

    def __post_init__(self):
        F, C, N = self.frames, len(self.cameras), len(self.point_ids)
        H, W = self.cameras.image_size
        check_shape("silhouettes", self.silhouettes, (F, C, H, W))
        if self.silhouettes.dtype != torch.bool:
            raise ShapeError(f"silhouettes: expected dtype torch.bool, got {self.silhouettes.dtype}")
        check_shape("uv", self.uv, (F, C, N, 2))
        check_shape("visible", self.visible, (F, C, N))
        if self.points3d is not None:
            check_shape("points3d", self.points3d, (F, N, 3))
        if not 0 <= self.reference_frame < F:
            raise ShapeError(f"reference_frame: expected 0 <= reference_frame < {F}, got {self.reference_frame}")
        object.__setattr__(self, "point_ids", tuple(self.point_ids))

    @property
    def device(self) -> torch.device:
        return self.silhouettes.device

    def to(self, device) -> Scene:
        return replace(
            self,
            cameras=self.cameras.to(device),
            silhouettes=self.silhouettes.to(device),
            uv=self.uv.to(device),
            visible=self.visible.to(device),
            points3d=None if self.points3d is None else self.points3d.to(device),
        )
