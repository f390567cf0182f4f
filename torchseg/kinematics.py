"""Kinematics of a segmented articulated object: adjacency, joints and the kinematic tree.

Segments are the labels of the reference-frame voxel segmentation; their motions are
``frame_f_from_ref`` (S, F). Two segments are *adjacent* when their voxels touch. A joint
between segments a and b is the point c that both carry along: ``T_a(f) c = T_b(f) c`` in
every frame f, solved by linear least squares in float64. Its type comes from the relative
rotations ``R_a(f)^T R_b(f)`` (the motion of b seen from a, in reference-frame world
coordinates): *hinge* when they all keep one axis fixed, *ball* otherwise, *rigid* when the
two never move apart, *undetermined* when they turn too little to locate a centre.

Centres and axes are in reference-frame world coordinates (metres), residuals in mm, as
FORMAT.md ``joints.json`` wants. Everything runs on the device of the labels.
"""

from __future__ import annotations

import math
import operator
import re
import warnings
from dataclasses import dataclass
from itertools import product
from typing import NamedTuple

import torch

from .errors import ConfigError, ShapeError, check_choice, check_finite, check_number, check_shape
from .grid import VoxelGrid
from .motion import RigidMotion, rotation_angle

#: Joint types of ``joints.json``, in the order of ``JointFit.kind``'s codes.
JOINT_TYPES = ("hinge", "ball", "rigid", "undetermined")
HINGE, BALL, RIGID, UNDETERMINED = range(4)
CONNECTIVITIES = (6, 18, 26)


@dataclass(frozen=True)
class KinematicsConfig:
    """Joint fitting and kinematic tree."""

    connectivity: int = 6
    """Voxel neighbourhood that counts as contact between two segments: 6 (faces), 18 (edges) or 26 (corners)."""
    min_rotation_deg: float = 5.0
    """A pair whose relative rotation never reaches this turns too little to locate a centre: undetermined or rigid."""
    hinge_tolerance_deg: float = 2.5
    """Hinge when no frame's relative rotation tilts the best common axis by more than this; ball otherwise."""
    ball_min_spread: float = 0.01
    """A ball's centre is solved in full only when its relative rotations turn about their weakest axis at least this
    share of the strongest (eigenvalue ratio of the normal matrix); below it, rotations about nearly one axis do not
    place the centre along that axis, and the contact gives that coordinate, as for a hinge."""
    rigid_rotation_deg: float = 2.0
    """Rigid needs the relative rotation to stay under this in every frame (and the drift test below)."""
    rigid_translation_voxels: float = 1.0
    """Rigid needs the two segments' contact point to drift apart by at most this many voxels in every frame."""
    contact_weight_mm: float = 1.0
    """Tree edge cost is residual_mm + contact_weight_mm / sqrt(contact voxels): broad contacts win among equal fits."""
    root: int | None = None
    """Segment id to root the tree at; None roots it at the segment with the most voxels."""
    chunk_bytes: int = 256 * 2**20
    """Memory budget (bytes) of the nearest-voxel search between segments that do not touch."""

    def __post_init__(self):
        check_choice("kinematics.connectivity", self.connectivity, CONNECTIVITIES)
        for name in ("min_rotation_deg", "hinge_tolerance_deg", "rigid_rotation_deg",
                     "rigid_translation_voxels", "contact_weight_mm", "ball_min_spread"):
            check_number(f"kinematics.{name}", getattr(self, name), minimum=0)
        check_number("kinematics.rigid_rotation_deg", self.rigid_rotation_deg, maximum=self.min_rotation_deg,
                     expected=f"at most min_rotation_deg ({self.min_rotation_deg})")
        if self.root is not None and (not isinstance(self.root, int) or isinstance(self.root, bool)):
            raise ConfigError(f"kinematics.root: expected a segment id (int) or None, got {self.root!r}")
        check_number("kinematics.chunk_bytes", self.chunk_bytes, integer=True, minimum=2**16)


