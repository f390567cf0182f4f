"""The capture's tolerance of the voxel-consistency test, from the hull noise that the motions fitted to
the points see (``choose_tolerance``)."""

from __future__ import annotations

import warnings

import torch

from ..errors import TorchsegWarning
from ..grid import max_filter
from ..motion import RigidMotion
from .consistency import lands_inside, tolerance_table
from .masks import _cores
from .state import _present

#: shifts (voxels, per axis) tried on each point fit: a fit off by less than a voxel (clicks a pixel off on a small
#: segment) moves all of its voxels one way, which a shift undoes; hull noise moves the surface every way
NUDGES = torch.tensor([(x, y, z) for x in (-0.5, 0.0, 0.5) for y in (-0.5, 0.0, 0.5) for z in (-0.5, 0.0, 0.5)])
#: own voxels this near another segment's mask are no witnesses of the hull noise
AWAY_VOXELS = 2
#: a segment with fewer witness voxels than this in a frame says too little about that frame's hull noise
MIN_WITNESSES = 20


def choose_tolerance(state, frame: int, hull: torch.Tensor, config) -> None:
    """Measure the hull noise of the newly folded ``frame`` and set the capture's tolerance from every folded
    frame's: the least, from the capture's least tolerance (``SegmentationConfig.least_tolerance``) up to
    ``noise_tolerance_voxels`` past it, at which the median frame's
    median witness segment has at most ``noise_share`` of its witness voxels outside the hull.

    The witnesses are the voxels of the segments with 3 or more points present in the frame, moved by the
    motions fitted to those points (which the hulls did not shape): their cores, and their own voxels so
    far that are more than ``AWAY_VOXELS`` from every other segment's mask (a voxel near a joint that a
    neighbour's motion would explain fails for that reason, which is not noise). Each fit counts at its
    best shift of half a voxel or none along each axis (``NUDGES``): a fit a little off, from clicks a
    pixel off on a small segment, moves all its voxels one way, which a shift undoes; hull noise moves the
    surface every way. Under their true motions a clean hull keeps nearly all of them (0.05-0.3 % of the
    voxels outside a frame at tolerance 1, measured on the presets and procedural scenes); masks a pixel or
    two off cut every segment's surface (1-10 %), and a test as tight as the clean case's then cuts it
    away, frame after frame, into volume no segment claims. The medians, over segments and over frames,
    keep one segment's wrong fit (a stray click, a point near a joint) from loosening the test: noise moves
    every segment's surface, a wrong fit only its own.

    When the tolerance changes, every folded frame's table changes with it (the consistency rows follow).
    """
    state.noise[frame], tables = _noise_shares(state, frame, hull, config)
    least = config.least_tolerance(state.grid.voxel_size)
    tolerance = least
    measured = [shares for shares in state.noise.values() if shares is not None]
    if measured and config.noise_share > 0:
        typical = torch.stack(measured).median(0).values  # (levels,) the median frame's share at each tolerance
        above = (typical > config.noise_share).tolist()
        while tolerance < least + config.noise_tolerance_voxels and above[tolerance - least]:
            tolerance += 1
    if tolerance != state.tolerance:
        state.tolerance = tolerance
        for f in state.folded[1:]:
            if f != frame:
                state.targets[f] = tolerance_table(state.hulls[f], tolerance)
        for key in [k for k in state.consistency if not k[2]]:  # the tolerant rows; the strict test has none
            del state.consistency[key]
    state.targets[frame] = tables[tolerance] if tolerance in tables else tolerance_table(hull, tolerance)


def warn_if_raised(state, config) -> None:
    """Say so (a ``TorchsegWarning``, which the run writes to its summary) when the hull noise raised the tolerance."""
    least = config.least_tolerance(state.grid.voxel_size)
    if state.tolerance <= least:
        return
    measured = [shares for shares in state.noise.values() if shares is not None]
    share = float(torch.stack(measured).median(0).values[0])
    warnings.warn(f"segmentation: the hulls are noisier than the voxels (in the median frame {100 * share:.1f}% of "
                  f"the voxels of segments with 3+ points land outside under their point fits, at tolerance "
                  f"{least}): the consistency test took a tolerance of {state.tolerance} voxels "
                  f"(masks off by a pixel or more, or a calibration error)", TorchsegWarning, stacklevel=3)


