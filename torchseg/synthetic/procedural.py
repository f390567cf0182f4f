"""Procedural articulated scenes: ``make_scene("random", seed=S)``, a different capture per seed.

The presets are four hand-made scenes; this family draws every parameter a real capture
varies, so that accuracy is measured over a distribution rather than on four points of it:

- a kinematic tree of 2-15 segments from one of five families, chosen by ``seed % 5``
  (so that any run of consecutive seeds covers them evenly): a chain, a hand (a palm and
  2-5 fingers of 1-3 phalanges), a quadruped, a humanoid, and a CAD-like robot arm;
- segment shapes of every thickness: capsules, spindles, tapered capsules, boxes and plates,
  ellipsoids, bent limbs (boolean unions), thick torsos; robot links with motor housings
  along the joint axis that nest into the neighbouring link, links offset from their joint
  (the joint axis far from the contact), and bodies that several others touch;
- hinge and ball joints, with large motions, small ones (4-8 degrees) and ones that start
  late (neighbours that barely move relative to each other for many frames); no segment
  turns more than ``MAX_STEP_DEG`` between two frames, and no two segments that are not
  parent and child interpenetrate in any frame;
- 6-16 cameras at varied distances, heights and resolutions, some zoomed in so that they
  see only part of the object, some with lens distortion;
- 0-4 observation points per segment (the root has 3 or 4), some near the joints, click
  noise of 0-1 px, occlusion, random dropout.

The result is a ``Preset`` that ``generator.make_scene`` renders like any other.
"""

from __future__ import annotations

import math

import numpy as np
import trimesh

from .body import Body, Segment, box, capsule, ellipsoid, homogeneous, rotation, rotation_from_z, spindle
from .presets import CameraSpec, Preset, _ball, _root

FAMILIES = ("chain", "hand", "quadruped", "humanoid", "robot")
MAX_STEP_DEG = 25.0
"""most a segment turns in the world between two consecutive frames (the searches start from the last frame)"""
MAX_JOINT_STEP_DEG = 10.0
"""most a joint turns between two consecutive frames"""
MIN_RADIUS = 0.02
"""m: the thinnest half-thickness of any part (2 voxels at the full size's 1 cm)"""
RESOLUTIONS = ((640, 480), (800, 600), (1024, 768), (720, 540), (960, 720))


def random_preset(seed: int, frames: int | None = None) -> Preset:
    """The procedural scene of ``seed``: body, animation over ``frames`` (default 8-16), cameras."""
    # one stream each for the body, its animation and the cameras, so that a seed's body is the
    # same at any frame count
    body_rng, motion_rng, camera_rng = (np.random.default_rng([int(seed), 0x5E6, k]) for k in range(3))
    family = FAMILIES[int(seed) % len(FAMILIES)]
    F = int(motion_rng.integers(8, 17)) if frames is None else int(frames)
    attempts = 0
    body = Body(_BUILDERS[family](body_rng))
    while True:  # redraw the animation until no two parts collide (and, rarely, the body)
        attempts += 1
        poses = _animate(body, F, motion_rng)
        if not _collides(body, poses):
            break
        if attempts % 30 == 0:
            body = Body(_BUILDERS[family](body_rng))
        if attempts == 120:  # pragma: no cover - every family settles well within the attempts
            raise RuntimeError(f"random scene {seed}: no collision-free animation found")
    world = body.world_poses(poses)
    lo, hi = _extent(body, world)
    centre, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo) / 2)
    cams = _cameras(camera_rng, centre, radius, lo, hi)
    margin = 0.06
    return Preset(
        name=f"random{seed}",
        body=body,
        joint_poses=poses,
        rings=[],
        bounds=(tuple(float(v) for v in lo - margin), tuple(float(v) for v in hi + margin)),
        noise_px=float(camera_rng.uniform(0.0, 1.0)),
        occlusion=True,
        dropout=float(camera_rng.choice([0.0, 0.0, 0.05, 0.1])),
        joint_clearance=float(body_rng.uniform(0.02, 0.06)),
        cameras=cams,
        extras={"family": family, "attempts": attempts},
    )


# shapes ------------------------------------------------------------------------------