@dataclass(frozen=True)
class Joint:
    """One joint of the tree, in reference-frame world coordinates."""

    parent: int
    """segment id of the parent"""
    child: int
    """segment id of the child"""
    type: str
    """one of JOINT_TYPES"""
    center: tuple[float, float, float]
    """joint centre (m); for a hinge the point of the axis line nearest the contact; else see ``fit_joints``"""
    axis: tuple[float, float, float] | None
    """unit hinge axis (largest component positive), None for other types"""
    residual_mm: float
    """RMS over frames of |T_parent(f) c - T_child(f) c|"""
    contact_voxels: int
    """touching voxel pairs between parent and child at the reference frame (0: attached without contact)"""
    rotation_deg: float
    """largest relative rotation over the frames"""
    off_axis_deg: float
    """largest tilt of the best common axis by a relative rotation (0 for a perfect hinge)"""

    def to_json(self) -> dict:
        """The joint as a ``joints.json`` entry (FORMAT.md)."""
        return {"parent": self.parent, "child": self.child, "type": self.type, "center": list(self.center),
                "axis": None if self.axis is None else list(self.axis), "residual_mm": self.residual_mm}


@dataclass(frozen=True)
class Kinematics:
    """Segments (S,), their adjacency and the kinematic tree: S - 1 joints, parents before children."""

    ids: tuple[int, ...]
    """(S,) segment ids, in the order of the motions"""
    names: tuple[str, ...]
    """(S,) segment names"""
    root: int
    """segment id of the tree's root"""
    joints: tuple[Joint, ...]
    """(S - 1,) one per non-root segment, in breadth-first order from the root"""
    adjacency: torch.Tensor
    """(S, S) long: touching voxel pairs between segments at the reference frame (symmetric, 0 diagonal)"""
    voxels: torch.Tensor
    """(S,) long: voxels of each segment"""
    centroids: torch.Tensor
    """(S, 3) float64: centroid of each segment's voxels (NaN for a segment without voxels)"""

    @property
    def parents(self) -> dict[int, int | None]:
        """Parent id of every segment id (None for the root)."""
        out: dict[int, int | None] = {self.root: None}
        out.update({j.child: j.parent for j in self.joints})
        return {i: out[i] for i in self.ids}

    def pivots(self) -> torch.Tensor:
        """(S, 3) float64: the point each segment turns about, its joint centre (the root: its centroid)."""
        out = torch.nan_to_num(self.centroids, nan=0.0)  # a root without voxels turns about the origin
        for j in self.joints:
            out[self.index(j.child)] = torch.tensor(j.center, dtype=out.dtype, device=out.device)
        return out

    def children(self, segment_id: int) -> tuple[int, ...]:
        """Ids of the segments hung from ``segment_id``, in joint order."""
        return tuple(j.child for j in self.joints if j.parent == segment_id)

    def index(self, segment_id: int) -> int:
        """Position 0..S-1 of a segment id in ``ids`` (and in the motions)."""
        try:
            return self.ids.index(segment_id)
        except ValueError:
            raise ShapeError(f"segment id: expected one of {list(self.ids)}, got {segment_id!r}") from None

    def identifiers(self) -> tuple[str, ...]:
        """(S,) names made safe and unique for BVH, URDF and glTF: [A-Za-z0-9_], not starting with a digit."""
        out = []
        for i, name in zip(self.ids, self.names, strict=True):
            ident = re.sub(r"\W", "_", name, flags=re.ASCII) or f"segment_{i}"
            if ident[0].isdigit():
                ident = f"s{ident}"
            out.append(ident)
        dup = {n for n in out if out.count(n) > 1}
        return tuple(f"{n}_{i}" if n in dup else n for n, i in zip(out, self.ids, strict=True))

    def to(self, device) -> Kinematics:
        return Kinematics(self.ids, self.names, self.root, self.joints, self.adjacency.to(device),
                          self.voxels.to(device), self.centroids.to(device))

    def to_json(self) -> dict:
        """``joints.json`` as FORMAT.md lays it out: {"root": id, "joints": [...]}."""
        return {"root": self.root, "joints": [j.to_json() for j in self.joints]}


