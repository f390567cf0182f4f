"""The voxel-consistency tests: whether reference hull voxels moved by a segment's motion
land inside a frame's hull, tolerantly (``tolerance_table``, ``lands_inside``) or well inside
(``_lands_well_inside``, the tie-break's), the cached per-(segment, frame) rows of them, and the masks'
reductions of those rows over each segment's accepted frames, extended fold by fold (``_consistent_in_accepted``,
``_strict_in_accepted``)."""

from __future__ import annotations

from typing import NamedTuple

import torch

from ..grid import VoxelGrid, nearest_index, window_or
from ..motion import RigidMotion
from ..scoring import OccupancyTarget


def tolerance_table(hull: torch.Tensor, tolerance: int) -> torch.Tensor:
    """(X + 1, Y + 1, Z + 1) bool: ``table[floor(q) + 1]`` says whether an occupied voxel centre
    of ``hull`` (X, Y, Z) lies within L-infinity distance < ``tolerance`` voxels of the point q.

    With ``tolerance`` 1 this is "the trilinear sample of the hull is > 0": one of the 8
    voxel centres around q is occupied. ``tolerance`` 0 is exact nearest-voxel lookup
    (then ``table[round(q)]``, no padding). Not ``grid.dilate``: the window is 2t voxels wide,
    half a voxel off the voxel centres, the table of a floor lookup.
    """
    if tolerance <= 0:
        return hull
    t = int(tolerance)
    X, Y, Z = hull.shape
    # table[i] = OR of hull[i - t .. i + t - 1] per axis: the window of the hull grown by one voxel at the top
    grown = torch.zeros(X + 1, Y + 1, Z + 1, dtype=torch.bool, device=hull.device)
    grown[:X, :Y, :Z] = hull
    return window_or(grown, t, t - 1)


def lands_inside(points: torch.Tensor, motions: RigidMotion, table: torch.Tensor, grid: VoxelGrid,
                 tolerance: int = 0, chunk_bytes: int = 256 * 2**20) -> torch.Tensor:
    """(K, V) bool: whether points (V, 3) moved by motions (K,) land in the hull.

    ``table`` is ``tolerance_table(hull, tolerance)`` of a hull on ``grid``: with tolerance
    0 the nearest voxel must be occupied, else an occupied voxel centre must lie within
    L-infinity distance < tolerance voxels. Beyond the grid is outside.
    """
    shift = 1 if tolerance > 0 else 0
    rounding = torch.floor if tolerance > 0 else nearest_index
    return _gather_moved(table, grid, points, motions, False, rounding, shift, chunk_bytes)