def _limb(rng, length: float, radius: float, direction, kinds=None) -> tuple[trimesh.Trimesh, np.ndarray]:
    """A limb-like part from the local origin along ``direction``; returns (mesh, end), end the point a
    child hangs from."""
    kinds = kinds or ("capsule", "spindle", "tapered", "box", "plate", "ellipsoid", "bent")
    kind = kinds[int(rng.integers(len(kinds)))]
    end = np.array([0.0, 0.0, length])
    if kind == "capsule":
        m = capsule(length, radius, (0, 0, 1))
    elif kind == "spindle":
        m = spindle(length, radius, min(0.02, 0.5 * radius), (0, 0, 1))
    elif kind == "tapered":  # thinner towards the child
        m = capsule(length, radius, (0, 0, 1))
        taper = rng.uniform(0.2, 0.45)
        z = np.clip(m.vertices[:, 2] / length, 0, 1)
        scale = np.maximum(1 - taper * z, MIN_RADIUS / radius)
        m.vertices[:, :2] *= scale[:, None]
    elif kind == "box":
        a, b = rng.uniform(0.8, 1.25, 2)
        m = box((2 * radius * a, 2 * radius * b, length + radius), (0, 0, length / 2))
    elif kind == "plate":  # wide and flat
        m = box((2 * radius * rng.uniform(1.8, 2.6), 2 * MIN_RADIUS * rng.uniform(1.0, 1.3), length + radius),
                (0, 0, length / 2))
    elif kind == "ellipsoid":
        m = ellipsoid((radius, radius * rng.uniform(0.8, 1.2), length / 2 + 0.5 * radius), (0, 0, length / 2))
    else:  # bent: two capsules at an angle, a limb with a fixed elbow
        bend = np.deg2rad(rng.uniform(20, 40)) * rng.choice([-1, 1])
        half = length / 2
        first = capsule(half, radius, (0, 0, 1))
        d2 = np.array([math.sin(bend), 0.0, math.cos(bend)])
        second = capsule(half, radius * 0.9, d2).apply_translation([0, 0, half])
        m = trimesh.boolean.union([first, second], engine="manifold")
        end = np.array([0, 0, half]) + half * d2
    R = rotation_from_z(direction)
    m.apply_transform(homogeneous(R))
    return m, R @ end


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def _perpendicular(rng, d) -> np.ndarray:
    """A random unit vector perpendicular to ``d``."""
    v = np.cross(d, rng.normal(size=3))
    return _unit(v)


def _housing(axis, radius: float, width: float, centre) -> trimesh.Trimesh:
    """A motor housing: a cylinder of ``radius`` and ``width`` along ``axis`` centred at ``centre``."""
    m = trimesh.creation.cylinder(radius=radius, height=width, sections=24)
    m.apply_transform(homogeneous(rotation_from_z(axis)))
    return m.apply_translation(centre)


def _union(parts) -> trimesh.Trimesh:
    return trimesh.boolean.union(parts, engine="manifold") if len(parts) > 1 else parts[0]


def _points(rng, root: bool = False) -> int:
    """Observation points of one segment: 0-4, most often 3-4; the root always 3 or 4."""
    if root:
        return int(rng.choice([3, 4]))
    return int(rng.choice([0, 1, 2, 3, 4], p=[0.12, 0.1, 0.13, 0.25, 0.4]))


# families ----------------------------------------------------------------------------

def _joint(rng, d, hinge_p: float = 0.6) -> tuple[str, np.ndarray | None]:
    if rng.random() < hinge_p:
        return "hinge", _perpendicular(rng, d)
    return "ball", None


def _chain(rng) -> list[Segment]:
    n = int(rng.integers(2, 7))
    d = _unit([1.0, 0.0, rng.uniform(-0.2, 0.2)])
    radius = rng.uniform(0.035, 0.07)
    length = rng.uniform(0.18, 0.32)
    mesh, end = _limb(rng, length, radius, d)
    segs = [Segment("link0", mesh, points=_points(rng, root=True))]
    for i in range(1, n):
        radius = max(MIN_RADIUS, radius * rng.uniform(0.75, 1.05))
        length = rng.uniform(0.14, 0.3)
        joint, axis = _joint(rng, d)
        mesh, nxt = _limb(rng, length, radius, d)
        segs.append(Segment(f"link{i}", mesh, parent=i - 1, offset=end, joint=joint, axis=axis, points=_points(rng)))
        end = nxt
    return segs


