"""Synthetic articulated scenes with full ground truth, shared by tests, demo and benchmarks."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
import trimesh

from ..cameras import Cameras, look_at
from ..errors import ConfigError
from ..grid import VoxelGrid
from ..motion import RigidMotion
from ..scene import Scene
from .body import Body
from .presets import PRESETS, Preset
from .procedural import random_preset
from .render import render_silhouettes, visible_from

SIZES = ("small", "full")
SCENES = (*sorted(PRESETS), "random")
"""what ``make_scene`` generates: the presets by name, and the procedural family"""


@dataclass(frozen=True)
class GroundTruth:
    """What the generator knows: S segments, F frames, N points (see the package README)."""

    segment_names: tuple[str, ...]
    motions: RigidMotion
    """batch (S, F): frame_k_from_ref of every segment"""
    point_segment: torch.Tensor
    """(N,) long: segment index of every observation point"""
    points3d: torch.Tensor
    """(F, N, 3) true point positions"""
    meshes: tuple[trimesh.Trimesh, ...]
    """(S,) segment meshes at the reference frame, world coordinates"""
    parents: tuple[int, ...]
    """(S,) parent segment index, -1 for the root"""
    joints: tuple[dict, ...]
    """{"parent", "child", "type", "center", "axis"} per non-root segment, reference-frame world"""

    def contains(self, points: torch.Tensor) -> torch.Tensor:
        """Whether world points (V, 3) lie inside each segment mesh at the reference frame: (S, V)."""
        p = points.detach().cpu().double().numpy()
        inside = np.stack([m.contains(p) for m in self.meshes]) if len(p) else np.zeros((len(self.meshes), 0))
        return torch.from_numpy(inside.astype(bool))

    def labels(self, grid: VoxelGrid) -> torch.Tensor:
        """(X, Y, Z) long: 1 + index of the segment whose mesh holds the voxel centre, 0 for none.

        Where meshes overlap (at the joints) the voxel goes to the mesh it lies deepest in.
        """
        centres = grid.centres(dtype=torch.float64).reshape(-1, 3)
        inside = self.contains(centres)  # (S, V)
        label = torch.zeros(centres.shape[0], dtype=torch.long)
        count = inside.sum(0)
        label[count == 1] = inside[:, count == 1].float().argmax(0) + 1
        multi = (count > 1).nonzero().squeeze(1)
        if len(multi):
            pts = centres[multi].numpy()
            held = inside[:, multi].numpy()  # (S, M): a mesh's depth is wanted only where it holds the voxel
            depth = np.full(held.shape, -np.inf)
            for s, mesh in enumerate(self.meshes):
                if held[s].any():  # inside (``contains``): the depth is the distance to the surface
                    depth[s, held[s]] = trimesh.proximity.closest_point(mesh, pts[held[s]])[1]
            label[multi] = torch.from_numpy(depth.argmax(0)) + 1
        return label.reshape(grid.shape)


@dataclass(frozen=True)
class SyntheticScene:
    """A generated scene and its ground truth."""

    scene: Scene
    truth: GroundTruth
    voxel_size: float
    """voxel size (m) the preset is meant to be run at"""
    preset: str

    def grid(self) -> VoxelGrid:
        """The preset's working grid over ``scene.bounds`` at ``voxel_size``."""
        lo, hi = self.scene.bounds
        return VoxelGrid.from_bounds(lo, hi, self.voxel_size)

    def write(self, path: str | Path, overwrite: bool = False) -> Path:
        """Write a FORMAT.md scene folder with ``ground_truth/`` (atomically)."""
        from ..scene import write_scene

        return write_scene(self.scene, path, overwrite=overwrite, extra=lambda root: write_ground_truth(self, root))