class Adjacency(NamedTuple):
    """Contacts between segments at the reference frame."""

    contact: torch.Tensor
    """(S, S) long: touching voxel pairs (symmetric, zero diagonal)"""
    centre: torch.Tensor
    """(S, S, 3) float64: mean world midpoint of the touching pairs, NaN where there is none"""


class JointFit(NamedTuple):
    """Joints fitted to P pairs of segments (see ``fit_joints``)."""

    center: torch.Tensor
    """(P, 3) float64 joint centres (m)"""
    axis: torch.Tensor
    """(P, 3) float64 unit best common rotation axis (largest component positive); meaningful for hinges"""
    kind: torch.Tensor
    """(P,) long codes into JOINT_TYPES"""
    residual_mm: torch.Tensor
    """(P,) float64 RMS over frames of |T_a c - T_b c| (mm)"""
    rotation_deg: torch.Tensor
    """(P,) float64 largest relative rotation"""
    off_axis_deg: torch.Tensor
    """(P,) float64 largest tilt of ``axis`` by a relative rotation"""
    drift: torch.Tensor
    """(P,) float64 largest |T_a anchor - T_b anchor| (m)"""


# public API ----------------------------------------------------------------------------


def segment_adjacency(resolved: torch.Tensor, grid: VoxelGrid, ids, connectivity: int = 6) -> Adjacency:
    """Which segments touch, how broadly and where.

    resolved: (X, Y, Z) integer labels of ``grid`` (segment id >= 1; 0, -1, -2 are ignored).
    ids: (S,) distinct segment ids (a sequence or tensor of ints). Each pair of neighbouring
    voxels (``connectivity`` 6, 18 or 26) with two different segment labels is one contact;
    one shifted comparison per neighbour offset, no loop over voxels.
    """
    lab, S = _segment_index(resolved, grid, ids)
    if connectivity not in CONNECTIVITIES:
        raise ConfigError(f"connectivity: expected one of {list(CONNECTIVITIES)}, got {connectivity!r}")
    device = lab.device
    count = torch.zeros(S * S, dtype=torch.long, device=device)
    total = torch.zeros(S * S, 3, dtype=torch.float64, device=device)
    shape = lab.shape
    for off in _half_offsets(connectivity):
        src = tuple(slice(max(0, -o), n - max(0, o)) for o, n in zip(off, shape, strict=True))
        dst = tuple(slice(max(0, o), n - max(0, -o)) for o, n in zip(off, shape, strict=True))
        u, v = lab[src], lab[dst]
        touch = (u >= 0) & (v >= 0) & (u != v)
        ijk = touch.nonzero()  # (n, 3) in the source slice
        if ijk.shape[0] == 0:
            continue
        a, b = u[touch], v[touch]
        key = torch.minimum(a, b) * S + torch.maximum(a, b)
        start = torch.tensor([s.start for s in src], device=device)
        mid = ijk.double() + start + torch.tensor(off, device=device, dtype=torch.float64) / 2
        count += torch.bincount(key, minlength=S * S)
        total.index_add_(0, key, mid)
    count = count.reshape(S, S)
    total = total.reshape(S, S, 3)
    count = count + count.T
    total = total + total.transpose(0, 1)
    centre = grid.index_to_world(total / count[..., None].clamp_min(1))
    centre = torch.where(count[..., None] > 0, centre, torch.full_like(centre, float("nan")))
    return Adjacency(count, centre)


