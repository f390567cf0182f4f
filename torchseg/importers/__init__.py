"""Readers of other tools' camera calibrations, for ``python -m torchseg.convert``.

Each ``read(path) -> list[CameraCalibration]`` returns the cameras in FORMAT.md's convention:
OpenCV pinhole + distortion, world to camera ``x_cam = R @ X + t``, pixel (0, 0) at the
centre of the top-left pixel, the file's own world and units (``panoptic``: cm -> m). What
each format stores and how it is turned into that is said in its module:

| format | module | file(s) |
|---|---|---|
| EasyMocap | ``easymocap`` | ``intri.yml`` + ``extri.yml`` (OpenCV FileStorage) |
| COLMAP | ``colmap`` | ``cameras.txt`` + ``images.txt``, or ``cameras.bin`` + ``images.bin`` |
| nerfstudio / instant-ngp | ``nerfstudio`` | ``transforms.json`` |
| CMU Panoptic | ``panoptic`` | ``calibration_<sequence>.json`` |

Malformed or unsupported input raises ``SceneError`` naming the file and the field.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..errors import SceneError


class CameraCalibration(NamedTuple):
    """One camera, float64 numpy, FORMAT.md's convention."""

    name: str
    K: np.ndarray
    """(3, 3) intrinsics, pixel (0, 0) = centre of the top-left pixel"""
    R: np.ndarray
    """(3, 3) world to camera rotation"""
    t: np.ndarray
    """(3,) world to camera translation (m)"""
    dist: np.ndarray
    """(D,) OpenCV distortion (k1, k2, p1, p2[, k3[, k4, k5, k6]])"""
    resolution: tuple[int, int] | None
    """(width, height), or None where the format does not store it (taken from the masks)"""


def read_calibration(kind: str, path: str | Path) -> list[CameraCalibration]:
    """The cameras of a calibration in format ``kind`` (one of ``FORMATS``) at ``path``."""
    from . import colmap, easymocap, nerfstudio, panoptic

    readers = {"easymocap": easymocap.read, "colmap": colmap.read, "nerfstudio": nerfstudio.read,
               "panoptic": panoptic.read}
    if kind not in readers:
        raise SceneError(path, "calibration", f"expected a format in {sorted(readers)}, got {kind!r}")
    cameras = readers[kind](Path(path))
    if not cameras:
        raise SceneError(path, "cameras", "expected at least one camera, got none")
    seen = set()
    for cam in cameras:
        if cam.name in seen:
            raise SceneError(path, "name", f"expected distinct camera names, got {cam.name!r} twice")
        seen.add(cam.name)
    return cameras


FORMATS = ("colmap", "easymocap", "nerfstudio", "panoptic")


def names_from_files(files: list[str]) -> list[str]:
    """Camera names from image file names: the stems (``cam00.png`` -> ``cam00``), or, where two
    stems are equal (``cam00/000000.png``, ``cam01/000000.png``), the folders holding them."""
    paths = [Path(f.replace("\\", "/")) for f in files]
    stems = [p.stem for p in paths]
    if len(set(stems)) == len(stems):
        return stems
    return [p.parent.name or p.stem for p in paths]


def check_rotation(R: np.ndarray, file: Path, field: str, tolerance: float = 1e-4) -> np.ndarray:
    """Return ``R`` if it is a rotation, else raise ``SceneError``."""
    error = np.abs(R @ R.T - np.eye(3)).max()
    if not np.isfinite(R).all() or error > tolerance or np.linalg.det(R) <= 0:
        raise SceneError(file, field, f"expected a rotation (R R^T = I to {tolerance}, det +1), got "
                                      f"|R R^T - I| = {error:.3g}, det {np.linalg.det(R):.6g}")
    return R


def quaternion_to_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    """(3, 3) rotation of the Hamilton quaternion w + xi + yj + zk (normalised first)."""
    q = np.array([w, x, y, z], dtype=np.float64)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
