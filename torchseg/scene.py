"""Scenes: calibration, silhouettes and observations of one capture, as tensors.

The folder layout is FORMAT.md's (``read_scene`` / ``write_scene``); the AMA-style
layout (``calibration/Camera{c}.Pmat.cal``, ``silhouettes/Silhouette{c}_{f:04d}.png``)
loads through the same ``read_scene``.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import shutil
import uuid
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from PIL import Image

from .cameras import DIST_LENGTHS, Cameras
from .errors import SceneError, ShapeError, check_shape, plain

#: FORMAT.md: a grey (or alpha) value at or above this is object.
SILHOUETTE_THRESHOLD = 128
#: Largest entry of |R R^T - I| accepted for a rotation read from calibration.json.
ROTATION_TOLERANCE = 1e-4
#: Threads decoding or encoding silhouette PNGs (zlib and PIL's decoders release the GIL).
PNG_WORKERS = min(8, os.cpu_count() or 1)

OBSERVATION_COLUMNS = ("frame", "camera", "point", "u", "v")
POINTS3D_COLUMNS = ("frame", "point", "x", "y", "z")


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
    - ``absent`` (F, C) bool or None: views without a silhouette in a frame (a missing file, or one
      ``hull.screen_views`` left out); their silhouette there is all False and they abstain.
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
    absent: torch.Tensor | None = None
    frame_numbers: tuple[int, ...] | None = None
    """(F,) the capture's number of every frame when the scene is a part of it (``slice_frames``); None: 0..F-1"""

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
        if self.absent is not None:
            check_shape("absent", self.absent, (F, C))
            if self.absent.dtype != torch.bool:
                raise ShapeError(f"absent: expected dtype torch.bool, got {self.absent.dtype}")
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
            absent=None if self.absent is None else self.absent.to(device),
        )


# public API ------------------------------------------------------------------------

def read_scene(path: str | Path, device="cpu", dtype: torch.dtype = torch.float32) -> Scene:
    """Load a scene folder onto ``device``: FORMAT.md's layout, or the AMA-style one.

    The layout is detected: a folder without ``calibration.json`` but with
    ``calibration/Camera{c}.Pmat.cal`` files is AMA-style (see ``_read_ama``).
    Returns a ``Scene`` with silhouettes (F, C, H, W) bool, (H, W) = ``cameras.image_size``
    (smaller cameras padded with False), uv (F, C, N, 2) NaN where not seen, visible
    (F, C, N) and points3d (F, N, 3) NaN where missing (None without ``points3d.csv``).
    ``point_ids`` is the natural-sorted union of the ids of both CSV files (p2 < p10).
    A silhouette file missing for a camera in some frames (not all) is recorded in ``absent``
    (F, C) and that view abstains there (``hull.missing_silhouettes`` decides at the hull).
    Every malformed input raises ``SceneError`` naming the file and the field; reading
    writes nothing into the folder.
    """
    root = Path(path)
    if not root.is_dir():
        raise SceneError(root, None, "expected a scene folder, got no such directory")
    scene = _read_ama(root, dtype) if _is_ama(root) else _read_format(root, dtype)
    return scene if torch.device(device) == torch.device("cpu") else scene.to(device)


def write_scene(
    scene: Scene,
    path: str | Path,
    overwrite: bool = False,
    extra: Callable[[Path], None] | None = None,
) -> Path:
    """Write ``scene`` as a FORMAT.md folder at ``path``, atomically; returns the path.

    Everything is written into a temporary sibling folder, then ``extra(tmp_folder)``
    (when given) may add files there (e.g. ``ground_truth/``), then the folder is
    renamed to ``path``. A failure at any step leaves no folder behind (and, with
    ``overwrite``, the old folder in place). An existing ``path`` is refused unless
    ``overwrite``. observations.csv holds the visible entries only; points3d.csv is
    written when ``scene.points3d`` is set, ``bounds`` when set. A point never seen and
    without a 3-D position has no row anywhere, so it is not read back.
    """
    target = Path(path)
    _check_target(target, overwrite)
    _check_writable(scene)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.mkdir()  # not mkdtemp: that folder would keep mode 0700 after the rename
    try:
        _write_scene_json(scene, tmp / "scene.json")
        _write_calibration_json(scene.cameras, tmp / "calibration.json")
        _write_silhouettes(scene, tmp / "silhouettes")
        _write_observations(scene, tmp / "observations.csv")
        if scene.points3d is not None:
            _write_points3d(scene, tmp / "points3d.csv")
        if extra is not None:
            extra(tmp)
        _check_target(target, overwrite)
        _move_into_place(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target


# layouts ---------------------------------------------------------------------------

class _Meta(NamedTuple):
    """What scene.json holds; ``frames`` is None where an AMA scene.json leaves it out."""

    name: str
    frames: int | None
    reference_frame: int
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]] | None