def fit_joints(motion_a: RigidMotion, motion_b: RigidMotion, anchor: torch.Tensor,
               config: KinematicsConfig = KinematicsConfig(), voxel_size: float = 0.01) -> JointFit:
    """Fit a joint to each of P pairs of segments from their motions (P, F), frame_f_from_ref.

    anchor (P, 3): where the pair touches (their contact centroid), used where the motions do
    not fix the centre. The centre solves ``(R_a - R_b) c = t_b - t_a`` stacked over frames
    (least squares, float64) through the eigen-decomposition of the normal matrix
    ``M = sum_f (I - R_rel)^T (I - R_rel)``, ``R_rel = R_a^T R_b``; M's least eigenvector is
    the axis that the relative rotations move least, the hinge axis. Per type:

    - ball: the full least-squares centre, when the relative rotations spread over the axes
      (M's eigenvalues: least >= ``ball_min_spread`` x largest); else as for a hinge;
    - hinge: the centre is free along the axis, so the solve is restricted to the plane
      through the anchor normal to the axis: the point of the axis line nearest the anchor;
    - rigid, undetermined: the anchor (any point fits a rigid pair).

    Types: undetermined when the largest relative rotation is under ``min_rotation_deg``
    unless rigid (rotation under ``rigid_rotation_deg`` and the anchor drifts by at most
    ``rigid_translation_voxels * voxel_size``); else hinge when every relative rotation tilts
    the axis by at most ``hinge_tolerance_deg``, else ball.
    """
    check_shape("motion_a.t", motion_a.t, ("P", "F", 3))
    check_shape("motion_b.t", motion_b.t, ("P", "F", 3))
    if motion_a.batch_shape != motion_b.batch_shape:
        raise ShapeError(f"motion_b: expected batch shape {tuple(motion_a.batch_shape)} like motion_a, "
                         f"got {tuple(motion_b.batch_shape)}")
    P, F = motion_a.batch_shape
    check_shape("anchor", anchor, (P, 3))
    if F < 1:
        raise ShapeError(f"motion_a: expected at least one frame, got batch shape {tuple(motion_a.batch_shape)}")
    for name, value in (("motion_a.R", motion_a.R), ("motion_a.t", motion_a.t), ("motion_b.R", motion_b.R),
                        ("motion_b.t", motion_b.t), ("anchor", anchor)):
        check_finite(name, value)
    if not (voxel_size > 0 and math.isfinite(voxel_size)):
        raise ShapeError(f"voxel_size: expected a positive finite number, got {voxel_size!r}")
    device = anchor.device
    Ra, ta = motion_a.R.to(device, torch.float64), motion_a.t.to(device, torch.float64)
    Rb, tb = motion_b.R.to(device, torch.float64), motion_b.t.to(device, torch.float64)
    anchor = anchor.to(torch.float64)
    A = Ra - Rb  # (P, F, 3, 3)
    rhs = tb - ta  # (P, F, 3)
    M = (A.transpose(-1, -2) @ A).sum(1)  # (P, 3, 3)
    Ab = (A.transpose(-1, -2) @ rhs.unsqueeze(-1)).squeeze(-1).sum(1)  # (P, 3)
    evals, evecs = torch.linalg.eigh(M)  # ascending
    axis = evecs[..., 0]
    biggest = axis.abs().argmax(-1, keepdim=True)
    axis = axis * torch.sign(torch.gather(axis, -1, biggest))

    R_rel = Ra.transpose(-1, -2) @ Rb  # (P, F, 3, 3)
    rotation = rotation_angle(R_rel).amax(1)
    moved = (R_rel @ axis[:, None, :, None]).squeeze(-1)  # (P, F, 3)
    tilt = torch.atan2(torch.linalg.cross(moved, axis[:, None].expand_as(moved)).norm(dim=-1),
                       (moved * axis[:, None]).sum(-1))
    off_axis = tilt.amax(1)
    drift = ((Ra - Rb) @ anchor[:, None, :, None]).squeeze(-1) + ta - tb
    drift = drift.norm(dim=-1).amax(1)

    deg = math.pi / 180
    located = rotation >= config.min_rotation_deg * deg
    hinge = off_axis <= config.hinge_tolerance_deg * deg
    rigid = (rotation < config.rigid_rotation_deg * deg) & (drift <= config.rigid_translation_voxels * voxel_size)
    kind = torch.where(located, torch.where(hinge, HINGE, BALL), torch.where(rigid, RIGID, UNDETERMINED))

    # minimise |A c - rhs| over c = anchor + sum_i w_i v_i along the eigenvectors the type frees
    spread = evals[..., 0] >= config.ball_min_spread * evals[..., 2]
    free = torch.stack([(kind == BALL) & spread, located, located], -1)  # (P, 3) per ascending eigenvector
    grad = Ab - (M @ anchor.unsqueeze(-1)).squeeze(-1)
    proj = (evecs.transpose(-1, -2) @ grad.unsqueeze(-1)).squeeze(-1)
    tiny = torch.finfo(torch.float64).tiny
    w = torch.where(free, proj / evals.clamp_min(tiny), torch.zeros_like(proj))
    center = anchor + (evecs @ w.unsqueeze(-1)).squeeze(-1)
    gap = (A @ center[:, None, :, None]).squeeze(-1) - rhs  # (P, F, 3) = T_a c - T_b c
    residual = gap.square().sum(-1).mean(1).sqrt() * 1000
    return JointFit(center, axis, kind, residual, rotation / deg, off_axis / deg, drift)