def _gather_moved(table, grid, points, motions, fill, rounding, shift, chunk_bytes) -> torch.Tensor:
    """table[rounding(index of R p + t) + shift] for all K motions and V points, ``fill`` outside."""
    K, V = motions.batch_shape[0], points.shape[0]
    out = torch.full((K, V), fill, dtype=table.dtype, device=points.device)
    if K == 0 or V == 0:
        return out
    size = torch.tensor(table.shape, device=points.device)
    strides = torch.tensor([table.shape[1] * table.shape[2], table.shape[2], 1], device=points.device)
    flat = table.reshape(-1)
    q = grid.world_to_index(points)  # (V, 3) continuous index
    o = grid.origin_tensor(points.device, points.dtype)
    step = max(1, chunk_bytes // (V * 3 * 4 * 3))
    for k0 in range(0, K, step):
        R = motions.R[k0 : k0 + step].to(points.dtype)
        t = motions.t[k0 : k0 + step].to(points.dtype)
        # in index units: q' = R q + (R o + t - o) / voxel_size
        offset = ((R @ o) + t - o) / grid.voxel_size  # (k, 3)
        idx = (rounding(q @ R.transpose(-1, -2) + offset[:, None, :]) + shift).long()  # (k, V, 3)
        ok = ((idx >= 0) & (idx < size)).all(-1)
        lin = (idx.clamp_min(0) * strides).sum(-1).clamp_max(flat.numel() - 1)
        out[k0 : k0 + step] = torch.where(ok, flat[lin], out[k0 : k0 + step])
    return out


def _consistent_rows(state, config, strict: bool = False) -> torch.Tensor:
    """(S, T, V) bool: voxel consistency of each segment in each folded frame but the reference.

    strict: the tie-break test (``_lands_well_inside``) instead of the tolerant one.
    """
    frames = state.folded[1:]
    S, V = len(state.segments), state.hull_points.shape[0]
    _fill_rows(state, config, strict)
    out = torch.ones(S, len(frames), V, dtype=torch.bool, device=state.ref_hull.device)
    for s, seg in enumerate(state.segments):
        for t, frame in enumerate(frames):
            out[s, t] = state.consistency[(seg.id, frame, strict)]
    return out


def _fill_rows(state, config, strict: bool) -> None:
    """Compute the consistency rows of ``state.consistency`` still missing (new frames, new or changed motions),
    the segments of each frame in one batch."""
    for frame in state.folded[1:]:
        rows = [s for s, seg in enumerate(state.segments) if (seg.id, frame, strict) not in state.consistency]
        if not rows:
            continue
        motions = RigidMotion.stack([state.segments[s].motions[frame] for s in rows])
        if strict:
            inside = _lands_well_inside(state, motions, frame, config)
        else:
            inside = lands_inside(state.hull_points, motions, state.targets[frame], state.grid,
                                  state.tolerance, config.chunk_bytes)
        for s, row in zip(rows, inside):
            state.consistency[(state.segments[s].id, frame, strict)] = row


def _consistent_in_accepted(state, config, core: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(S, V) bool: the voxels consistent in every folded frame that each segment accepted, and (S, T) bool: the
    accepted frames, those where the segment keeps at least ``min_core_consistency`` of its ``core`` (S, V) (all,
    for a segment without a core). Extended fold by fold (``_and_over_accepted``); S >= 1."""
    _fill_rows(state, config, strict=False)
    keep, accepted = [], []
    for s, seg in enumerate(state.segments):  # a loop over segments (S ~ 10); voxels stay batched
        rows = [state.consistency[(seg.id, f, False)] for f in state.folded[1:]]
        c, count = core[s], int(core[s].sum())

        def keeps_core(t, row, c=c, count=count):  # the share of the core kept, as a float32 ratio
            return count == 0 or not bool((row & c).sum() / count < config.min_core_consistency)

        kept, ok = _and_over_accepted(state, (seg.id, False), rows, seg.core, keeps_core)
        keep.append(kept)
        accepted.append(torch.tensor(ok, dtype=torch.bool, device=kept.device))
    return torch.stack(keep), torch.stack(accepted)


def _strict_in_accepted(state, config, accepted: torch.Tensor) -> torch.Tensor:
    """(S, V) bool: the voxels that pass the strict test in every frame each segment accepted (``accepted`` (S, T),
    from ``_consistent_in_accepted``), extended fold by fold as that is; S >= 1."""
    _fill_rows(state, config, strict=True)
    keep = []
    for s, seg in enumerate(state.segments):
        rows = [state.consistency[(seg.id, f, True)] for f in state.folded[1:]]
        ok = tuple(accepted[s].tolist())
        keep.append(_and_over_accepted(state, (seg.id, True), rows, seg.core, lambda t, row, ok=ok: ok[t], ok)[0])
    return torch.stack(keep)


class _Reduction(NamedTuple):
    """A segment's rows ANDed over its accepted frames, kept between folds (``state.reduced``)."""

    rows: tuple
    core: torch.Tensor | None
    accepted: tuple
    kept: torch.Tensor


def _and_over_accepted(state, key, rows: list, core, accept, given: tuple | None = None) -> tuple[torch.Tensor, tuple]:
    """The AND (V,) of ``rows`` over the frames t that ``accept(t, row)`` takes, and which those are.

    The reduction kept under ``key`` is only extended by the new rows while each of its rows is still the same
    object, the segment's core the same object and the accepted frames ``given`` (if any) begin with its own;
    otherwise it is made again from every row."""
    old = state.reduced.get(key)
    n = 0
    if (old is not None and old.core is core and len(old.rows) <= len(rows)
            and all(a is b for a, b in zip(old.rows, rows))
            and (given is None or given[:len(old.rows)] == old.accepted)):
        n = len(old.rows)
    kept = old.kept.clone() if n else torch.ones(state.hull_points.shape[0], dtype=torch.bool,
                                                  device=state.ref_hull.device)
    ok = list(old.accepted) if n else []
    for t in range(n, len(rows)):
        ok.append(bool(accept(t, rows[t])))
        if ok[-1]:
            kept &= rows[t]
    state.reduced[key] = _Reduction(tuple(rows), core, tuple(ok), kept)
    return kept, tuple(ok)


def _lands_well_inside(state, motions: RigidMotion, frame: int, config) -> torch.Tensor:
    """(K, V) bool: the reference hull voxels that motions (K,) move well inside the frame's hull.

    With the hull fractions of the reference and the frame: the frame's trilinear fraction
    at the moved centre is at least ``strict_share`` times the voxel's own reference
    fraction (an interior voxel must land 70 % inside at the default, a voxel the surface
    cuts less). Without them: the nearest voxel of the frame's hull is occupied.
    """
    if frame not in state.occupancy or state.reference_frame not in state.occupancy:
        return lands_inside(state.hull_points, motions, state.hulls[frame], state.grid, 0, config.chunk_bytes)
    idx = state.hull_index
    own = state.occupancy[state.reference_frame][idx[:, 0], idx[:, 1], idx[:, 2]].to(state.hull_points.dtype)
    points = state.hull_points
    target = OccupancyTarget.cached(state.occupancy[frame], state.grid.origin, state.grid.voxel_size, points.dtype)
    K, V = motions.batch_shape[0], points.shape[0]
    out = torch.zeros(K, V, dtype=torch.bool, device=own.device)
    step = max(1, config.chunk_bytes // max(1, V * 16 * points.element_size()))  # moved points and samples
    for k0 in range(0, K, step):  # all motions at once unless the budget says otherwise
        moved = motions[k0:k0 + step].to(points.device, points.dtype).apply(points)  # (k, V, 3)
        out[k0:k0 + step] = target.sample(moved.reshape(-1, 3)).reshape(-1, V) >= config.strict_share * own
    return out