class _Points(NamedTuple):
    point_ids: tuple[str, ...]
    uv: torch.Tensor
    visible: torch.Tensor
    points3d: torch.Tensor | None


def _read_format(root: Path, dtype: torch.dtype) -> Scene:
    meta = _read_scene_json(root / "scene.json", root.name, frames_required=True)
    cameras = _read_calibration_json(root / "calibration.json", dtype)
    frames = meta.frames
    folder = root / "silhouettes"
    last = max(_check_frame_count(folder / name, frames, root / "scene.json") for name in cameras.names)
    if last < frames - 1:  # the last frames have no image in any camera: scene.json and the images disagree
        raise SceneError(root / "scene.json", "frames", f"scene.json says frames = {frames} but no camera folder "
                                                        f"under silhouettes/ holds an image of frame {last + 1}")
    files = [[folder / name / f"{f:06d}.png" for name in cameras.names] for f in range(frames)]
    silhouettes, absent = _read_silhouettes(files, cameras.resolution, "calibration.json resolution")
    points = _read_points(root, cameras.names, frames, dtype, required=True)
    return _assemble(root, meta, frames, cameras, silhouettes, points, absent)


def _is_ama(root: Path) -> bool:
    calib = root / "calibration"
    return not (root / "calibration.json").exists() and calib.is_dir() and any(calib.glob("Camera*.Pmat.cal"))


def _read_ama(root: Path, dtype: torch.dtype) -> Scene:
    """The AMA-style layout: ``calibration/Camera{c}.Pmat.cal``, ``silhouettes/Silhouette{c}_{f:04d}.png``.

    Cameras are ordered by their number c (from 1) and named ``Camera{c}``; each
    ``.Pmat.cal`` holds a 3x4 projection matrix as whitespace-separated text, decomposed
    into K, R, t (no distortion). Frame 0 of the scene is the lowest-numbered silhouette
    file (file 1 where numbering starts at 1, file 0 where it starts at 0). scene.json is
    optional: without ``frames`` there, the frames are those found. Resolutions come from
    the images. observations.csv / points3d.csv are optional, with ``Camera{c}`` names.
    """
    scene_json = root / "scene.json"
    meta = (_read_scene_json(scene_json, root.name, frames_required=False) if scene_json.exists()
            else _Meta(root.name, None, 0, None))
    numbers, P = _read_pmat_files(root / "calibration")
    names = [f"Camera{c}" for c in numbers]
    folder = root / "silhouettes"
    found = {k: v for k, v in _ama_silhouette_files(folder).items() if k[0] in numbers}  # (c, index) -> path
    if not found:
        raise SceneError(folder, "silhouettes", "expected Silhouette{c}_{f:04d}.png files, got none")
    first = min(i for _, i in found)
    frames = meta.frames if meta.frames is not None else max(i for _, i in found) - first + 1
    extra = [(i, c) for c, i in found if i - first >= frames]
    if extra:
        i, c = min(extra)
        raise SceneError(
            scene_json, "frames",
            f"silhouettes/ holds {found[c, i].name} (frame {i - first}, numbering from {first}) "
            f"but scene.json says frames = {frames}",
        )
    files = [[found.get((c, f + first), folder / f"Silhouette{c}_{f + first:04d}.png") for c in numbers]
             for f in range(frames)]
    resolution = [_image_size(files[0][j]) for j in range(len(numbers))]
    cameras = _cameras_from_projections(torch.from_numpy(P), names, resolution, torch.zeros(len(names), 5))
    cameras = cameras.to(dtype=dtype)
    silhouettes, absent = _read_silhouettes(files, cameras.resolution, f"the size of {files[0][0].name}")
    points = _read_points(root, cameras.names, frames, dtype, required=False)
    return _assemble(root, meta, frames, cameras, silhouettes, points, absent)


def _assemble(root, meta: _Meta, frames: int, cameras: Cameras, silhouettes, points: _Points, absent) -> Scene:
    if not meta.reference_frame < frames:
        raise SceneError(root / "scene.json", "reference_frame",
                         f"expected 0 <= reference_frame < frames = {frames}, got {meta.reference_frame}")
    return Scene(
        name=meta.name, frames=frames, reference_frame=meta.reference_frame, cameras=cameras,
        silhouettes=silhouettes, point_ids=points.point_ids, uv=points.uv, visible=points.visible,
        points3d=points.points3d, bounds=meta.bounds, path=root, absent=absent,
    )


# scene.json ------------------------------------------------------------------------