def _hand(rng) -> list[Segment]:
    fingers = int(rng.integers(2, 6))
    radius = rng.uniform(MIN_RADIUS, 0.03)
    spacing = 2 * radius + rng.uniform(0.045, 0.07)  # fingers the hull keeps apart
    width = (fingers - 1) * spacing + 2 * radius + rng.uniform(0.02, 0.06)
    depth = rng.uniform(0.16, 0.24)
    thick = rng.uniform(0.025, 0.035)
    segs = [Segment("palm", box((width, depth, 2 * thick), (0, depth / 2, 0)), points=_points(rng, root=True))]
    xs = (np.arange(fingers) - (fingers - 1) / 2) * spacing
    for fi, x in enumerate(xs):
        phalanges = int(rng.integers(1, 4))
        d = _unit([0.15 * x / width, 1.0, 0.0])
        offset = np.array([x, depth, 0.0])
        parent = 0
        for p in range(phalanges):
            if len(segs) >= 15:
                break
            length = rng.uniform(0.07, 0.13)
            mesh, end = _limb(rng, length, radius, d, kinds=("capsule", "tapered", "box", "spindle"))
            joint = "ball" if p == 0 and rng.random() < 0.4 else "hinge"
            axis = np.array([1.0, 0.0, 0.0]) if joint == "hinge" else None
            segs.append(Segment(f"finger{fi}_{p}", mesh, parent=parent, offset=offset, joint=joint, axis=axis,
                                points=_points(rng)))
            parent, offset = len(segs) - 1, end
    return segs


def _quadruped(rng) -> list[Segment]:
    half_len = rng.uniform(0.22, 0.32)
    torso = ellipsoid((half_len, rng.uniform(0.09, 0.13), rng.uniform(0.08, 0.11)))
    segs = [Segment("torso", torso, points=_points(rng, root=True))]
    down = np.array([0.0, 0.0, -1.0])
    leg_r = rng.uniform(0.028, 0.04)
    for name, sx, sy in (("front_left", 1, 1), ("front_right", 1, -1), ("hind_left", -1, 1), ("hind_right", -1, -1)):
        thigh_l, shin_l = rng.uniform(0.16, 0.24), rng.uniform(0.16, 0.24)
        mesh, end = _limb(rng, thigh_l, leg_r, down, kinds=("capsule", "tapered", "spindle"))
        joint = "ball" if rng.random() < 0.5 else "hinge"
        segs.append(Segment(f"{name}_thigh", mesh, parent=0, offset=np.array([sx * half_len * 0.7, sy * 0.07, -0.04]),
                            joint=joint, axis=np.array([0.0, 1.0, 0.0]) if joint == "hinge" else None,
                            points=_points(rng)))
        mesh, _ = _limb(rng, shin_l, max(MIN_RADIUS, 0.85 * leg_r), down, kinds=("capsule", "tapered", "box"))
        segs.append(Segment(f"{name}_shin", mesh, parent=len(segs) - 1, offset=end, joint="hinge",
                            axis=np.array([0.0, 1.0, 0.0]), points=_points(rng)))
    neck = _unit([1.0, 0.0, rng.uniform(0.3, 0.8)])
    head, _ = _limb(rng, rng.uniform(0.12, 0.18), rng.uniform(0.045, 0.06), neck, kinds=("ellipsoid", "box", "capsule"))
    segs.append(Segment("head", head, parent=0, offset=np.array([half_len * 0.95, 0.0, 0.04]), joint="ball",
                        points=_points(rng)))
    if rng.random() < 0.5:
        tail, _ = _limb(rng, rng.uniform(0.15, 0.25), MIN_RADIUS * rng.uniform(1.0, 1.3), _unit([-1.0, 0.0, 0.3]),
                        kinds=("capsule", "tapered"))
        segs.append(Segment("tail", tail, parent=0, offset=np.array([-half_len * 0.95, 0.0, 0.03]), joint="ball",
                            points=_points(rng)))
    return segs