def fit_kinematics(resolved: torch.Tensor, grid: VoxelGrid, motions: RigidMotion, ids, names=None,
                   config: KinematicsConfig = KinematicsConfig()) -> Kinematics:
    """Adjacency, joints and kinematic tree of S segments.

    resolved: (X, Y, Z) integer labels of ``grid`` at the reference frame (segment id >= 1,
    0 unassigned, -1 outside, -2 ambiguous: only ids count). motions: batch (S, F),
    frame_f_from_ref of the segments in the order of ``ids`` (S,). names: (S,) strings or
    None for "segment_<id>".

    The tree is a minimum spanning tree: adjacent pairs first, at cost residual_mm +
    contact_weight_mm / sqrt(contact); then, to join segments that touch nothing (or groups
    of segments touching only each other), the best joint fit between groups, at cost
    residual_mm + gap_mm, anchored at the midpoint of the two segments' nearest voxels.
    Rooted at ``config.root`` or the segment with the most voxels.
    """
    lab, S = _segment_index(resolved, grid, ids)
    ids = tuple(_id_list(ids))
    check_shape("motions.t", motions.t, (S, None, 3))
    check_finite("motions.R", motions.R)
    check_finite("motions.t", motions.t)
    if motions.batch_shape[1] < 1:
        raise ShapeError(f"motions: expected at least one frame, got batch shape {tuple(motions.batch_shape)}")
    if names is None:
        names = tuple(f"segment_{i}" for i in ids)
    names = tuple(str(n) for n in names)
    if len(names) != S:
        raise ShapeError(f"names: expected {S} names (one per segment id), got {len(names)}")
    if config.root is not None and config.root not in ids:
        raise ConfigError(f"kinematics.root: expected one of the segment ids {list(ids)}, got {config.root!r}")
    device = lab.device

    adjacency = segment_adjacency(resolved, grid, ids, config.connectivity)
    inside = lab >= 0
    where = inside.nonzero()  # (V, 3)
    owner = lab[inside]
    voxels = torch.bincount(owner, minlength=S)
    sums = torch.zeros(S, 3, dtype=torch.float64, device=device).index_add_(0, owner, where.double())
    centroids = grid.index_to_world(sums / voxels[:, None].clamp_min(1))
    centroids = torch.where(voxels[:, None] > 0, centroids, torch.full_like(centroids, float("nan")))
    empty = [ids[s] for s in (voxels == 0).nonzero().squeeze(1).tolist()]
    if empty:
        warnings.warn(f"fit_kinematics: segments {empty} have no voxels; they are attached by joint fit alone",
                      stacklevel=2)

    contact = adjacency.contact.cpu()
    pairs_touch = [tuple(p) for p in torch.triu(contact, 1).nonzero().tolist()]
    touch_forest = _Forest(S)
    for a, b in pairs_touch:
        touch_forest.join(a, b)
    group = [touch_forest.find(s) for s in range(S)]
    pairs_apart = [(a, b) for a in range(S) for b in range(a + 1, S) if group[a] != group[b]]
    pairs = pairs_touch + pairs_apart
    anchor = torch.zeros(len(pairs), 3, dtype=torch.float64, device=device)
    gap_mm = torch.zeros(len(pairs), dtype=torch.float64)
    if pairs_touch:
        a, b = torch.tensor(pairs_touch, device=device).unbind(1)
        anchor[: len(pairs_touch)] = adjacency.centre[a, b]
    if pairs_apart:
        # the voxel of a segment nearest any point outside it has a face neighbour outside it
        padded = torch.nn.functional.pad(lab, (1, 1, 1, 1, 1, 1), value=-1)
        core = padded[1:-1, 1:-1, 1:-1]
        surface = torch.zeros_like(inside)
        for d in range(3):
            for step in (-1, 1):
                surface |= padded.roll(step, d)[1:-1, 1:-1, 1:-1] != core
        surface &= inside
        shell, shell_owner = surface.nonzero(), lab[surface]
    for n, (a, b) in enumerate(pairs_apart):  # only between groups that touch nothing: a few pairs
        anchor[len(pairs_touch) + n], gap = _nearest_midpoint(grid, shell, shell_owner, a, b, config.chunk_bytes)
        gap_mm[len(pairs_touch) + n] = gap * 1000

    if pairs:
        pa, pb = torch.tensor(pairs, device=motions.device).unbind(1)
        fit = fit_joints(motions[pa], motions[pb], anchor, config, grid.voxel_size)
        residual = fit.residual_mm.cpu()
    else:
        fit, residual = None, torch.zeros(0, dtype=torch.float64)
    touching = torch.tensor([contact[a, b] for a, b in pairs], dtype=torch.float64)
    cost = torch.where(touching > 0, residual + config.contact_weight_mm / touching.clamp_min(1).sqrt(),
                       residual + gap_mm)
    order = sorted(range(len(pairs)), key=lambda e: (touching[e] == 0, float(cost[e])))
    tree = _Forest(S)
    chosen = {pairs[e]: e for e in order if tree.join(*pairs[e])}  # Kruskal

    root = ids.index(config.root) if config.root is not None else int(voxels.argmax())
    joints = []
    for parent, child in _orient(S, list(chosen), root):
        e = chosen[(min(parent, child), max(parent, child))]
        kind = int(fit.kind[e])
        axis = tuple(float(v) for v in fit.axis[e]) if kind == HINGE else None
        joints.append(Joint(
            parent=ids[parent], child=ids[child], type=JOINT_TYPES[kind],
            center=tuple(float(v) for v in fit.center[e]), axis=axis, residual_mm=float(fit.residual_mm[e]),
            contact_voxels=int(contact[parent, child]), rotation_deg=float(fit.rotation_deg[e]),
            off_axis_deg=float(fit.off_axis_deg[e]),
        ))
    return Kinematics(ids, names, ids[root], tuple(joints), adjacency.contact, voxels, centroids)


