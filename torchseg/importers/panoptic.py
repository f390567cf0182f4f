"""CMU Panoptic Studio calibration: ``calibration_<sequence>.json``.

``{"cameras": [{"name": "00_00", "type": "hd", "resolution": [1920, 1080], "K": 3x3,
"distCoef": [k1, k2, p1, p2, k3], "R": 3x3, "t": 3x1}, ...]}``. OpenCV's model and pixel
convention, world to camera ``x = R X + t`` - FORMAT.md's calibration.json is this layout -
but the world is in **centimetres**: ``t`` is divided by 100. The studio has 480 VGA, 31 HD
and 10 Kinect cameras; ``convert --cameras`` picks the ones with masks (e.g. ``00_*``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import SceneError
from . import CameraCalibration, check_rotation

#: Panoptic's world unit (cm) in metres.
UNIT = 0.01


def read(path: Path) -> list[CameraCalibration]:
    """Cameras of a Panoptic calibration JSON file (or of the only ``calibration_*.json`` in a folder)."""
    file = _find(path)
    try:
        data = json.loads(file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SceneError(file, None, f"expected a readable JSON file, got {type(e).__name__}: {e}") from e
    entries = data.get("cameras") if isinstance(data, dict) else None
    if not isinstance(entries, list):
        raise SceneError(file, "cameras", f"expected a list of cameras, got {type(entries).__name__}")
    out = []
    for i, entry in enumerate(entries):
        where = f"cameras[{i}]"
        try:
            name = str(entry["name"])
            K = np.asarray(entry["K"], dtype=np.float64).reshape(3, 3)
            R = np.asarray(entry["R"], dtype=np.float64).reshape(3, 3)
            t = np.asarray(entry["t"], dtype=np.float64).reshape(3) * UNIT
            dist = np.asarray(entry.get("distCoef") or np.zeros(5), dtype=np.float64).reshape(-1)
            w, h = (int(v) for v in entry["resolution"])
        except KeyError as e:
            raise SceneError(file, f"{where}.{e.args[0]}", "missing") from None
        except (TypeError, ValueError) as e:
            raise SceneError(file, where, f"expected name, resolution [w, h], K 3x3, R 3x3, t 3x1 and distCoef, "
                                          f"got {type(e).__name__}: {e}") from None
        check_rotation(R, file, f"{where}.R")
        out.append(CameraCalibration(name, K, R, t, dist, (w, h)))
    return out


def _find(path: Path) -> Path:
    if path.is_file():
        return path
    found = sorted(path.glob("calibration_*.json")) if path.is_dir() else []
    if len(found) != 1:
        raise SceneError(path, "calibration", f"expected a Panoptic calibration JSON file or a folder holding one "
                                              f"calibration_*.json, got {len(found)} such files")
    return found[0]
