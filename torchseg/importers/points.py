"""Observation points for ``convert``: FORMAT.md's ``observations.csv`` or a tracker's arrays.

- ``observations.csv`` (``frame,camera,point,u,v``), as FORMAT.md has it;
- a tracker's arrays, one per camera, of shape (F, P, 2) pixels, NaN where unseen: a folder
  of ``<camera>.npy`` (or ``<camera>.csv``: one row per frame, columns u0, v0, u1, v1, ...,
  empty or NaN where unseen; a header row is skipped), or a pattern with a ``{camera}``
  field. Point ``k`` is named ``p<k>``; a camera without a file saw nothing. Pixels are taken
  in FORMAT.md's convention (0, 0 the centre of the top-left pixel).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from ..errors import SceneError


def read_points(spec: str | Path, cameras: list[str], frames: int):
    """(point_ids (N,), uv (F, C, N, 2) float64 NaN where unseen, visible (F, C, N) bool)."""
    spec = str(spec)
    path = Path(spec)
    if "{camera}" not in spec and path.is_file() and path.suffix.lower() == ".csv":
        return _observations(path, cameras, frames)
    files = {}
    for c in cameras:
        if "{camera}" in spec:
            candidates = [Path(spec.replace("{camera}", c))]
        else:
            candidates = [path / f"{c}.npy", path / f"{c}.csv"]
        found = [f for f in candidates if f.is_file()]
        if found:
            files[c] = found[0]
    if not files:
        raise SceneError(spec, "points", "expected observations.csv, or per-camera tracker arrays "
                                         "(<camera>.npy/.csv), got neither")
    arrays = {c: _array(f) for c, f in files.items()}
    P = {a.shape[1] for a in arrays.values()}
    if len(P) > 1:
        raise SceneError(spec, "points", f"expected the same number of points from every camera, got "
                                         f"{ {c: a.shape[1] for c, a in arrays.items()} }")
    N = P.pop()
    uv = np.full((frames, len(cameras), N, 2), np.nan)
    for c, a in arrays.items():
        if a.shape[0] != frames:
            raise SceneError(files[c], "frames", f"camera {c!r}: expected {frames} frames (the masks'), "
                                                 f"got {a.shape[0]}")
        uv[:, cameras.index(c)] = a
    visible = np.isfinite(uv).all(-1)
    uv[~visible] = np.nan
    return tuple(f"p{k}" for k in range(N)), uv, visible


def _array(file: Path) -> np.ndarray:
    try:
        if file.suffix.lower() == ".npy":
            a = np.load(file, allow_pickle=False).astype(np.float64)
        else:
            with open(file, newline="", encoding="utf-8") as fh:
                rows = [r for r in csv.reader(fh) if r]
            if rows and not _numeric(rows[0]):
                rows = rows[1:]
            a = np.array([[float(v) if v.strip() else np.nan for v in r] for r in rows], dtype=np.float64)
            if a.ndim != 2 or a.shape[1] % 2:
                raise ValueError(f"expected rows of u, v pairs, got shape {a.shape}")
            a = a.reshape(a.shape[0], -1, 2)
    except (OSError, ValueError) as e:
        raise SceneError(file, "points", f"expected a (frames, points, 2) array, got {type(e).__name__}: {e}") from e
    if a.ndim != 3 or a.shape[2] != 2:
        raise SceneError(file, "points", f"expected shape (frames, points, 2), got {a.shape}")
    return a


def _numeric(row) -> bool:
    try:
        [float(v) for v in row if v.strip()]
    except ValueError:
        return False
    return True


def _observations(file: Path, cameras: list[str], frames: int):
    index = {c: i for i, c in enumerate(cameras)}
    try:
        with open(file, newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            missing = {"frame", "camera", "point", "u", "v"} - set(reader.fieldnames or ())
            if missing:
                raise SceneError(file, "header", f"expected columns frame,camera,point,u,v, missing {sorted(missing)}")
            rows = list(reader)
    except OSError as e:
        raise SceneError(file, None, f"expected a readable CSV file, got {type(e).__name__}: {e}") from e
    ids = sorted({r["point"] for r in rows}, key=_natural)
    point = {p: k for k, p in enumerate(ids)}
    uv = np.full((frames, len(cameras), len(ids), 2), np.nan)
    for line, r in enumerate(rows, start=2):
        if r["camera"] not in index:
            raise SceneError(file, "camera", f"line {line}: expected one of the calibration's cameras, "
                                             f"got {r['camera']!r}")
        try:
            f, u, v = int(r["frame"]), float(r["u"]), float(r["v"])
        except (TypeError, ValueError):
            raise SceneError(file, "frame", f"line {line}: expected an integer frame and numbers u, v, "
                                            f"got {r['frame']!r}, {r['u']!r}, {r['v']!r}") from None
        if not 0 <= f < frames:
            raise SceneError(file, "frame", f"line {line}: expected 0 <= frame < {frames} (the masks'), got {f}")
        uv[f, index[r["camera"]], point[r["point"]]] = (u, v)
    visible = np.isfinite(uv).all(-1)
    return tuple(ids), uv, visible


def _natural(text: str):
    import re

    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", text)]