def _humanoid(rng) -> list[Segment]:
    s = rng.uniform(0.85, 1.1)  # body scale
    down = np.array([0.0, 0.0, -1.0])
    segs = [
        Segment("pelvis", ellipsoid((0.15 * s, 0.10 * s, 0.09 * s)), points=_points(rng, root=True)),
        Segment("torso", ellipsoid((0.16 * s, 0.105 * s, 0.24 * s), (0, 0, 0.22 * s)), parent=0,
                offset=np.array([0, 0, 0.06 * s]), joint="ball", points=_points(rng)),
        Segment("head", ellipsoid((0.085 * s, 0.10 * s, 0.115 * s), (0, 0, 0.11 * s)), parent=1,
                offset=np.array([0, 0, 0.43 * s]), joint="ball", points=_points(rng)),
    ]
    hands, feet = rng.random() < 0.5, rng.random() < 0.5
    for side, sx in (("right", 1), ("left", -1)):
        out = _unit([sx * rng.uniform(0.25, 0.45), 0.0, -1.0])
        mesh, end = _limb(rng, 0.27 * s, 0.045 * s, out, kinds=("capsule", "spindle", "tapered"))
        segs.append(Segment(f"{side}_upper_arm", mesh, parent=1, offset=np.array([sx * 0.21 * s, 0, 0.38 * s]),
                            joint="ball", points=_points(rng)))
        mesh, end2 = _limb(rng, 0.25 * s, 0.037 * s, out, kinds=("capsule", "spindle", "tapered", "box"))
        segs.append(Segment(f"{side}_forearm", mesh, parent=len(segs) - 1, offset=end, joint="hinge",
                            axis=np.array([1.0, 0.0, 0.0]), points=_points(rng)))
        if hands:
            mesh = box((0.035 * s, 0.08 * s, 0.11 * s), (0, 0, -0.06 * s))
            segs.append(Segment(f"{side}_hand", mesh, parent=len(segs) - 1, offset=end2, joint="hinge",
                                axis=np.array([1.0, 0.0, 0.0]), points=_points(rng)))
    for side, sx in (("right", 1), ("left", -1)):
        mesh, end = _limb(rng, 0.40 * s, 0.065 * s, down, kinds=("capsule", "spindle", "tapered"))
        segs.append(Segment(f"{side}_thigh", mesh, parent=0, offset=np.array([sx * 0.09 * s, 0, -0.04 * s]),
                            joint="ball", points=_points(rng)))
        mesh, end2 = _limb(rng, 0.40 * s, 0.05 * s, down, kinds=("capsule", "spindle", "tapered"))
        segs.append(Segment(f"{side}_shin", mesh, parent=len(segs) - 1, offset=end, joint="hinge",
                            axis=np.array([1.0, 0.0, 0.0]), points=_points(rng)))
        if feet and len(segs) < 15:
            mesh = box((0.08 * s, 0.2 * s, 0.05 * s), (0, 0.06 * s, -0.04 * s))
            segs.append(Segment(f"{side}_foot", mesh, parent=len(segs) - 1, offset=end2, joint="hinge",
                                axis=np.array([1.0, 0.0, 0.0]), points=_points(rng)))
    return segs