# helpers -------------------------------------------------------------------------------


def _segment_index(resolved: torch.Tensor, grid: VoxelGrid, ids) -> tuple[torch.Tensor, int]:
    """Labels (X, Y, Z) -> segment index 0..S-1, -1 for everything that is no segment."""
    check_shape("resolved", resolved, grid.shape)
    if resolved.is_floating_point() or resolved.dtype == torch.bool or resolved.is_complex():
        raise ShapeError(f"resolved: expected an integer label tensor, got dtype {resolved.dtype}")
    id_list = _id_list(ids)
    if len(set(id_list)) != len(id_list):
        raise ShapeError(f"ids: expected distinct segment ids, got {id_list!r}")
    labels = resolved.long()
    top = max(max(id_list), int(labels.max()) if labels.numel() else 0)
    lut = torch.full((top + 1,), -2, dtype=torch.long, device=labels.device)
    lut[torch.tensor(id_list, device=labels.device)] = torch.arange(len(id_list), device=labels.device)
    lab = torch.where(labels >= 1, lut[labels.clamp_min(0)], -1)
    if bool((lab == -2).any()):
        stray = torch.unique(labels[lab == -2]).tolist()
        raise ShapeError(f"resolved: expected only segment ids {id_list} (or labels <= 0), got labels {stray}")
    return lab, len(id_list)