def make_scene(
    preset: str = "arm",
    size: str = "small",
    seed: int = 0,
    *,
    frames: int | None = None,
    noise_px: float | None = None,
    occlusion: bool | None = None,
    dropout: float | None = None,
    distortion: tuple[float, ...] | None = None,
    hidden_segments: tuple[str, ...] = (),
    points_per_segment: int | dict | None = None,
    reference_frame: int = 0,
) -> SyntheticScene:
    """Generate a preset scene (see ``torchseg.synthetic.presets``), or with ``preset="random"``
    the procedural scene of ``seed`` (``torchseg.synthetic.procedural``).

    size: "small" (half resolution, 2 cm voxels: fast enough for CI) or "full"
    (640x480, the preset's voxel size). noise_px: Gaussian pixel noise of the
    observations; occlusion: drop observations hidden by the body itself; dropout:
    probability of losing an observation at random; distortion: OpenCV (k1, k2, p1, p2,
    k3) for every camera; hidden_segments: names of segments that get no observation
    points; points_per_segment: an int for all or {name: count}.
    """
    if preset not in SCENES:
        raise ConfigError(f"preset: expected one of {list(SCENES)}, got {preset!r}")
    if size not in SIZES:
        raise ConfigError(f"size: expected one of {SIZES}, got {size!r}")
    if preset == "random":
        spec: Preset = random_preset(seed, frames)
    else:
        spec = PRESETS[preset]() if frames is None else PRESETS[preset](frames)
    spec = replace(
        spec,
        noise_px=spec.noise_px if noise_px is None else noise_px,
        occlusion=spec.occlusion if occlusion is None else occlusion,
        dropout=spec.dropout if dropout is None else dropout,
    )
    rng = np.random.default_rng(seed)
    body = spec.body
    F = spec.joint_poses.shape[0]
    if not 0 <= reference_frame < F:
        raise ConfigError(f"reference_frame: expected 0 <= reference_frame < {F}, got {reference_frame}")
    scale = 0.5 if size == "small" else 1.0
    voxel = spec.voxel_size * (2.0 if size == "small" else 1.0)
    cameras = _cameras(spec, scale, distortion)
    poses = body.world_poses(spec.joint_poses)  # (F, S, 4, 4)
    posed = [_posed_union(body, poses[f]) for f in range(F)]
    silhouettes = render_silhouettes(cameras, posed)

    counts = _point_counts(body, hidden_segments, points_per_segment)
    local, local_normals, point_segment = _sample_points(body, counts, spec.joint_clearance, rng, cameras,
                                                         poses[reference_frame], posed[reference_frame])
    world = np.einsum("fnij,nj->fni", poses[:, point_segment], np.c_[local, np.ones(len(local))])[..., :3]
    normals = np.einsum("fnij,nj->fni", poses[:, point_segment, :3, :3], local_normals)
    cams64 = cameras.to(dtype=torch.float64)
    uv, _ = cams64.project(torch.from_numpy(world))  # (F, C, N, 2)
    visible = np.zeros(uv.shape[:3], dtype=bool)
    for f in range(F):
        if spec.occlusion:
            visible[f] = visible_from(cameras, posed[f], world[f], normals[f])
        else:
            visible[f] = visible_from(cameras, posed[f], world[f], normals[f], tolerance=np.inf)
    if spec.dropout > 0:
        visible &= rng.random(visible.shape) >= spec.dropout
    uv = uv.numpy() + rng.normal(0.0, spec.noise_px, uv.shape) if spec.noise_px > 0 else uv.numpy()
    uv[~visible] = np.nan

    point_ids = tuple(f"p{i}" for i in range(len(local)))
    scene = Scene(
        name=spec.name,
        frames=F,
        reference_frame=reference_frame,
        cameras=cameras,
        silhouettes=silhouettes,
        point_ids=point_ids,
        uv=torch.from_numpy(uv).float(),
        visible=torch.from_numpy(visible),
        bounds=spec.bounds,
    )
    ref_inv = np.linalg.inv(poses[reference_frame])  # (S, 4, 4)
    frame_from_ref = np.einsum("fsij,sjk->sfik", poses, ref_inv)  # (S, F, 4, 4)
    motions = RigidMotion.from_matrix(torch.from_numpy(frame_from_ref).float())
    truth = GroundTruth(
        segment_names=tuple(seg.name for seg in body.segments),
        motions=motions,
        point_segment=torch.from_numpy(point_segment).long(),
        points3d=torch.from_numpy(world).float(),
        meshes=tuple(seg.mesh.copy().apply_transform(poses[reference_frame, s]) for s, seg in enumerate(body.segments)),
        parents=body.parents,
        joints=_joints(body, poses[reference_frame]),
    )
    return SyntheticScene(scene, truth, voxel, spec.name)


