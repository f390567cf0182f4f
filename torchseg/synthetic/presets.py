"""The synthetic presets: bodies, their animation and their camera rigs.

- ``arm``: the original experiment: upper arm and forearm, 8 cameras on a circle,
  11 frames, the elbow bending gradually, 1 cm voxels.
- ``arm_hand``: the arm with a hand at a wrist hinge; one observation point on the hand.
- ``humanoid``: eleven segments raising the arms and stepping up, 12 cameras on two rings,
  occlusion on, 0.5 px noise.
- ``chain``: a four-link robot-like chain (15 frames) whose joints barely move in the first
  frames and more later.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .body import Body, Segment, box, capsule, ellipsoid, homogeneous, rotation, spindle


@dataclass
class Ring:
    """``count`` cameras on a horizontal circle of ``radius`` at ``height``, looking at ``target``."""

    count: int
    radius: float
    height: float
    phase: float = 0.0
    target: tuple[float, float, float] = (0.0, 0.0, 0.5)


@dataclass(frozen=True)
class CameraSpec:
    """One camera placed by hand: at ``eye`` looking at ``target``, its focal length (px) and
    resolution (w, h) at full size, OpenCV distortion (k1, k2, p1, p2, k3)."""

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    focal: float
    resolution: tuple[int, int]
    distortion: tuple[float, ...] = (0.0,) * 5


@dataclass
class Preset:
    """Everything a synthetic scene is made of, at full size."""

    name: str
    body: Body
    joint_poses: np.ndarray
    """(F, S, 4, 4) joint transforms of every segment at every frame"""
    rings: list[Ring]
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]]
    focal: float = 900.0
    resolution: tuple[int, int] = (640, 480)
    voxel_size: float = 0.01
    noise_px: float = 0.0
    occlusion: bool = True
    dropout: float = 0.0
    joint_clearance: float = 0.06
    """observation points stay this far (m) from every joint of their segment"""
    extras: dict = field(default_factory=dict)
    cameras: list[CameraSpec] = field(default_factory=list)
    """cameras placed one by one, after those of ``rings`` (which share ``focal`` and ``resolution``)"""


def _ramp(F: int, power: float = 1.0) -> np.ndarray:
    """(F,) from 0 to 1 over the frames, ``power`` > 1 starts slowly."""
    return (np.arange(F) / max(F - 1, 1)) ** power


def _hinge(axis, angles) -> np.ndarray:
    return homogeneous(rotation(axis, angles))


def _ball(rotvecs: np.ndarray) -> np.ndarray:
    """(F, 3) rotation vectors -> (F, 4, 4)."""
    angles = np.linalg.norm(rotvecs, axis=-1)
    out = np.tile(np.eye(4), (len(rotvecs), 1, 1))
    for f in np.nonzero(angles > 1e-12)[0]:  # F ~ 11 frames
        out[f, :3, :3] = rotation(rotvecs[f] / angles[f], angles[f])
    return out


def _root(F: int, translation, rotvecs=None) -> np.ndarray:
    T = _ball(np.zeros((F, 3)) if rotvecs is None else rotvecs)
    T[:, :3, 3] = np.broadcast_to(np.asarray(translation, dtype=float), (F, 3))
    return T


def _arm_segments(hand: bool) -> list[Segment]:
    segs = [
        Segment("upper_arm", spindle(0.28, 0.05, 0.02, (1, 0, 0)), points=4),
        Segment("forearm", spindle(0.26, 0.042, 0.02, (1, 0, 0)), parent=0, offset=np.array([0.28, 0, 0]),
                joint="hinge", axis=np.array([0, 0, 1.0]), points=4),
    ]
    if hand:
        segs.append(Segment("hand", box((0.10, 0.075, 0.03), (0.062, 0, 0)), parent=1,
                            offset=np.array([0.26, 0, 0]), joint="hinge", axis=np.array([0, 1.0, 0]), points=1))
    return segs


def arm(F: int = 11, hand: bool = False) -> Preset:
    s = _ramp(F)
    segs = _arm_segments(hand)
    poses = [
        _root(F, (-0.27, -0.05, 0.5), np.stack([0 * s, 0.10 * s, 0.12 * s], -1)),  # the shoulder drifts a little
        _hinge((0, 0, 1), np.deg2rad(95) * s),  # the elbow bends gradually
    ]
    if hand:
        poses.append(_hinge((0, 1, 0), -np.deg2rad(50) * np.sin(np.pi * s)))
    return Preset(
        name="arm_hand" if hand else "arm",
        body=Body(segs),
        joint_poses=np.stack(poses, 1),
        rings=[Ring(8, 2.2, 1.3, target=(0.0, 0.0, 0.5))],
        bounds=((-0.42, -0.32, 0.25), (0.42, 0.42, 0.75)),
        focal=1000.0,
        joint_clearance=0.07,
    )


def arm_hand(F: int = 11) -> Preset:
    return arm(F, hand=True)


def chain(F: int = 15) -> Preset:
    link = 0.24
    segs = [Segment("base", box((link, 0.07, 0.07), (link / 2, 0, 0)), points=4)]
    axes = [(0, 0, 1.0), (0, 1.0, 0), (0, 0, 1.0)]
    for i, axis in enumerate(axes):
        segs.append(Segment(f"link{i + 1}", box((link - 0.004, 0.06 - 0.008 * i, 0.06 - 0.008 * i),
                                                 (link / 2 + 0.002, 0, 0)),
                            parent=i, offset=np.array([link, 0, 0]), joint="hinge", axis=np.array(axis),
                            points=4))
    s = _ramp(F, power=2.0)  # joints barely move in the first frames
    amplitude = np.deg2rad([40, -35, 45])
    poses = [_root(F, (-0.48, 0.0, 0.5))]
    poses += [_hinge(axes[i], amplitude[i] * s) for i in range(3)]
    return Preset(
        name="chain",
        body=Body(segs),
        joint_poses=np.stack(poses, 1),
        rings=[Ring(8, 2.4, 1.4, target=(0.0, 0.0, 0.5))],
        bounds=((-0.55, -0.45, 0.15), (0.55, 0.55, 0.85)),
        focal=800.0,
        joint_clearance=0.06,
    )


def humanoid(F: int = 11) -> Preset:
    down = (0, 0, -1)
    lateral = (1.0, 0, 0)  # x: the body's right, y: forward, z: up
    segs = [
        Segment("pelvis", ellipsoid((0.15, 0.10, 0.09)), points=4),
        Segment("torso", ellipsoid((0.16, 0.105, 0.24), (0, 0, 0.22)), parent=0, offset=np.array([0, 0, 0.06]),
                joint="ball", points=5),
        Segment("head", ellipsoid((0.085, 0.10, 0.115), (0, 0, 0.10)), parent=1, offset=np.array([0, 0, 0.42]),
                joint="ball", points=4),
    ]
    for side, sx in (("right", 1), ("left", -1)):
        ua = len(segs)
        abduct = rotation((0, 1, 0), -sx * np.deg2rad(12))  # hang slightly outwards
        segs.append(Segment(f"{side}_upper_arm", capsule(0.27, 0.045, down), parent=1,
                            offset=np.array([sx * 0.205, 0, 0.38]), rest=abduct, joint="ball", points=4))
        segs.append(Segment(f"{side}_forearm", capsule(0.25, 0.038, down), parent=ua,
                            offset=np.array([0, 0, -0.27]), joint="hinge", axis=np.array(lateral), points=4))
    for side, sx in (("right", 1), ("left", -1)):
        th = len(segs)
        segs.append(Segment(f"{side}_thigh", capsule(0.40, 0.065, down), parent=0,
                            offset=np.array([sx * 0.09, 0, -0.04]), joint="ball", points=4))
        segs.append(Segment(f"{side}_shin", capsule(0.42, 0.05, down), parent=th,
                            offset=np.array([0, 0, -0.40]), joint="hinge", axis=np.array(lateral), points=4))
    s = _ramp(F)
    zero = np.zeros(F)
    # every joint turns by 30 degrees or more against its parent and ends the sequence away from
    # where it started, and no two neighbours turn alike, so that noisy points still tell the
    # segments apart (pair distances must change by well over the noise, between the first and
    # last frames too). Angles about x: positive swings a hanging limb forward.
    ahead = np.sin(0.75 * np.pi * s)  # 1 at two thirds of the sequence, 0.71 at the end
    ease = (1 - np.cos(np.pi * s)) / 2  # 0 to 1, slow at both ends
    poses = {
        "pelvis": _root(F, np.stack([zero, 0.06 * s, 0.96 + zero], -1), np.stack([zero, zero, np.deg2rad(30) * s], -1)),
        # the torso leans back a little and turns to the left; the head nods and turns further
        "torso": _ball(np.stack([np.deg2rad(20) * s, zero, -np.deg2rad(35) * ahead], -1)),
        "head": _ball(np.stack([-np.deg2rad(40) * s, zero, np.deg2rad(45) * ahead], -1)),
        # right arm raised sideways, the hand brought up towards the head
        "right_upper_arm": _ball(np.stack([zero, -np.deg2rad(80) * s, zero], -1)),
        "right_forearm": _hinge(lateral, np.deg2rad(20) + np.deg2rad(75) * ease),
        # left arm reaching forward, the elbow bending late (the shoulder and elbow turn about
        # one axis: together they must stay under 20 degrees a frame)
        "left_upper_arm": _ball(np.stack([np.deg2rad(55) * ahead, zero, zero], -1)),
        "left_forearm": _hinge(lateral, np.deg2rad(65) * s**2),
        # stepping up: the right knee is raised in front and bent; the left leg steps out to
        # the side, its knee bending
        "left_thigh": _ball(np.stack([zero, np.deg2rad(40) * ahead, zero], -1)),
        "left_shin": _hinge(lateral, -np.deg2rad(80) * ease),
        "right_thigh": _ball(np.stack([np.deg2rad(70) * s**2, zero, zero], -1)),
        "right_shin": _hinge(lateral, -np.deg2rad(90) * s),
    }
    return Preset(
        name="humanoid",
        body=Body(segs),
        joint_poses=np.stack([poses[seg.name] for seg in segs], 1),
        rings=[Ring(6, 3.0, 0.6, 0.0, (0, 0, 0.9)), Ring(6, 3.0, 2.1, np.pi / 6, (0, 0, 0.9))],
        bounds=((-0.75, -0.55, 0.0), (0.75, 0.65, 1.8)),
        focal=620.0,
        noise_px=0.5,
        occlusion=True,
        joint_clearance=0.07,
    )


PRESETS = {"arm": arm, "arm_hand": arm_hand, "humanoid": humanoid, "chain": chain}