def _id_list(ids) -> list[int]:
    raw = ids.tolist() if isinstance(ids, torch.Tensor) else list(ids)
    try:
        out = [operator.index(i) for i in raw]
    except TypeError:
        out = None
    if not out or any(isinstance(i, bool) for i in raw) or min(out) < 1:
        raise ShapeError(f"ids: expected one or more segment ids (ints >= 1), got {raw!r}")
    return out


def _half_offsets(connectivity: int) -> list[tuple[int, int, int]]:
    """One of each +-pair of neighbour offsets (lexicographically positive) within ``connectivity``."""
    limit = {6: 1, 18: 2, 26: 3}[connectivity]
    return [o for o in product((-1, 0, 1), repeat=3)
            if o > (0, 0, 0) and sum(abs(v) for v in o) <= limit]


def _nearest_midpoint(grid: VoxelGrid, where: torch.Tensor, owner: torch.Tensor, a: int, b: int,
                      chunk_bytes: int) -> tuple[torch.Tensor, float]:
    """Where segments a and b come nearest: (3,) and the gap (m) between their nearest voxels.

    ``where`` (V, 3) and ``owner`` (V,): the segments' surface voxels and their segment index.
    The point is the mean midpoint of every surface voxel pair within half a voxel of the
    nearest distance, so that a tie between many equally near pairs does not pick one side.
    """
    pa = grid.index_to_world(where[owner == a].double())
    pb = grid.index_to_world(where[owner == b].double())
    if pa.shape[0] == 0 or pb.shape[0] == 0:
        known = pb if pa.shape[0] == 0 else pa
        point = known.mean(0) if known.shape[0] else torch.zeros(3, dtype=torch.float64, device=where.device)
        return point, 0.0
    rows = max(1, chunk_bytes // (16 * pb.shape[0]))
    chunks = range(0, pa.shape[0], rows)  # chunks of a's voxels against all of b's
    nearest = min(float(torch.cdist(pa[i:i + rows], pb).min()) for i in chunks)
    band = nearest + grid.voxel_size / 2
    total = torch.zeros(3, dtype=torch.float64, device=where.device)
    count = 0
    for i in chunks:
        near = (torch.cdist(pa[i:i + rows], pb) <= band).nonzero()  # (n, 2)
        total += (pa[i + near[:, 0]] + pb[near[:, 1]]).sum(0) / 2
        count += near.shape[0]
    return total / count, nearest


class _Forest:
    """Union-find over S segments."""

    def __init__(self, S: int):
        self.parent = list(range(S))

    def find(self, x: int) -> int:
        while self.parent[x] != x:
            self.parent[x] = self.parent[self.parent[x]]
            x = self.parent[x]
        return x

    def join(self, a: int, b: int) -> bool:
        """Merge the trees of a and b; False if they were one already."""
        ra, rb = self.find(a), self.find(b)
        self.parent[ra] = rb
        return ra != rb


def _orient(S: int, edges, root: int) -> list[tuple[int, int]]:
    """(parent, child) of every tree edge, breadth first from ``root``, children by index."""
    neighbours: dict[int, list[int]] = {s: [] for s in range(S)}
    for a, b in edges:
        neighbours[a].append(b)
        neighbours[b].append(a)
    out, seen, queue = [], {root}, [root]
    while queue:
        s = queue.pop(0)
        for n in sorted(neighbours[s]):
            if n not in seen:
                seen.add(n)
                out.append((s, n))
                queue.append(n)
    return out