def _robot(rng) -> list[Segment]:
    """A CAD-like arm: a base, links with motor housings along each hinge axis, and offsets."""
    n = int(rng.integers(3, 8))
    base_r = rng.uniform(0.08, 0.12)
    base = trimesh.creation.cylinder(radius=base_r, height=0.1, sections=32).apply_translation([0, 0, 0.05])
    segs = [Segment("base", base, points=_points(rng, root=True))]
    origin_in_parent = np.array([0.0, 0.0, 0.1])
    up = np.array([0.0, 0.0, 1.0])
    d = up
    for i in range(1, n):
        # a pitch joint across the link, or now and then a roll joint about it
        axis = up if i == 1 else (_perpendicular(rng, d) if rng.random() < 0.7 else d)
        radius = rng.uniform(0.03, 0.05)
        length = rng.uniform(0.14, 0.26)
        if i > 1:
            d = _unit(d + rng.normal(scale=0.5, size=3))
        parts = []
        hr, hw = radius * rng.uniform(1.2, 1.5), radius * rng.uniform(2.2, 3.0)
        side = 0.0
        if abs(axis @ d) < 0.9 and rng.random() < 0.5:  # the link hangs off the housing's side: offset link
            side = rng.choice([-1.0, 1.0]) * (hw / 2 + radius * 0.6)
        start = axis * side
        link, end = _limb(rng, length, radius, d, kinds=("box", "capsule", "tapered"))
        parts.append(link.apply_translation(start))
        # the housing of this joint, nested into the parent's end
        parts.append(_housing(axis, hr, hw, np.zeros(3)))
        mesh = _union(parts)
        segs.append(Segment(f"link{i}", mesh, parent=i - 1, offset=origin_in_parent, joint="hinge", axis=axis,
                            points=_points(rng)))
        origin_in_parent = start + end
    return segs


_BUILDERS = {"chain": _chain, "hand": _hand, "quadruped": _quadruped, "humanoid": _humanoid, "robot": _robot}


# animation ---------------------------------------------------------------------------

def _profile(rng, s: np.ndarray) -> np.ndarray:
    """(F,) a joint's motion over the sequence s in [0, 1]: one of ramp, ease, late, there-and-back."""
    kind = int(rng.integers(5))
    if kind == 0:
        return s
    if kind == 1:
        return (1 - np.cos(np.pi * s)) / 2
    if kind == 2:  # barely moves for the first frames
        return s ** rng.uniform(2.0, 3.0)
    if kind == 3:
        return np.sin(np.pi * s)
    return np.sin(0.75 * np.pi * s) / np.sin(0.75 * np.pi)


def _amplitude(rng, profile: np.ndarray) -> float:
    """Radians: mostly large (20-70 degrees), sometimes small (4-8), at most ``MAX_JOINT_STEP_DEG`` a frame."""
    deg = rng.uniform(4, 8) if rng.random() < 0.2 else rng.uniform(20, 70)
    steepest = max(float(np.abs(np.diff(profile)).max()), 1e-9) if len(profile) > 1 else 1.0
    deg = min(deg, MAX_JOINT_STEP_DEG / steepest)
    return float(np.deg2rad(deg) * rng.choice([-1, 1]))


def _term(rng, s: np.ndarray) -> tuple[float, np.ndarray]:
    profile = _profile(rng, s)
    return _amplitude(rng, profile), profile


def _animate(body: Body, F: int, rng) -> np.ndarray:
    """(F, S, 4, 4) joint transforms; amplitudes scaled down until no segment turns more than
    ``MAX_STEP_DEG`` in the world between two frames."""
    s = np.arange(F) / max(F - 1, 1)
    S = len(body.segments)
    drift = rng.uniform(-0.08, 0.08, 3)
    root_axis = _unit([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), 1.0])
    root_angle = np.deg2rad(rng.uniform(-30, 30))
    root_profile = _profile(rng, s)
    curves = []
    for seg in body.segments[1:]:
        start = np.deg2rad(rng.uniform(-20, 20))  # the reference pose is not straight
        if seg.joint == "hinge":
            curves.append(("hinge", seg.axis, start, [_term(rng, s)]))
        else:
            axes = [_unit(rng.normal(size=3)) for _ in range(2)]
            curves.append(("ball", axes, start, [_term(rng, s) for _ in axes]))
    scale = 1.0
    for _ in range(30):
        poses = np.zeros((F, S, 4, 4))
        turn = root_axis[None] * (root_angle * scale * root_profile)[:, None]
        poses[:, 0] = _root(F, drift[None] * s[:, None] * scale, turn)
        for j, (kind, axis, start, terms) in enumerate(curves, start=1):
            if kind == "hinge":
                angle = start + scale * sum(a * p for a, p in terms)
                poses[:, j] = homogeneous(rotation(axis, angle))
            else:
                rotvec = sum(scale * a * p[:, None] * ax[None] for (a, p), ax in zip(terms, axis))
                rotvec = rotvec + start * axis[0][None]
                poses[:, j] = _ball(rotvec)
        world = body.world_poses(poses)
        R = world[..., :3, :3]
        step = np.einsum("fsji,fsjk->fsik", R[:-1], R[1:])  # (F-1, S, 3, 3) relative rotations
        cos = np.clip((np.trace(step, axis1=-2, axis2=-1) - 1) / 2, -1, 1)
        if F < 2 or np.rad2deg(np.arccos(cos)).max() <= MAX_STEP_DEG:
            return poses
        scale *= 0.9
    return poses