def _noise_shares(state, frame: int, hull: torch.Tensor, config) -> tuple[torch.Tensor | None, dict]:
    """(levels,) the median witness segment's share of witness voxels outside the hull at each tolerance from
    the least to ``noise_tolerance_voxels`` - 1 more (past the first at most ``noise_share``, that one's:
    a bound), None without a segment of enough witnesses (or with nothing to choose); and the tables it made,
    by tolerance."""
    lo = config.least_tolerance(state.grid.voxel_size)
    hi = lo + config.noise_tolerance_voxels
    if lo <= 0 or hi <= lo or config.noise_share <= 0:
        return None, {}
    rows = [s for s, seg in enumerate(state.segments)
            if len(seg.points) >= 3 and frame in seg.motions and _present(state, seg, frame) >= 3]
    if not rows:
        return None, {}
    witnesses = _cores(state, config)[rows] | _own_interior(state, rows)  # (K, V)
    count = witnesses.sum(1)
    enough = count >= MIN_WITNESSES
    if not bool(enough.any()):
        return None, {}
    rows = [s for s, ok in zip(rows, enough.tolist()) if ok]
    witnesses, count = witnesses[enough], count[enough]
    fits = [_nudged(RigidMotion.stack([state.segments[s].motions[frame]]), state.grid.voxel_size) for s in rows]
    shares, tables = [], {}
    for tolerance in range(lo, hi):
        if shares and float(shares[-1]) <= config.noise_share:
            # a larger tolerance keeps at least as many inside: the share stays at most noise_share, all that the
            # choice asks of it (the table is not made)
            shares.append(shares[-1])
            continue
        tables[tolerance] = tolerance_table(hull, tolerance)
        # each segment's nudged fits move only its own witnesses (a loop over segments, S ~ 10)
        table = tables[tolerance]
        outside = torch.stack([
            (~lands_inside(state.hull_points[w], fit, table, state.grid, tolerance, config.chunk_bytes)).sum(1)
            for w, fit in zip(witnesses, fits)])  # (K, len(NUDGES))
        share = outside.min(1).values / count  # the best nudge of each segment's fit
        shares.append(share.median())
    return torch.stack(shares), tables


def _nudged(motions: RigidMotion, voxel_size: float) -> RigidMotion:
    """(K * len(NUDGES),) each motion followed by each shift of ``NUDGES`` (in voxels), motion by motion."""
    shifts = (NUDGES * voxel_size).to(motions.t.device, motions.t.dtype)  # (N, 3)
    R = motions.R.repeat_interleave(len(NUDGES), 0)
    t = (motions.t[:, None, :] + shifts[None]).reshape(-1, 3)
    return RigidMotion(R, t)


def _own_interior(state, rows: list[int]) -> torch.Tensor:
    """(K, V) bool: the voxels only segment ``rows[k]`` claims, more than ``AWAY_VOXELS`` from any other's.

    One pass over the grid for all segments: around each voxel, the largest and the smallest sole owner
    (a voxel several segments claim counts as both above and below every owner, an unclaimed one as neither);
    a voxel is away from the others when both are its own owner.
    """
    masks = state.masks
    S, V = masks.shape
    if S != len(state.segments):
        return torch.zeros(len(rows), V, dtype=torch.bool, device=masks.device)
    claims = masks.sum(0)
    owner = masks.to(torch.int8).argmax(0).float()  # (V,) the sole owner where claims == 1
    hi = torch.where(claims == 1, owner, torch.where(claims == 0, -1.0, float(S)))  # contested: above all
    lo = torch.where(claims == 1, -owner, torch.where(claims == 0, -float(S), 1.0))  # contested: below all
    lo_index = state.hull_index.min(0).values
    local = (state.hull_index - lo_index).unbind(1)
    box = torch.full((2, 1, *(state.hull_index.max(0).values - lo_index + 1).tolist()), -float(S) - 1,
                     device=masks.device)  # outside the hull: neither
    box[0, 0][local], box[1, 0][local] = hi, lo
    top = max_filter(box, AWAY_VOXELS)[:, 0][(slice(None), *local)]  # (2, V)
    alone = (claims == 1) & (top[0] == owner) & (-top[1] == owner)
    ids = torch.tensor(rows, device=masks.device, dtype=owner.dtype)
    return alone[None] & (owner[None] == ids[:, None])