def _cameras(spec: Preset, scale: float, distortion) -> Cameras:
    """The rings' cameras, then the ones placed one by one; ``scale`` shrinks resolution and focal."""
    eyes, targets, focal, size, dist = [], [], [], [], []
    for ring in spec.rings:
        a = ring.phase + 2 * math.pi * np.arange(ring.count) / ring.count
        eyes += list(np.stack([ring.radius * np.cos(a), ring.radius * np.sin(a), np.full(ring.count, ring.height)], -1))
        targets += [ring.target] * ring.count
        focal += [spec.focal] * ring.count
        size += [spec.resolution] * ring.count
        dist += [(0.0,) * 5] * ring.count
    for cam in spec.cameras:
        eyes.append(cam.eye)
        targets.append(cam.target)
        focal.append(cam.focal)
        size.append(cam.resolution)
        dist.append(cam.distortion)
    eye = torch.tensor(np.asarray(eyes, dtype=float))
    target = torch.tensor(np.asarray(targets, dtype=float))
    R, t = look_at(eye, target, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    C = len(eye)
    wh = [(int(round(w * scale)), int(round(h * scale))) for w, h in size]
    K = torch.zeros(C, 3, 3, dtype=torch.float64)
    K[:, 0, 0] = K[:, 1, 1] = torch.tensor(focal, dtype=torch.float64) * scale
    K[:, 0, 2] = torch.tensor([(w - 1) / 2 for w, _ in wh], dtype=torch.float64)
    K[:, 1, 2] = torch.tensor([(h - 1) / 2 for _, h in wh], dtype=torch.float64)
    K[:, 2, 2] = 1
    D = torch.tensor(dist, dtype=torch.float64)
    if distortion is not None:
        D[:] = torch.tensor(distortion, dtype=torch.float64)
    names = tuple(f"cam{c:02d}" for c in range(C))
    return Cameras(names, K.float(), R.float(), t.float(), D.float(), tuple(wh))


def _posed_union(body: Body, poses: np.ndarray) -> trimesh.Trimesh:
    parts = [seg.mesh.copy().apply_transform(poses[s]) for s, seg in enumerate(body.segments)]
    return trimesh.util.concatenate(parts)


def _point_counts(body: Body, hidden, per_segment) -> list[int]:
    names = [seg.name for seg in body.segments]
    unknown = set(hidden) - set(names)
    if unknown:
        raise ConfigError(f"hidden_segments: unknown segments {sorted(unknown)}, valid: {names}")
    counts = []
    for seg in body.segments:
        if isinstance(per_segment, dict):
            n = per_segment.get(seg.name, seg.points)
        else:
            n = seg.points if per_segment is None else per_segment
        counts.append(0 if seg.name in hidden else int(n))
    return counts


def _sample_points(body: Body, counts, clearance: float, rng, cameras: Cameras, ref_poses: np.ndarray,
                   ref_mesh: trimesh.Trimesh, min_views: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Surface points (N, 3) and normals (N, 3) in each segment's local frame, spread out, away from its joints.

    Like markers placed by a person, points are taken where at least ``min_views``
    cameras see them at the reference frame (or where most cameras do, if nowhere).
    """
    local, local_n, owner = [], [], []
    for s, seg in enumerate(body.segments):
        if counts[s] == 0:
            continue
        joints = [np.zeros(3)] if seg.parent >= 0 else []
        joints += [child.offset for child in body.segments if child.parent == s]
        cand, face = trimesh.sample.sample_surface(seg.mesh, 4000, seed=int(rng.integers(1 << 31)))
        normal = seg.mesh.face_normals[face]
        if joints:  # away from the joints, nearer where the segment is too short for the clearance
            d = np.min(np.linalg.norm(cand[:, None] - np.asarray(joints)[None], axis=-1), axis=1)
            far = d > min(clearance, np.quantile(d, 0.75))
            cand, normal = cand[far], normal[far]
        R = ref_poses[s, :3, :3]
        views = visible_from(cameras, ref_mesh, cand @ R.T + ref_poses[s, :3, 3], normal @ R.T).sum(0)
        keep = views >= min(min_views, views.max())
        chosen = _farthest_points(cand[keep], counts[s], rng)
        local.append(cand[keep][chosen])
        local_n.append(normal[keep][chosen])
        owner += [s] * len(chosen)
    if not local:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, dtype=int)
    return np.concatenate(local), np.concatenate(local_n), np.asarray(owner)


def _farthest_points(points: np.ndarray, n: int, rng) -> list[int]:
    chosen = [int(rng.integers(len(points)))]
    dist = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(n - 1):  # n ~ 4 points per segment
        chosen.append(int(dist.argmax()))
        dist = np.minimum(dist, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return chosen


def _joints(body: Body, ref_poses: np.ndarray) -> tuple[dict, ...]:
    joints = []
    for s, seg in enumerate(body.segments):
        if seg.parent < 0:
            continue
        axis = None
        if seg.joint == "hinge":
            a = ref_poses[s, :3, :3] @ seg.axis
            axis = tuple(float(v) for v in a / np.linalg.norm(a))
        joints.append({
            "parent": seg.parent, "child": s, "type": seg.joint,
            "center": tuple(float(v) for v in ref_poses[s, :3, 3]), "axis": axis,
        })
    return tuple(joints)


# ground_truth/ folder -----------------------------------------------------------------

def write_ground_truth(syn: SyntheticScene, root: Path) -> None:
    """Write ``ground_truth/`` into a scene folder: segments.json, joints.json, points.csv, meshes/."""
    gt = Path(root) / "ground_truth"
    (gt / "meshes").mkdir(parents=True, exist_ok=True)
    truth, scene = syn.truth, syn.scene
    segments = []
    for s, name in enumerate(truth.segment_names):
        pts = [scene.point_ids[i] for i in (truth.point_segment == s).nonzero().squeeze(1).tolist()]
        motion = [
            {"frame": f, "R": truth.motions.R[s, f].tolist(), "t": truth.motions.t[s, f].tolist()}
            for f in range(scene.frames)
        ]
        segments.append({"id": s + 1, "name": name, "parent": truth.parents[s] + 1 if truth.parents[s] >= 0 else None,
                         "points": pts, "motion": motion})
        truth.meshes[s].export(gt / "meshes" / f"{s + 1}.ply")
    meta = {"preset": syn.preset, "voxel_size": syn.voxel_size, "reference_frame": scene.reference_frame,
            "segments": segments}
    (gt / "segments.json").write_text(json.dumps(meta, indent=1))
    joints = [{"parent": j["parent"] + 1, "child": j["child"] + 1, "type": j["type"],
               "center": list(j["center"]), "axis": None if j["axis"] is None else list(j["axis"])}
              for j in truth.joints]
    root_id = next(s for s, p in enumerate(truth.parents) if p < 0) + 1
    (gt / "joints.json").write_text(json.dumps({"root": root_id, "joints": joints}, indent=1))
    with open(gt / "points.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["point", "segment"])
        for pid, s in zip(scene.point_ids, truth.point_segment.tolist()):
            w.writerow([pid, s + 1])
    with open(gt / "points3d.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["frame", "point", "x", "y", "z"])
        for f in range(scene.frames):
            for i, pid in enumerate(scene.point_ids):
                w.writerow([f, pid, *(f"{v:.6f}" for v in truth.points3d[f, i].tolist())])


def read_ground_truth(scene_dir: str | Path, point_ids: tuple[str, ...]) -> GroundTruth:
    """Read ``ground_truth/`` of a scene folder back, with points in the order ``point_ids``."""
    gt = Path(scene_dir) / "ground_truth"
    meta = json.loads((gt / "segments.json").read_text())
    joints_doc = json.loads((gt / "joints.json").read_text())
    segs = meta["segments"]
    R = torch.tensor([[m["R"] for m in s["motion"]] for s in segs])
    t = torch.tensor([[m["t"] for m in s["motion"]] for s in segs])
    owner = {}
    with open(gt / "points.csv") as fh:
        for row in csv.DictReader(fh):
            owner[row["point"]] = int(row["segment"]) - 1
    F = R.shape[1]
    pts = torch.full((F, len(point_ids), 3), float("nan"))
    index = {p: i for i, p in enumerate(point_ids)}
    with open(gt / "points3d.csv") as fh:
        for row in csv.DictReader(fh):
            pts[int(row["frame"]), index[row["point"]]] = torch.tensor([float(row[k]) for k in "xyz"])
    return GroundTruth(
        segment_names=tuple(s["name"] for s in segs),
        motions=RigidMotion(R, t),
        point_segment=torch.tensor([owner[p] for p in point_ids]),
        points3d=pts,
        meshes=tuple(trimesh.load(gt / "meshes" / f"{s['id']}.ply", process=False) for s in segs),
        parents=tuple(-1 if s["parent"] is None else s["parent"] - 1 for s in segs),
        joints=tuple({"parent": j["parent"] - 1, "child": j["child"] - 1, "type": j["type"],
                      "center": tuple(j["center"]), "axis": None if j["axis"] is None else tuple(j["axis"])}
                     for j in joints_doc["joints"]),
    )
