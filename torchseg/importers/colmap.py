"""COLMAP sparse model: ``cameras.txt`` + ``images.txt``, or ``cameras.bin`` + ``images.bin``.

``images``: per registered image ``QW QX QY QZ TX TY TZ CAMERA_ID NAME``, the **world to
camera** rotation as a Hamilton quaternion, scalar first, and translation:
``x = R(q) X + T``. ``cameras``: ``MODEL WIDTH HEIGHT PARAMS``; supported models and their
OpenCV distortion (k1, k2, p1, p2[, k3, k4, k5, k6]):

| model | params | distortion |
|---|---|---|
| SIMPLE_PINHOLE | f, cx, cy | none |
| PINHOLE | fx, fy, cx, cy | none |
| SIMPLE_RADIAL | f, cx, cy, k | (k, 0, 0, 0) |
| RADIAL | f, cx, cy, k1, k2 | (k1, k2, 0, 0) |
| OPENCV | fx, fy, cx, cy, k1, k2, p1, p2 | (k1, k2, p1, p2) |
| FULL_OPENCV | fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6 | the same 8 |

Fisheye and other models are refused by name. COLMAP puts pixel (0, 0) at the top-left
*corner* of the image: the principal point moves by -0.5 px to FORMAT.md's centre
convention. One image per camera: its name is the image's file stem, or its folder where
stems repeat (``cam00/000000.jpg``). The model's world and scale are kept.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from ..errors import SceneError
from . import CameraCalibration, intrinsics, names_from_files, quaternion_to_matrix

#: COLMAP model id -> (name, number of params)
MODELS = {0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5), 4: ("OPENCV", 8),
          5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5), 8: ("SIMPLE_RADIAL_FISHEYE", 4),
          9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12), 11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16)}
_COUNTS = dict(MODELS.values())
SUPPORTED = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")
#: COLMAP's pixel origin (image corner) minus FORMAT.md's (centre of the top-left pixel), in px.
PIXEL_OFFSET = 0.5


def read(path: Path) -> list[CameraCalibration]:
    """Cameras of the COLMAP model in the folder ``path`` (text preferred where both exist)."""
    if (path / "cameras.txt").is_file() and (path / "images.txt").is_file():
        cameras_file, images_file = path / "cameras.txt", path / "images.txt"
        cameras, images = _cameras_txt(cameras_file), _images_txt(images_file)
    elif (path / "cameras.bin").is_file() and (path / "images.bin").is_file():
        cameras_file, images_file = path / "cameras.bin", path / "images.bin"
        cameras, images = _cameras_bin(cameras_file), _images_bin(images_file)
    else:
        raise SceneError(path, "model", "expected a COLMAP model folder with cameras.txt + images.txt or "
                                        "cameras.bin + images.bin, got neither pair")
    names = names_from_files([name for *_, name in images])
    out = []
    for name, (q, T, camera_id, image_name) in zip(names, images):
        if camera_id not in cameras:
            raise SceneError(images_file, "CAMERA_ID", f"image {image_name!r}: camera {camera_id} is not in "
                                                       f"{cameras_file.name}")
        model, width, height, params = cameras[camera_id]
        K, dist = _intrinsics(model, params, cameras_file, camera_id)
        out.append(CameraCalibration(name, K, quaternion_to_matrix(*q), np.asarray(T, dtype=np.float64), dist,
                                     (width, height)))
    return out


def _intrinsics(model: str, p, file: Path, camera_id: int):
    if model not in SUPPORTED:
        raise SceneError(file, "MODEL", f"camera {camera_id}: expected one of {list(SUPPORTED)}, got {model}")
    p = [float(v) for v in p]
    if model == "SIMPLE_PINHOLE":
        fx, cx, cy = p
        fy, dist = fx, np.zeros(4)
    elif model == "PINHOLE":
        fx, fy, cx, cy = p
        dist = np.zeros(4)
    elif model == "SIMPLE_RADIAL":
        fx, cx, cy, k = p
        fy, dist = fx, np.array([k, 0, 0, 0])
    elif model == "RADIAL":
        fx, cx, cy, k1, k2 = p
        fy, dist = fx, np.array([k1, k2, 0, 0])
    else:  # OPENCV, and FULL_OPENCV: OpenCV's rational model, in the same order
        fx, fy, cx, cy = p[:4]
        dist = np.array(p[4:])
    return intrinsics(fx, fy, cx - PIXEL_OFFSET, cy - PIXEL_OFFSET), dist


def _lines(file: Path) -> list[str]:
    try:
        text = file.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise SceneError(file, None, f"expected a readable text file, got {type(e).__name__}: {e}") from e
    return [line.strip() for line in text.splitlines() if not line.lstrip().startswith("#")]


def _cameras_txt(file: Path) -> dict:
    out = {}
    for n, line in enumerate(_lines(file)):
        if not line:
            continue
        tok = line.split()
        try:
            camera_id, model, width, height = int(tok[0]), tok[1], int(tok[2]), int(tok[3])
            params = [float(v) for v in tok[4:]]
        except (IndexError, ValueError):
            raise SceneError(file, f"line {n + 1}",
                             f"expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[], got {line!r}") from None
        if model in _COUNTS and len(params) != _COUNTS[model]:
            raise SceneError(file, "PARAMS", f"camera {camera_id}: model {model} takes {_COUNTS[model]} params, "
                                             f"got {len(params)}")
        out[camera_id] = (model, width, height, params)
    return out


def _images_txt(file: Path) -> list:
    lines = _lines(file)
    while lines and not lines[-1]:
        lines.pop()
    out = []
    for n in range(0, len(lines), 2):  # a header line, then the (maybe empty) line of its 2-D points
        tok = lines[n].split()
        try:
            q = [float(v) for v in tok[1:5]]
            T = [float(v) for v in tok[5:8]]
            camera_id, name = int(tok[8]), " ".join(tok[9:])
        except (IndexError, ValueError):
            raise SceneError(file, f"image line {n // 2 + 1}",
                             f"expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {lines[n]!r}") from None
        if not name:
            raise SceneError(file, "NAME", f"image line {n // 2 + 1}: missing")
        out.append((q, T, camera_id, name))
    return out


class _Reader:
    def __init__(self, file: Path):
        self.file = file
        try:
            self.data = file.read_bytes()
        except OSError as e:
            raise SceneError(file, None, f"expected a readable file, got {type(e).__name__}: {e}") from e
        self.at = 0

    def take(self, fmt: str):
        size = struct.calcsize(fmt)
        if self.at + size > len(self.data):
            raise SceneError(self.file, "binary", f"expected more data at byte {self.at}, got the end of the file")
        values = struct.unpack_from(fmt, self.data, self.at)
        self.at += size
        return values

    def string(self) -> str:
        end = self.data.find(b"\0", self.at)
        if end < 0:
            raise SceneError(self.file, "NAME", f"expected a NUL-terminated name at byte {self.at}, got none")
        text = self.data[self.at:end].decode("utf-8", errors="replace")
        self.at = end + 1
        return text


def _cameras_bin(file: Path) -> dict:
    r = _Reader(file)
    out = {}
    for _ in range(r.take("<Q")[0]):
        camera_id, model_id, width, height = r.take("<iiQQ")
        if model_id not in MODELS:
            raise SceneError(file, "MODEL", f"camera {camera_id}: unknown model id {model_id}")
        model, count = MODELS[model_id]
        out[camera_id] = (model, int(width), int(height), list(r.take(f"<{count}d")))
    return out


def _images_bin(file: Path) -> list:
    r = _Reader(file)
    out = []
    for _ in range(r.take("<Q")[0]):
        _, qw, qx, qy, qz, tx, ty, tz, camera_id = r.take("<i7di")
        name = r.string()
        points = r.take("<Q")[0]
        r.take(f"<{points * 24}x")  # skipped: x, y (double) and point3D id (int64) of each 2-D point
        out.append(([qw, qx, qy, qz], [tx, ty, tz], camera_id, name))
    return out
