"""EasyMocap calibration: ``intri.yml`` and ``extri.yml`` (OpenCV FileStorage YAML).

``intri.yml``: ``names`` (the camera names), ``K_<name>`` (3x3) and ``dist_<name>`` (1x5,
OpenCV k1 k2 p1 p2 k3), optionally ``H_<name>``/``W_<name>``. ``extri.yml``: ``R_<name>``, a
3x1 **Rodrigues vector**, ``Rot_<name>``, the same rotation as a 3x3 matrix, and ``T_<name>``
(3x1), world to camera ``x = R X + T`` in metres. Where both rotations are given they must
agree (the matrix is used); OpenCV's pixel convention, as FORMAT.md's. The image size is not
stored unless ``H_``/``W_`` are: it then comes from the masks. Read with OpenCV.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import SceneError
from . import CameraCalibration, check_rotation

#: Largest entry of |Rot - Rodrigues(R)| accepted where a camera gives both.
ROTATION_AGREEMENT = 1e-5


def read(path: Path) -> list[CameraCalibration]:
    """Cameras of the ``intri.yml``/``extri.yml`` pair in the folder ``path``."""
    import cv2

    intri, extri = _open(path / "intri.yml"), _open(path / "extri.yml")
    names_node = intri[1].getNode("names")
    if names_node.empty():
        raise SceneError(intri[0], "names", "missing (the list of camera names)")
    names = [names_node.at(i).string() or str(int(names_node.at(i).real())) for i in range(names_node.size())]
    out = []
    for name in names:
        K = _matrix(intri, f"K_{name}", (3, 3))
        dist = _matrix(intri, f"dist_{name}", None).reshape(-1)
        T = _matrix(extri, f"T_{name}", (3, 1)).reshape(3)
        rot = _matrix(extri, f"Rot_{name}", (3, 3), required=False)
        rvec = _matrix(extri, f"R_{name}", (3, 1), required=False)
        if rot is None and rvec is None:
            raise SceneError(extri[0], f"R_{name}", f"camera {name!r}: missing (give R_{name} or Rot_{name})")
        if rvec is not None:
            from_rvec = cv2.Rodrigues(rvec)[0]
            if rot is not None and np.abs(rot - from_rvec).max() > ROTATION_AGREEMENT:
                raise SceneError(extri[0], f"Rot_{name}", f"camera {name!r}: expected the rotation of the Rodrigues "
                                                          f"vector R_{name}, got a difference of "
                                                          f"{np.abs(rot - from_rvec).max():.3g}")
            rot = from_rvec if rot is None else rot
        check_rotation(rot, extri[0], f"Rot_{name}")
        if dist.size not in (4, 5, 8, 12, 14):
            raise SceneError(intri[0], f"dist_{name}", f"camera {name!r}: expected 4, 5, 8, 12 or 14 coefficients, "
                                                       f"got {dist.size}")
        h, w = _scalar(intri, f"H_{name}"), _scalar(intri, f"W_{name}")
        resolution = (int(w), int(h)) if h and w else None
        out.append(CameraCalibration(name, K, rot, T, dist, resolution))
    return out


def _open(file: Path):
    import cv2

    if not file.is_file():
        raise SceneError(file, None, "expected an OpenCV FileStorage file, got no such file")
    try:
        fs = cv2.FileStorage(str(file), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as e:  # OpenCV's parser raises SystemError from its bindings
        raise SceneError(file, None, f"expected an OpenCV FileStorage file, got one OpenCV cannot parse: "
                                     f"{str(e).strip().splitlines()[-1]}") from None
    if not fs.isOpened():
        raise SceneError(file, None, "expected an OpenCV FileStorage file, got one OpenCV cannot open")
    return file, fs


def _matrix(source, key: str, shape, required: bool = True):
    file, fs = source
    node = fs.getNode(key)
    if node.empty():
        if required:
            raise SceneError(file, key, "missing")
        return None
    m = node.mat()
    if m is None or (shape is not None and m.shape != shape):
        got = None if m is None else m.shape
        raise SceneError(file, key, f"expected an opencv-matrix of shape {shape}, got {got}")
    return np.asarray(m, dtype=np.float64)


def _scalar(source, key: str):
    node = source[1].getNode(key)
    return None if node.empty() else node.real()