def _collides(body: Body, joint_poses: np.ndarray, samples: int = 300) -> bool:
    """Whether two segments that are not parent and child interpenetrate in some frame."""
    world = body.world_poses(joint_poses)
    segs = body.segments
    pts = [trimesh.sample.sample_surface(seg.mesh, samples, seed=s)[0] for s, seg in enumerate(segs)]
    for f in range(world.shape[0]):  # F ~ 16 frames x S^2 / 2 pairs of ray tests, each batched over points
        meshes = [seg.mesh.copy().apply_transform(world[f, s]) for s, seg in enumerate(segs)]
        moved = [p @ world[f, s, :3, :3].T + world[f, s, :3, 3] for s, p in enumerate(pts)]
        for a in range(len(segs)):
            for b in range(len(segs)):
                if a == b or segs[a].parent == b or segs[b].parent == a:
                    continue
                lo, hi = meshes[b].bounds
                cand = moved[a][((moved[a] >= lo - 0.03) & (moved[a] <= hi + 0.03)).all(1)]
                if len(cand) and meshes[b].contains(cand).any():
                    return True
                if len(cand) and b > a:  # too close to tell apart in the hull: closer than 2 cm
                    d = np.abs(trimesh.proximity.signed_distance(meshes[b], cand[:64]))
                    if (d < 0.02).any():
                        return True
    return False


def _extent(body: Body, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for f in range(world.shape[0]):
        for s, seg in enumerate(body.segments):
            v = seg.mesh.vertices @ world[f, s, :3, :3].T + world[f, s, :3, 3]
            lo, hi = np.minimum(lo, v.min(0)), np.maximum(hi, v.max(0))
    return lo, hi


# cameras -----------------------------------------------------------------------------

def _cameras(rng, centre: np.ndarray, radius: float, lo: np.ndarray, hi: np.ndarray) -> list[CameraSpec]:
    """6-16 cameras around the object: varied distance, height and resolution; a few zoomed in on a part."""
    C = int(rng.integers(6, 17))
    az = 2 * np.pi * (np.arange(C) + rng.uniform(-0.3, 0.3, C)) / C + rng.uniform(0, 2 * np.pi)
    elevation = np.deg2rad(rng.uniform(-5, 50, C))
    distance = radius * rng.uniform(3.0, 5.5, C)
    zoomed = set(rng.choice(C, size=int(rng.integers(0, 3)), replace=False).tolist())
    distorted = rng.random() < 0.3
    out = []
    for c in range(C):
        direction = np.array([np.cos(az[c]) * np.cos(elevation[c]), np.sin(az[c]) * np.cos(elevation[c]),
                              np.sin(elevation[c])])
        eye = centre + distance[c] * direction
        w, h = RESOLUTIONS[int(rng.integers(len(RESOLUTIONS)))]
        target = centre.copy()
        fill = rng.uniform(0.7, 0.9)  # of the image's half height the object's radius takes
        if c in zoomed:  # sees only part of the object
            target = lo + rng.uniform(0.25, 0.75, 3) * (hi - lo)
            fill *= rng.uniform(1.6, 2.2)
        focal = fill * (min(w, h) / 2) * distance[c] / radius
        dist = (0.0,) * 5
        if distorted:
            dist = (float(rng.uniform(-0.12, 0.12)), float(rng.uniform(-0.03, 0.03)), 0.0, 0.0, 0.0)
        out.append(CameraSpec(tuple(eye), tuple(target), float(focal), (int(w), int(h)), dist))
    return out
