"""nerfstudio / instant-ngp ``transforms.json``.

Intrinsics ``fl_x, fl_y, cx, cy, w, h`` (instant-ngp may give ``camera_angle_x``/``_y``
instead of focal lengths) and distortion ``k1, k2, k3, k4, p1, p2``, at the top level
(shared) or in each frame (per frame wins). Each entry of ``frames`` is one camera:
``file_path`` names it (the file stem, or its folder where stems repeat) and
``transform_matrix`` is its **camera to world** pose in **OpenGL axes**: x right, **y up**,
the camera looking down **-z**. To OpenCV's (y down, looking down +z) the camera's y and z
axes flip: ``cam_to_world_cv = transform_matrix @ diag(1, -1, -1, 1)``, then ``R`` is its
rotation transposed and ``t = -R c``. Pixel (0, 0) is the top-left *corner* in nerfstudio (a
ray through pixel i passes through i + 0.5): cx, cy move by -0.5 px. ``camera_model``
``OPENCV`` (or ``PINHOLE``) is read as OpenCV's k1, k2, p1, p2, k3 and refused where
``k4`` is set (nerfstudio's k4 is an r^8 term OpenCV lacks); fisheye and equirectangular
models are refused. The world is kept as written (nerfstudio's ``applied_transform``, if
any, is not undone).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..errors import SceneError
from . import CameraCalibration, check_rotation, intrinsics, names_from_files

SUPPORTED = ("OPENCV", "PINHOLE")
#: OpenGL camera axes -> OpenCV camera axes (y and z flip).
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
#: nerfstudio's pixel origin (image corner) minus FORMAT.md's (centre of the top-left pixel), in px.
PIXEL_OFFSET = 0.5


def read(path: Path) -> list[CameraCalibration]:
    """Cameras of ``transforms.json`` (the file, or a folder holding it)."""
    file = path / "transforms.json" if path.is_dir() else path
    try:
        data = json.loads(file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SceneError(file, None, f"expected a readable transforms.json, got {type(e).__name__}: {e}") from e
    frames = data.get("frames") if isinstance(data, dict) else None
    if not isinstance(frames, list) or not frames:
        raise SceneError(file, "frames", "expected a non-empty list of frames (one per camera)")
    try:
        names = names_from_files([str(f["file_path"]) for f in frames])
    except (KeyError, TypeError):
        raise SceneError(file, "frames[].file_path", "expected a file_path in every frame") from None
    out = []
    for i, (name, frame) in enumerate(zip(names, frames)):
        where = f"frames[{i}]"

        def get(key, default=None):
            return frame.get(key, data.get(key, default))  # noqa: B023 - used inside this iteration only

        model = get("camera_model", "OPENCV")
        if model not in SUPPORTED:
            raise SceneError(file, f"{where}.camera_model", f"camera {name!r}: expected one of {list(SUPPORTED)}, "
                                                            f"got {model!r}")
        try:
            w, h = int(get("w")), int(get("h"))
            if get("fl_x") is not None:
                fx = float(get("fl_x"))
            else:
                fx = 0.5 * w / math.tan(0.5 * float(get("camera_angle_x")))
            if get("fl_y") is not None:
                fy = float(get("fl_y"))
            elif get("camera_angle_y") is not None:
                fy = 0.5 * h / math.tan(0.5 * float(get("camera_angle_y")))
            else:
                fy = fx
            cx, cy = float(get("cx", w / 2)), float(get("cy", h / 2))
            k1, k2, k3, k4, p1, p2 = (float(get(k, 0.0)) for k in ("k1", "k2", "k3", "k4", "p1", "p2"))
            pose = np.asarray(frame["transform_matrix"], dtype=np.float64)
        except KeyError as e:
            raise SceneError(file, f"{where}.{e.args[0]}", f"camera {name!r}: missing") from None
        except (TypeError, ValueError) as e:
            raise SceneError(file, where, f"camera {name!r}: expected w, h, fl_x (or camera_angle_x) and a 4x4 "
                                          f"transform_matrix, got {type(e).__name__}: {e}") from None
        if k4 != 0:
            raise SceneError(file, f"{where}.k4", f"camera {name!r}: expected k4 = 0 (no OpenCV equivalent), got {k4}")
        if pose.shape not in ((4, 4), (3, 4)):
            raise SceneError(file, f"{where}.transform_matrix", f"camera {name!r}: expected a 4x4 matrix, "
                                                                f"got shape {pose.shape}")
        cam_to_world = (np.vstack([pose[:3], [0, 0, 0, 1]]) @ GL_TO_CV)[:3]
        R = check_rotation(cam_to_world[:, :3].T, file, f"{where}.transform_matrix")
        t = -R @ cam_to_world[:, 3]
        dist = np.array([k1, k2, p1, p2, k3])
        out.append(CameraCalibration(name, intrinsics(fx, fy, cx - PIXEL_OFFSET, cy - PIXEL_OFFSET), R, t, dist,
                                     (w, h)))
    return out
