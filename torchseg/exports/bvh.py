"""BVH export: the kinematic tree as a skeleton, the segment motions as its animation.

One BVH joint per segment, named by ``Kinematics.identifiers()``. The rest pose is the
reference frame in world axes (z up, as the scene): each joint sits at its segment's
pivot (its joint centre; the root's is its centroid), OFFSET is that pivot relative to the
parent's, every rest rotation is the identity. A leaf ends in an End Site at its centroid
mirrored through its pivot (the far end of a segment that hangs from its joint).

Channels: the root has ``Xposition Yposition Zposition Zrotation Xrotation Yrotation``,
the position being the *absolute* world position of its pivot (as Blender and
MotionBuilder read root positions); the other joints have the three rotations, relative to
the parent. Angles are degrees, local rotation ``Rz @ Rx @ Ry`` (channel order ZXY),
unwrapped across frames. Forward kinematics of frame f then moves each segment's pivot
and orientation as ``T_s(f)`` does, up to the joint's residual: with rotation channels
only, a child's pivot follows its parent (``T_parent(f) p``), not ``T_s(f) p``.
``translations="all"`` gives every joint position channels (its position in the parent
joint's frame, replacing OFFSET), which reproduces every ``T_s(f)`` exactly.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import ConfigError, ShapeError, check_finite, check_shape
from ..kinematics import Kinematics
from ..motion import RigidMotion

TRANSLATIONS = ("root", "all")
ROTATION_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")
POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")


def to_bvh(kin: Kinematics, motions: RigidMotion, frame_time: float = 1 / 30, scale: float = 1.0,
           translations: str = "root") -> str:
    """The BVH text of the skeleton and its F frames.

    motions: batch (S, F), frame_f_from_ref, in the order of ``kin.ids``. frame_time:
    seconds per frame. scale: multiplies every length (metres; 100 writes centimetres).
    translations: "root" (position channels on the root only) or "all".
    """
    S = len(kin.ids)
    check_shape("motions.t", motions.t, (S, None, 3))
    check_finite("motions.R", motions.R)
    check_finite("motions.t", motions.t)
    if motions.batch_shape[1] < 1:
        raise ShapeError(f"motions: expected at least one frame, got batch shape {tuple(motions.batch_shape)}")
    if not (frame_time > 0 and math.isfinite(frame_time)):
        raise ConfigError(f"frame_time: expected a positive number of seconds, got {frame_time!r}")
    if not (scale > 0 and math.isfinite(scale)):
        raise ConfigError(f"scale: expected a positive finite number, got {scale!r}")
    if translations not in TRANSLATIONS:
        raise ConfigError(f"translations: expected one of {list(TRANSLATIONS)}, got {translations!r}")

    R = motions.R.detach().cpu().double().numpy()  # (S, F, 3, 3)
    t = motions.t.detach().cpu().double().numpy()  # (S, F, 3)
    pivot = kin.pivots().cpu().numpy()  # (S, 3)
    centroid = np.nan_to_num(kin.centroids.cpu().numpy(), nan=0.0)
    pos = np.einsum("sfij,sj->sfi", R, pivot) + t  # (S, F, 3) pivots moved to every frame
    names = kin.identifiers()
    parent = {kin.index(j.child): kin.index(j.parent) for j in kin.joints}

    lines = ["HIERARCHY"]
    columns: list[np.ndarray] = []  # (F, k) channel values, in hierarchy order

    def emit(s: int, depth: int):
        pad = "\t" * depth
        p = parent.get(s)
        offset = pivot[s] if p is None else pivot[s] - pivot[p]
        lines.append(f"{pad}{'ROOT' if p is None else 'JOINT'} {names[s]}")
        lines.append(pad + "{")
        lines.append(f"{pad}\tOFFSET {_fmt(offset * scale)}")
        local = R[s] if p is None else np.swapaxes(R[p], -1, -2) @ R[s]  # (F, 3, 3)
        channels = ROTATION_CHANNELS
        if p is None or translations == "all":
            channels = POSITION_CHANNELS + ROTATION_CHANNELS
            position = pos[s] if p is None else np.einsum("fji,fj->fi", R[p], pos[s] - pos[p])
            columns.append(position * scale)
        columns.append(np.degrees(np.unwrap(_euler_zxy(local), axis=0)))
        lines.append(f"{pad}\tCHANNELS {len(channels)} {' '.join(channels)}")
        kids = [kin.index(c) for c in kin.children(kin.ids[s])]
        for c in kids:
            emit(c, depth + 1)
        if not kids:
            end = (centroid[s] - pivot[s]) * 2 * scale
            lines.extend([f"{pad}\tEnd Site", pad + "\t{", f"{pad}\t\tOFFSET {_fmt(end)}", pad + "\t}"])
        lines.append(pad + "}")

    emit(kin.index(kin.root), 0)
    values = np.concatenate(columns, axis=1)  # (F, channels)
    lines += ["MOTION", f"Frames: {values.shape[0]}", f"Frame Time: {frame_time:.8f}"]
    lines += [_fmt(row) for row in values]
    return "\n".join(lines) + "\n"


def write_bvh(path: str | Path, kin: Kinematics, motions: RigidMotion, **options) -> Path:
    """Write ``to_bvh(kin, motions, **options)`` to ``path`` (e.g. ``run/model.bvh``)."""
    path = Path(path)
    path.write_text(to_bvh(kin, motions, **options))
    return path


def _euler_zxy(R: np.ndarray) -> np.ndarray:
    """Rotations (*, 3, 3) to angles (*, 3) (z, x, y) in radians with R = Rz(z) Rx(x) Ry(y).

    At the gimbal lock (x = +-90 degrees) y is set to 0 and z takes the whole turn. x comes
    from atan2 rather than arcsin: near the lock arcsin turns rounding noise of order e in
    R[2, 1] into a cos(x) of order sqrt(e), which no longer matches the other entries, and
    z and y then come out wrong by up to a half turn.
    """
    cos_x = np.hypot(R[..., 2, 0], R[..., 2, 2])
    x = np.arctan2(R[..., 2, 1], cos_x)
    locked = cos_x < 1e-7
    z = np.where(locked, np.arctan2(R[..., 1, 0], R[..., 0, 0]), np.arctan2(-R[..., 0, 1], R[..., 1, 1]))
    y = np.where(locked, 0.0, np.arctan2(-R[..., 2, 0], R[..., 2, 2]))
    return np.stack([z, x, y], -1)


def _fmt(values) -> str:
    return " ".join(f"{v:.6f}" for v in np.asarray(values, dtype=float).ravel() + 0.0)  # + 0.0: no "-0"