def _read_json(file: Path):
    if not file.is_file():
        raise SceneError(file, None, "missing file")
    try:
        return json.loads(file.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SceneError(file, None, f"expected valid JSON, got {e}") from e


def _read_scene_json(file: Path, default_name: str, frames_required: bool) -> _Meta:
    data = _read_json(file)
    if not isinstance(data, dict):
        raise SceneError(file, None, f"expected a JSON object, got {type(data).__name__}")
    name = data.get("name", default_name)
    if not isinstance(name, str):
        raise SceneError(file, "name", f"expected a string, got {name!r}")
    if "frames" in data:
        frames = _integer(data["frames"], file, "frames", minimum=1)
    elif frames_required:
        raise SceneError(file, "frames", "missing (the number of frames, an integer >= 1)")
    else:
        frames = None
    reference = _integer(data.get("reference_frame", 0), file, "reference_frame", minimum=0)
    if frames is not None and reference >= frames:
        raise SceneError(file, "reference_frame",
                         f"expected 0 <= reference_frame < frames = {frames}, got {reference}")
    bounds = None
    if data.get("bounds") is not None:
        b = _array(data["bounds"], [(2, 3)], file, "bounds", "[[x0, y0, z0], [x1, y1, z1]]")
        if not (b[0] < b[1]).all():
            raise SceneError(file, "bounds", f"expected min < max on every axis, got min {b[0].tolist()}, "
                                             f"max {b[1].tolist()}")
        bounds = (tuple(b[0].tolist()), tuple(b[1].tolist()))
    return _Meta(name, frames, reference, bounds)


def _integer(value, file: Path, field: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise SceneError(file, field, f"expected an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise SceneError(file, field, f"expected an integer >= {minimum}, got {value}")
    return value


def _array(value, shapes: Sequence[tuple[int, ...]], file: Path, field: str, what: str) -> np.ndarray:
    """A finite float64 array of one of ``shapes`` from JSON, else SceneError naming ``field``."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise SceneError(file, field, f"expected {what}, got {_short(value)}") from e
    if a.shape not in shapes:
        want = " or ".join(str(s) for s in shapes)
        raise SceneError(file, field, f"expected {what} of shape {want}, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise SceneError(file, field, f"expected finite numbers, got {_short(value)}")
    return a


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


# calibration -----------------------------------------------------------------------

class _Camera(NamedTuple):
    """One parsed calibration.json entry: either K, R, t or P (the others None)."""

    name: str
    resolution: tuple[int, int]
    dist: np.ndarray
    K: np.ndarray | None
    R: np.ndarray | None
    t: np.ndarray | None
    P: np.ndarray | None


def _read_calibration_json(file: Path, dtype: torch.dtype) -> Cameras:
    """calibration.json (CMU Panoptic layout) -> Cameras; cameras giving ``P`` are decomposed."""
    data = _read_json(file)
    entries = data.get("cameras") if isinstance(data, dict) else None
    if not isinstance(entries, list) or not entries:
        raise SceneError(file, "cameras", f"expected a non-empty list of cameras, got {_short(entries)}")
    cams: list[_Camera] = []
    seen: dict[str, int] = {}
    for i, entry in enumerate(entries):
        cam = _parse_camera(entry, file, f"cameras[{i}]")
        if cam.name in seen:
            raise SceneError(file, f"cameras[{i}].name",
                             f"duplicate camera name {cam.name!r} (also cameras[{seen[cam.name]}])")
        seen[cam.name] = i
        cams.append(cam)
    names = [c.name for c in cams]
    resolution = [c.resolution for c in cams]
    D = max(len(c.dist) for c in cams)
    # Trailing zero coefficients leave OpenCV's model unchanged, so shorter vectors pad to D.
    dist = torch.from_numpy(np.stack([np.pad(c.dist, (0, D - len(c.dist))) for c in cams]))
    K = torch.from_numpy(np.stack([c.K if c.K is not None else np.eye(3) for c in cams]))
    R = torch.from_numpy(np.stack([c.R if c.R is not None else np.eye(3) for c in cams]))
    t = torch.from_numpy(np.stack([c.t if c.t is not None else np.zeros(3) for c in cams]))
    with_P = [i for i, c in enumerate(cams) if c.P is not None]
    if with_P:
        P = torch.from_numpy(np.stack([cams[i].P for i in with_P]))
        dec = _cameras_from_projections(P, [names[i] for i in with_P], [resolution[i] for i in with_P],
                                        dist[with_P])
        K[with_P], R[with_P], t[with_P] = dec.K, dec.R, dec.t
    return Cameras(tuple(names), K, R, t, dist, tuple(resolution)).to(dtype=dtype)


def _parse_camera(entry, file: Path, where: str) -> _Camera:
    if not isinstance(entry, dict):
        raise SceneError(file, where, f"expected a JSON object, got {_short(entry)}")
    if "name" not in entry:
        raise SceneError(file, f"{where}.name", "missing")
    name = entry["name"]
    try:
        _check_camera_name(name)
    except ValueError as e:
        raise SceneError(file, f"{where}.name", str(e)) from None
    label = f"camera {name!r}: "
    if "resolution" not in entry:
        raise SceneError(file, f"{where}.resolution", label + "missing ([width, height] in pixels)")
    res = entry["resolution"]
    if (not isinstance(res, list) or len(res) != 2
            or any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in res)):
        raise SceneError(file, f"{where}.resolution",
                         label + f"expected [width, height] as two positive integers, got {_short(res)}")
    dist = np.zeros(5)
    if entry.get("distCoef") is not None:
        d = _array(entry["distCoef"], [(n,) for n in DIST_LENGTHS] + [(1, n) for n in DIST_LENGTHS],
                   file, f"{where}.distCoef", label + f"a list of {'/'.join(map(str, DIST_LENGTHS))} numbers")
        dist = d.reshape(-1)
    has_krt = [k in entry for k in ("K", "R", "t")]
    if not all(has_krt) and "P" in entry:
        P = _array(entry["P"], [(3, 4)], file, f"{where}.P", label + "a 3x4 projection matrix")
        _check_invertible(P, file, f"{where}.P", label)
        return _Camera(name, tuple(res), dist, None, None, None, P)
    for key, present in zip(("K", "R", "t"), has_krt, strict=True):
        if not present:
            raise SceneError(file, f"{where}.{key}", label + "missing (give K, R and t, or P)")
    K = _array(entry["K"], [(3, 3)], file, f"{where}.K", label + "a 3x3 intrinsic matrix")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise SceneError(file, f"{where}.K", label + f"expected positive focal lengths fx, fy, "
                                                  f"got fx = {K[0, 0]}, fy = {K[1, 1]}")
    if np.abs(K[[1, 2, 2, 2], [0, 0, 1, 2]] - [0, 0, 0, 1]).max() > 1e-9:
        raise SceneError(file, f"{where}.K",
                         label + f"expected an upper-triangular K with last row [0, 0, 1], got {K.tolist()}")
    R = _array(entry["R"], [(3, 3)], file, f"{where}.R", label + "a 3x3 rotation")
    error = np.abs(R @ R.T - np.eye(3)).max()
    if error > ROTATION_TOLERANCE or np.linalg.det(R) <= 0:
        raise SceneError(file, f"{where}.R",
                         label + f"expected a rotation (R R^T = I to {ROTATION_TOLERANCE}, det +1), "
                                 f"got |R R^T - I| = {error:.3g}, det {np.linalg.det(R):.6g}")
    t = _array(entry["t"], [(3,), (3, 1)], file, f"{where}.t", label + "a translation [[tx], [ty], [tz]]")
    return _Camera(name, tuple(res), dist, K, R, t.reshape(3), None)


def _check_camera_name(name) -> None:
    """Camera names are folder names under silhouettes/: ValueError saying why one is not."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"expected a non-empty string, got {_short(name)}")
    if name in (".", "..") or any(ch in name for ch in "/\\\0"):
        raise ValueError(f"expected a name usable as a folder name, got {name!r}")


def _cameras_from_projections(P: torch.Tensor, names, resolution, dist: torch.Tensor) -> Cameras:
    """Decompose P (C, 3, 4) in float64: the RQ split loses digits in single precision."""
    return Cameras.from_projection(P.double(), names, resolution, dist=dist.double())


def _check_invertible(P: np.ndarray, file: Path, field: str, label: str) -> None:
    M = P[:, :3]
    if abs(np.linalg.det(M)) <= 1e-12 * np.linalg.norm(M) ** 3:
        raise SceneError(file, field, label + f"expected a P (3, 4) whose left 3x3 block is invertible, "
                                              f"got a singular block {M.tolist()}")


def _read_pmat_files(folder: Path) -> tuple[list[int], np.ndarray]:
    """Camera numbers (sorted) and their P (C, 3, 4) float64 from ``Camera{c}.Pmat.cal`` files."""
    files = {}
    for file in folder.iterdir():
        m = re.fullmatch(r"Camera(\d+)\.Pmat\.cal", file.name)
        if m:
            c = int(m.group(1))
            if c in files:
                raise SceneError(file, "P", f"duplicate camera number {c} (also {files[c].name})")
            files[c] = file
    numbers = sorted(files)
    P = []
    for c in numbers:
        file = files[c]
        try:
            values = np.asarray(file.read_text(encoding="utf-8").split(), dtype=np.float64)
        except (UnicodeDecodeError, ValueError) as e:
            raise SceneError(file, "P", f"expected a 3x4 matrix of numbers, got unreadable text ({e})") from e
        if values.size != 12:
            got = "a 3x3 matrix (9 numbers)" if values.size == 9 else f"{values.size} numbers"
            raise SceneError(file, "P", f"expected a 3x4 matrix (12 numbers), got {got}")
        if not np.isfinite(values).all():
            raise SceneError(file, "P", f"expected finite numbers, got {values.tolist()}")
        _check_invertible(values.reshape(3, 4), file, "P", "")
        P.append(values.reshape(3, 4))
    return numbers, np.stack(P)


# silhouettes -----------------------------------------------------------------------

def _check_frame_count(folder: Path, frames: int, scene_json: Path) -> int:
    """A camera folder holding frame numbers >= ``frames`` means scene.json and the images disagree;
    returns the last frame number it holds (-1 for none)."""
    if not folder.is_dir():
        return -1
    matches = (re.fullmatch(r"(\d+)\.png", e.name) for e in os.scandir(folder))
    indices = [(int(m.group(1)), m.group(0)) for m in matches if m]
    beyond = [(i, n) for i, n in indices if i >= frames]
    if beyond:
        i, n = min(beyond)
        raise SceneError(scene_json, "frames", f"silhouettes/{folder.name}/ holds {n} (frame {i}) but "
                                               f"scene.json says frames = {frames}")
    return max((i for i, _ in indices), default=-1)


def _ama_silhouette_files(folder: Path) -> dict[tuple[int, int], Path]:
    if not folder.is_dir():
        return {}
    found = {}
    for e in os.scandir(folder):
        m = re.fullmatch(r"Silhouette(\d+)_(\d+)\.png", e.name)
        if m:
            found[int(m.group(1)), int(m.group(2))] = folder / e.name
    return found


def _image_size(file: Path) -> tuple[int, int]:
    """(width, height) of an image, read from its header only."""
    _check_exists([file])
    try:
        with Image.open(file) as img:
            return img.size
    except (OSError, ValueError, SyntaxError) as e:
        raise SceneError(file, "png", f"expected a readable PNG, got {e}") from e


def _check_exists(files: Sequence[Path]) -> None:
    missing = [f for f in files if not f.is_file()]
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        why = "" if missing[0].parent.is_dir() else f"; folder {missing[0].parent} does not exist"
        raise SceneError(missing[0], "silhouettes",
                         f"missing image: one PNG per camera and frame is required{why}{more}")


def _read_silhouettes(files: list[list[Path]], resolution,
                      size_source: str) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(F, C, H, W) bool from ``files[f][c]``, each of its camera's (width, height), padded with False, and
    the (F, C) bool mask of the missing files (None if none is). A camera without any file is an error."""
    F, C = len(files), len(resolution)
    H, W = max(h for _, h in resolution), max(w for w, _ in resolution)
    missing = np.array([[not files[f][c].is_file() for c in range(C)] for f in range(F)], dtype=bool).reshape(F, C)
    for c in range(C):  # a camera without any image, or a frame without any, is a setup error, not a lost view
        if missing[:, c].all():
            _check_exists([files[f][c] for f in range(F)])
    for f in range(F):
        if missing[f].all():
            _check_exists(files[f])
    jobs = [(f, c) for f in range(F) for c in range(C) if not missing[f, c]]
    out = np.zeros((F, C, H, W), dtype=bool)

    def load(job):
        f, c = job
        w, h = resolution[c]
        out[f, c, :h, :w] = _read_mask(files[f][c], (w, h), size_source)

    with ThreadPoolExecutor(PNG_WORKERS) as pool:
        list(pool.map(load, jobs))  # re-raises the first failure in job order
    return torch.from_numpy(out), (torch.from_numpy(missing) if missing.any() else None)


def _read_mask(file: Path, size: tuple[int, int], size_source: str) -> np.ndarray:
    """(h, w) bool object mask of one silhouette PNG: alpha when present, else grey >= 128."""
    try:
        with Image.open(file) as img:
            if img.format != "PNG":
                raise SceneError(file, "png", f"expected a PNG image, got {img.format}")
            if img.size != size:
                raise SceneError(file, "size", f"expected {size[0]}x{size[1]} (width x height, "
                                               f"{size_source}), got {img.size[0]}x{img.size[1]}")
            if img.mode in ("RGBA", "LA", "PA") or "transparency" in img.info:
                band = img.convert("RGBA").getchannel("A")
            elif img.mode in ("1", "L", "P", "RGB"):
                band = img.convert("L")
            else:
                raise SceneError(file, "png", f"expected an 8-bit grey, RGB or RGBA PNG, got mode {img.mode}")
            return np.asarray(band) >= SILHOUETTE_THRESHOLD
    except SceneError:
        raise
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as e:
        raise SceneError(file, "png", f"expected a readable PNG, got {type(e).__name__}: {e}") from e


# observations.csv and points3d.csv --------------------------------------------------

class _Table(NamedTuple):
    """A CSV file as string columns; ``lines`` (R,) is each row's line number in the file."""

    file: Path
    columns: dict[str, np.ndarray]
    lines: np.ndarray


def _read_points(root: Path, names, frames: int, dtype: torch.dtype, required: bool) -> _Points:
    obs_file, p3_file = root / "observations.csv", root / "points3d.csv"
    have_obs, have_p3 = obs_file.is_file(), p3_file.is_file()
    if required and not (have_obs or have_p3):
        raise SceneError(obs_file, None, "missing file (a scene needs observations.csv or points3d.csv)")
    cam_index = {n: i for i, n in enumerate(names)}
    obs = _read_csv(obs_file, OBSERVATION_COLUMNS) if have_obs else None
    p3 = _read_csv(p3_file, POINTS3D_COLUMNS) if have_p3 else None
    if obs is not None:
        of = _frame_column(obs, frames)
        oc = _lookup(obs, "camera", cam_index, "camera (not in the calibration)")
        ouv = np.stack([_float_column(obs, "u"), _float_column(obs, "v")], -1)
        _check_unique(obs, (of, oc, _codes(obs.columns["point"])), "(frame, camera, point)")
    if p3 is not None:
        pf = _frame_column(p3, frames)
        pxyz = np.stack([_float_column(p3, k) for k in "xyz"], -1)
        _check_unique(p3, (pf, _codes(p3.columns["point"])), "(frame, point)")
    id_columns = [t.columns["point"] for t in (obs, p3) if t is not None]
    for t in (obs, p3):
        if t is not None:
            _first_bad(t, "point", t.columns["point"] == "", "expected a non-empty point id")
    ids = sorted(np.unique(np.concatenate(id_columns)).tolist() if id_columns else [], key=_natural_key)
    point_index = {p: i for i, p in enumerate(ids)}
    F, C, N = frames, len(names), len(ids)
    uv = torch.full((F, C, N, 2), math.nan, dtype=dtype)
    if obs is not None:
        op = _lookup(obs, "point", point_index, "point")
        uv[of, oc, op] = torch.from_numpy(ouv).to(dtype)
    points3d = None
    if p3 is not None:
        pp = _lookup(p3, "point", point_index, "point")
        points3d = torch.full((F, N, 3), math.nan, dtype=dtype)
        points3d[pf, pp] = torch.from_numpy(pxyz).to(dtype)
    return _Points(tuple(ids), uv, ~torch.isnan(uv).any(-1), points3d)


def _read_csv(file: Path, required: Sequence[str]) -> _Table:
    try:
        with open(file, newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            rows, lines = [], []
            for row in reader:
                if any(cell.strip() for cell in row):
                    rows.append(row)
                    lines.append(reader.line_num)
    except (UnicodeDecodeError, csv.Error) as e:
        raise SceneError(file, None, f"expected a UTF-8 CSV file, got {e}") from e
    if header is None:
        raise SceneError(file, None, f"expected a header line {','.join(required)}, got an empty file")
    header = [h.strip() for h in header]
    for col in required:
        if col not in header:
            raise SceneError(file, col, f"missing column {col!r}: expected columns {','.join(required)}, "
                                        f"got {','.join(header)}")
    for row, line in zip(rows, lines, strict=True):
        if len(row) != len(header):
            raise SceneError(file, "row", f"line {line}: expected {len(header)} fields, got {len(row)}")
    table = np.char.strip(np.array(rows, dtype=str).reshape(len(rows), len(header)))
    columns = {col: table[:, header.index(col)] for col in required}
    return _Table(file, columns, np.asarray(lines, dtype=np.int64))


def _first_bad(table: _Table, column: str, bad: np.ndarray, message: str) -> None:
    """Raise for the first row where ``bad`` (R,) holds, naming its line."""
    if bad.any():
        r = int(np.argmax(bad))
        value = table.columns[column][r]
        raise SceneError(table.file, column,
                         f"line {table.lines[r]} (data row {r + 1}): {message}, got {plain(value)}")


def _frame_column(table: _Table, frames: int) -> np.ndarray:
    col = table.columns["frame"]
    try:
        values = col.astype(np.int64)
    except (ValueError, OverflowError):
        bad = np.array([not _parses(np.int64, s) for s in col.tolist()], dtype=bool)  # error path only
        _first_bad(table, "frame", bad, "expected an integer frame")
        raise
    _first_bad(table, "frame", (values < 0) | (values >= frames), f"expected a frame in 0..{frames - 1}")
    return values


def _float_column(table: _Table, column: str) -> np.ndarray:
    col = table.columns[column]
    try:
        values = col.astype(np.float64)
    except ValueError:
        bad = np.array([not _parses(np.float64, s) for s in col.tolist()], dtype=bool)  # error path only
        _first_bad(table, column, bad, "expected a number")
        raise
    _first_bad(table, column, ~np.isfinite(values), "expected a finite number")
    return values


def _parses(kind: type, text: str) -> bool:
    try:
        kind(text)
    except (ValueError, OverflowError):
        return False
    return True


def _codes(column: np.ndarray) -> np.ndarray:
    return np.unique(column, return_inverse=True)[1].reshape(-1)


def _lookup(table: _Table, column: str, index: dict[str, int], what: str) -> np.ndarray:
    """Indices (R,) of a string column's values in ``index``; an unknown value names its line."""
    names, inverse = np.unique(table.columns[column], return_inverse=True)
    codes = np.array([index.get(n, -1) for n in names.tolist()], dtype=np.int64)[inverse.reshape(-1)]
    known = ", ".join(sorted(index, key=_natural_key)[:8]) + (", ..." if len(index) > 8 else "")
    _first_bad(table, column, codes < 0, f"unknown {what}; known: {known}")
    return codes


def _check_unique(table: _Table, keys: tuple[np.ndarray, ...], what: str) -> None:
    if len(table.lines) < 2:
        return
    key = np.ravel_multi_index(keys, [int(k.max()) + 1 for k in keys])
    order = np.argsort(key, kind="stable")
    same = np.nonzero(key[order][1:] == key[order][:-1])[0]
    if same.size:
        later, earlier = order[same + 1], order[same]
        k = int(np.argmin(later))
        raise SceneError(table.file, what, f"line {table.lines[later[k]]} repeats the {what} of line "
                                           f"{table.lines[earlier[k]]}")


def _natural_key(text: str):
    """Sort key putting p2 before p10: digit runs compare as numbers."""
    parts = re.split(r"(\d+)", text)
    return [int(p) if i % 2 else p for i, p in enumerate(parts)], text


# writing ---------------------------------------------------------------------------

def _check_target(target: Path, overwrite: bool) -> None:
    if target.exists() and not (overwrite and target.is_dir()):
        why = "pass overwrite=True to replace it" if target.is_dir() else "it is not a folder"
        raise FileExistsError(f"{target}: expected no existing folder, got one ({why})")


def _check_writable(scene: Scene) -> None:
    """Refuse, before writing anything, a scene that would not read back."""
    for i, name in enumerate(scene.cameras.names):
        try:
            _check_camera_name(name)
        except ValueError as e:
            raise ShapeError(f"cameras.names[{i}]: {e}") from None
    bad = scene.visible & ~torch.isfinite(scene.uv).all(-1)
    if bool(bad.any()):
        f, c, n = bad.nonzero()[0].tolist()
        raise ShapeError(f"uv: expected finite pixels wherever visible, got {scene.uv[f, c, n].tolist()} at "
                         f"frame {f}, camera {scene.cameras.names[c]!r}, point {scene.point_ids[n]!r}")


def _move_into_place(tmp: Path, target: Path) -> None:
    """Rename ``tmp`` to ``target``; an existing target is swapped out first and removed after."""
    if not target.exists():
        tmp.rename(target)
        return
    old = target.with_name(f".{target.name}.{uuid.uuid4().hex[:8]}.old")
    target.rename(old)
    try:
        tmp.rename(target)
    except BaseException:
        old.rename(target)
        raise
    shutil.rmtree(old, ignore_errors=True)


def _write_scene_json(scene: Scene, file: Path) -> None:
    data = {"name": scene.name, "frames": scene.frames, "reference_frame": scene.reference_frame}
    if scene.bounds is not None:
        data["bounds"] = [[float(v) for v in corner] for corner in scene.bounds]
    file.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")


def _write_calibration_json(cameras: Cameras, file: Path) -> None:
    c64 = cameras.to(device="cpu", dtype=torch.float64)
    entries = [
        {"name": name, "resolution": list(res), "K": K, "distCoef": d, "R": R, "t": [[v] for v in t]}
        for name, res, K, d, R, t in zip(c64.names, c64.resolution, c64.K.tolist(), c64.dist.tolist(),
                                         c64.R.tolist(), c64.t.tolist(), strict=True)
    ]
    file.write_text(json.dumps({"cameras": entries}, indent=1) + "\n", encoding="utf-8")


def _write_silhouettes(scene: Scene, folder: Path) -> None:
    masks = scene.silhouettes.cpu().numpy()
    names, resolution = scene.cameras.names, scene.cameras.resolution
    for name in names:
        (folder / name).mkdir(parents=True)

    def save(job):
        f, c = job
        w, h = resolution[c]
        image = Image.fromarray(masks[f, c, :h, :w].astype(np.uint8) * 255, mode="L")
        image.save(folder / names[c] / f"{f:06d}.png")

    absent = None if scene.absent is None else scene.absent.cpu()
    jobs = [(f, c) for f in range(scene.frames) for c in range(len(names)) if absent is None or not absent[f, c]]
    with ThreadPoolExecutor(PNG_WORKERS) as pool:
        list(pool.map(save, jobs))


def _write_observations(scene: Scene, file: Path) -> None:
    f, c, n = scene.visible.cpu().nonzero(as_tuple=True)  # (M,) each, sorted by frame, camera, point
    uv = scene.uv.cpu().double()[f, c, n].tolist()
    names, ids = scene.cameras.names, scene.point_ids
    with open(file, "w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(OBSERVATION_COLUMNS)
        writer.writerows((fi, names[ci], ids[ni], u, v)
                         for fi, ci, ni, (u, v) in zip(f.tolist(), c.tolist(), n.tolist(), uv, strict=True))


def _write_points3d(scene: Scene, file: Path) -> None:
    xyz = scene.points3d.cpu().double()
    f, n = torch.isfinite(xyz).all(-1).nonzero(as_tuple=True)
    ids = scene.point_ids
    with open(file, "w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(POINTS3D_COLUMNS)
        rows = zip(f.tolist(), n.tolist(), xyz[f, n].tolist(), strict=True)
        writer.writerows((fi, ids[ni], *p) for fi, ni, p in rows)


# frame ranges ------------------------------------------------------------------------

def slice_frames(scene: Scene, frames: Sequence[int] | range, reference: int | None = None) -> Scene:
    """The scene restricted to some of its frames, e.g. ``range(0, 300, 2)``.

    Args:
        scene: the scene, F frames.
        frames: (F',) increasing frame indices of ``scene``, each in 0..F-1.
        reference: the frame index of ``scene`` to segment against; it must be one of
            ``frames``. None: the scene's reference frame when it is one of them, else the
            one of them nearest to it (the earlier of two).

    Returns:
        A scene of F' frames whose ``frame_numbers`` give each one's number in the capture
        (composed when ``scene`` is itself a slice), so that a run folder keeps the capture's
        frame numbers. Tensors are views of ``scene``'s where the frames are evenly spaced.
    """
    from .errors import ConfigError

    frames = list(frames)
    if not frames:
        raise ConfigError(f"frames: expected at least one frame of 0..{scene.frames - 1}, got none")
    if any(isinstance(f, bool) or not isinstance(f, int) for f in frames):
        raise ConfigError(f"frames: expected integer frame indices, got {frames[:5]}")
    if frames[0] < 0 or frames[-1] >= scene.frames:
        bad = next(f for f in frames if not 0 <= f < scene.frames)
        raise ConfigError(f"frames: frame {bad} is not in the scene's 0..{scene.frames - 1}")
    if any(b <= a for a, b in zip(frames, frames[1:])):
        raise ConfigError(f"frames: expected increasing frame indices, got {frames[:5]}...")
    if reference is None:
        reference = min(frames, key=lambda f: (abs(f - scene.reference_frame), f))
    elif reference not in frames:
        raise ConfigError(f"reference: frame {reference} is not one of the frames kept "
                          f"({_describe_frames(frames)})")
    steps = {b - a for a, b in zip(frames, frames[1:])}
    if len(steps) <= 1:
        index = slice(frames[0], frames[-1] + 1, steps.pop() if steps else 1)
    else:
        index = torch.tensor(frames, device=scene.device)
    numbers = tuple(scene.frame_numbers[f] for f in frames) if scene.frame_numbers else tuple(frames)
    return replace(
        scene,
        frames=len(frames),
        reference_frame=frames.index(reference),
        silhouettes=scene.silhouettes[index],
        uv=scene.uv[index],
        visible=scene.visible[index],
        points3d=None if scene.points3d is None else scene.points3d[index],
        frame_numbers=numbers,
    )


def frame_range(text: str, frames: int) -> range:
    """``START:STOP[:STEP]`` (Python slice syntax, parts may be left out) as frame indices of a scene of ``frames``.

    Raises ConfigError naming ``--frames`` for a malformed, empty or out-of-range one.
    """
    from .errors import ConfigError

    parts = text.split(":")
    try:
        if not 2 <= len(parts) <= 3:
            raise ValueError
        start, stop, step = ([int(p) if p.strip() else None for p in parts] + [None])[:3]
    except ValueError:
        raise ConfigError(f"--frames {text}: expected START:STOP or START:STOP:STEP, e.g. 0:300:2") from None
    if any(v is not None and v < 0 for v in (start, stop)) or (step is not None and step < 1):
        raise ConfigError(f"--frames {text}: expected START, STOP >= 0 and STEP >= 1")
    if stop is not None and stop > frames:
        raise ConfigError(f"--frames {text}: the scene has {frames} frames (0..{frames - 1}); STOP is past its end")
    kept = range(frames)[slice(start, stop, step)]
    if not kept:
        raise ConfigError(f"--frames {text}: no frame of the scene's 0..{frames - 1} is in that range")
    return kept


def _describe_frames(frames: Sequence[int]) -> str:
    return ", ".join(map(str, frames)) if len(frames) <= 6 else f"{frames[0]}, {frames[1]}, ..., {frames[-1]}"

