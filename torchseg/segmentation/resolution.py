"""The final resolution: every reference hull voxel given to the segment under which the
segments, moved by their motions, best rebuild every folded frame's hull (``_resolve``; the
coverage term ``CoverageFit`` and its trilinear splat, the smoothness and proximity terms), and the random walk
that settles the voxels it leaves flat (``_settle_flat``, ``_random_walker``)."""

from __future__ import annotations

import math

import torch

from ..grid import VoxelGrid, dilate
from ..motion import RigidMotion
from .consistency import _consistent_rows
from .masks import _cores


def _resolve(state, config) -> tuple[torch.Tensor, torch.Tensor]:
    """(V,) the segment index of every reference hull voxel, and (V,) the confidence of it.

    Rigid motions preserve volume: under the right assignment the segments, moved by their
    motions, rebuild every folded frame's hull once over. Each voxel gets a soft assignment
    q (S, V) over the segments allowed to take it (``_allowed``), minimising the convex

        E(q) = 1/(2T) sum_k |D_k(q) - H_k|^2  +  smoothness/2 sum_(u~v) |q_u - q_v|^2
               +  proximity sum_(s,v) q_sv max(0, g_sv - min_s' g_s'v - margin)

    where D_k is the trilinear splat of every voxel, weighted by q, moved by its segments'
    motions to frame k, H_k the frame-k hull, and u~v face neighbours in the hull. Where the
    consistency tolerance is above one voxel (a physical margin, ``tolerance_m``, on a fine grid; masks
    that are noisy, ``choose_tolerance``), the cells of H_k within tolerance - 1 voxels of its surface
    are left out of the sum (``_noise_band``): the test lets a moved voxel land that far past the
    grid's own margin, so the hull's surface is no more certain than that, and fitting it would
    hand surface voxels to whichever segment moves them inward. A voxel
    given to the wrong segment lands where another segment already is and leaves a hole
    where it belongs, in every frame where the motions differ; near a joint, where both
    motions put it in the same place, the data term is flat and the smoothness term
    extends the decided regions. The proximity term (g: the distance in voxels from a voxel to
    each segment's core, ``_core_distances``) settles what neither decides: where a joint turns
    about a segment's own axis or a symmetric part, the motions put a voxel in the same place
    under either segment in every frame, and it goes to the nearer segment (off by default: the
    flat settle below does this better). Minimised by
    exponentiated gradient from the uniform assignment; confidence is the margin of the top
    q over the runner-up. Where that margin is below ``resolution_flat_margin`` the data did not
    decide, and the voxel is settled by a random walk from the decided voxels (``_settle_flat``);
    the confidence returned is still the margin.
    """
    S, V = len(state.segments), state.hull_points.shape[0]
    dev = state.ref_hull.device
    if S <= 1:
        return torch.zeros(V, dtype=torch.long, device=dev), torch.full((V,), float(S), device=dev)
    allowed = _allowed(state, config)
    frames = _resolution_frames(state, config.resolution_max_frames)
    pairs = allowed.nonzero()  # (P, 2): segment, voxel
    seg_of, vox_of = pairs[:, 0], pairs[:, 1]
    log_q = -torch.log(allowed.sum(0).to(state.hull_points.dtype))[vox_of]
    coverage = None
    if frames:
        mass = None
        if config.resolution_fractions and all(f in state.occupancy for f in [state.reference_frame, *frames]):
            # each voxel's share inside the hull is the mass it carries and the mass each frame holds
            hulls = torch.stack([state.occupancy[f] for f in frames])
            idx = state.hull_index
            mass = state.occupancy[state.reference_frame][idx[:, 0], idx[:, 1], idx[:, 2]].to(state.hull_points.dtype)
        else:
            hulls = torch.stack([state.hulls[f] for f in frames])
        motions = RigidMotion.stack([RigidMotion.stack([seg.motions[f] for f in frames]) for seg in state.segments])
        single = (allowed.sum(0) == 1)[vox_of]  # pairs whose weight stays 1
        coverage = CoverageFit(state.hull_points, motions, hulls, state.grid, seg_of, vox_of, config.chunk_bytes,
                               fixed=single, mass=mass, ignore=_noise_band(state, frames))
    neighbours = _face_neighbours(state)
    proximity = None
    if config.resolution_proximity:
        proximity = _proximity(state, config, seg_of, vox_of)
    for _ in range(config.resolution_iterations):
        q = log_q.exp()
        grad = coverage.gradient(q) if coverage is not None else torch.zeros_like(q)
        if proximity is not None:
            grad = grad + proximity
        if config.resolution_smoothness:
            dense = torch.zeros(S, V, dtype=q.dtype, device=dev).index_put_((seg_of, vox_of), q)
            grad += config.resolution_smoothness * _laplacian(dense, neighbours)[seg_of, vox_of]
        log_q = log_q - config.resolution_step * grad
        log_q = log_q - _log_sum_per_voxel(log_q, vox_of, V)
    q = torch.zeros(S, V, dtype=log_q.dtype, device=dev).index_put_((seg_of, vox_of), log_q.exp())
    top = torch.topk(q, k=2, dim=0)
    resolved, confidence = top.indices[0], (top.values[0] - top.values[1]).clamp(0, 1)
    if config.resolution_flat_margin > 0:
        resolved = _settle_flat(state, config, q, resolved, confidence, allowed)
    return resolved, confidence


def _settle_flat(state, config, q: torch.Tensor, resolved: torch.Tensor, confidence: torch.Tensor,
                 allowed: torch.Tensor | None = None) -> torch.Tensor:
    """(V,) ``resolved`` where the voxels the coverage leaves flat are settled by a random walk from the decided ones.

    Where a joint turns about a symmetric part (a cylinder about its own axis, a robot's stacked yaw joints), every
    segment allowed there moves the voxels onto the same volume in every frame: the assignment stays near uniform and
    its argmax is noise. The voxels whose top weight leads the runner-up by less than ``resolution_flat_margin`` are
    the unknowns of a random walker (``_random_walker``) on the hull's face-neighbour graph: the voxels the
    resolution gave a segment decisively, and every segment's core (the voxels at its points), are its seeds; each
    flat voxel goes to the segment a walk from it most likely reaches first, among those within the margin of its
    top weight. A walk crosses a narrow neck rarely, so the boundary it draws through a flat region lies at the
    region's narrowest cross-section, where a joint is, rather than halfway between the seeds. A core voxel only seeds
    a segment ``allowed`` (S, V) to take it (default: all)."""
    flat = confidence < config.resolution_flat_margin
    if not bool(flat.any()):
        return resolved
    core = _cores(state, config)
    if allowed is not None:
        core = core & allowed
    pinned = core.sum(0) == 1  # a voxel at one segment's points is that segment's
    seed_label = torch.where(pinned, core.to(torch.int8).argmax(0), resolved)
    unknown = flat & ~pinned
    if not bool(unknown.any()):
        return seed_label
    reach = _random_walker(_face_neighbours(state), unknown, seed_label, q)  # (S, W)
    sub = q[:, unknown]
    near_top = sub >= sub.max(0).values - config.resolution_flat_margin
    out = seed_label.clone()
    out[unknown] = torch.where(near_top, reach, -math.inf).argmax(0)
    return out


def _random_walker(neighbours: torch.Tensor, unknown: torch.Tensor, seed_label: torch.Tensor, prior: torch.Tensor,
                   pull: float = 1e-3, iterations: int = 1000, tolerance: float = 1e-5) -> torch.Tensor:
    """(S, W): for each of the W ``unknown`` voxels (V,) bool, the probability that a random walk on the graph
    ``neighbours`` (V, k; -1 for none) reaches a seed of each segment first, every other voxel a seed of
    ``seed_label`` (V,) in 0..S-1 (Grady, *Random walks for image segmentation*, 2006).

    The probabilities are harmonic on the unknowns: L_uu x = -L_us x_s, per segment, with L the graph Laplacian. A
    small pull (``pull``) towards ``prior`` (S, V) keeps the system definite where an unknown region touches no seed,
    which then keeps the prior. Solved by conjugate gradients, every segment's column at once, each step one sparse
    product over the unknowns' edges."""
    S, V = prior.shape
    dev, dtype = prior.device, prior.dtype
    where = unknown.nonzero()[:, 0]
    local = torch.full((V,), -1, dtype=torch.long, device=dev)
    local[where] = torch.arange(where.shape[0], device=dev)
    nbr = neighbours[where]  # (W, k)
    has = nbr >= 0
    nbr_local = torch.where(has, local[nbr.clamp_min(0)], -1)  # the unknown neighbours' local index
    seed_edge = has & (nbr_local < 0)
    onehot = torch.nn.functional.one_hot(seed_label[nbr.clamp_min(0)], S).to(dtype)  # (W, k, S)
    rhs = (onehot * seed_edge[..., None]).sum(1).T + pull * prior[:, where]  # (S, W)
    diag = has.sum(1).to(dtype) + pull
    inner = (nbr_local >= 0).to(dtype)
    gather = nbr_local.clamp_min(0)

    def apply(x):  # (S, W): (D + pull) x - sum of the unknown neighbours' x
        return diag * x - (x[:, gather] * inner).sum(-1)

    x = prior[:, where].clone()
    r = rhs - apply(x)
    p = r.clone()
    rr = (r * r).sum(1, keepdim=True)
    stop = tolerance ** 2 * (rhs * rhs).sum(1, keepdim=True)
    for step in range(iterations):  # conjugate gradients; the loop is over steps, voxels and segments stay batched
        if step % 16 == 0 and bool((rr <= stop).all()):  # tested every 16 steps: one host sync, not one a step
            break
        Ap = apply(p)
        alpha = rr / (p * Ap).sum(1, keepdim=True).clamp_min(torch.finfo(dtype).tiny)
        x = x + alpha * p
        r = r - alpha * Ap
        rr_next = (r * r).sum(1, keepdim=True)
        p = r + rr_next / rr.clamp_min(torch.finfo(dtype).tiny) * p
        rr = rr_next
    return x


def _proximity(state, config, seg_of: torch.Tensor, vox_of: torch.Tensor) -> torch.Tensor:
    """(P,) the proximity term's gradient of each (segment, voxel) pair: ``resolution_proximity`` times
    how much farther (voxels) that segment's core is than the nearest allowed core, less the dead zone
    ``resolution_proximity_margin`` (near a joint both cores are about as far: the motions decide there)."""
    V = state.hull_points.shape[0]
    g = _core_distances(state, config)[seg_of, vox_of]  # (P,)
    nearest = torch.full((V,), math.inf, dtype=g.dtype, device=g.device).scatter_reduce(0, vox_of, g, "amin")
    return config.resolution_proximity * (g - nearest[vox_of] - config.resolution_proximity_margin).clamp_min(0)


def _core_distances(state, config, chunk: int = 4096) -> torch.Tensor:
    """(S, V): Euclidean distance (voxels) from every reference hull voxel to each segment's core."""
    core = _cores(state, config)
    pts = state.hull_points
    out = torch.full(core.shape, math.inf, dtype=pts.dtype, device=pts.device)
    for s in range(core.shape[0]):  # a loop over segments (S ~ 10); voxels stay batched
        c = pts[core[s]]
        if c.shape[0]:
            out[s] = torch.cat([torch.cdist(p, c).min(1).values for p in pts.split(chunk)])
    return out.clamp_max(1e3 * state.grid.voxel_size) / state.grid.voxel_size


def _noise_band(state, frames: list[int]) -> torch.Tensor | None:
    """(T, X, Y, Z) bool: the cells of each frame's hull within ``tolerance - 1`` voxels of its surface (inside
    or out), which the coverage term leaves out; None where the tolerance is one voxel (the grid's margin).

    The consistency test lets a moved voxel land up to ``tolerance`` voxels outside a frame's hull: the
    grid's margin of one voxel, and past it the physical one (``tolerance_m``: the hulls' departures from
    rigidity, the motions' error) and the noise the capture's masks showed (``choose_tolerance``). So much
    of each hull's surface is uncertain, on either side of it (a mask off by a pixel or two carves some
    views in and leaves others out). Measured at 1 cm, where the physical margin makes it 2 voxels on clean
    masks: the held-out family's mean IoU 0.725 without this band, 0.742 with it."""
    r = state.tolerance - 1
    if r < 1 or not frames:
        return None
    hulls = torch.stack([state.hulls[f] for f in frames])
    return dilate(hulls, r) & dilate(~hulls, r)


def _allowed(state, config) -> torch.Tensor:
    """(S, V) bool: the segments a voxel may be resolved to: those whose mask claims it, or,
    for a voxel no mask claims, the segments it lands in the hull with in most folded frames."""
    allowed = state.masks.clone()
    free = state.claims == 0
    if bool(free.any()):
        if len(state.folded) > 1:
            rows = _consistent_rows(state, config)[:, :, free].float().mean(1)  # (S, V free)
            allowed[:, free] = rows >= rows.max(0).values - 1e-6
        else:
            allowed[:, free] = True
    return allowed


def _resolution_frames(state, max_frames: int = 0) -> list[int]:
    """The folded frames the resolution fits: those where no segment's motion was rejected (all if none),
    in fold order; past ``max_frames`` (> 0), that many spread evenly over them in time, the first and last kept.

    The coverage term's cost is linear in these frames (every pair splatted in each, every step), and what
    it decides saturates long before a long capture's hundreds of frames: a capped, evenly spread set keeps
    the resolution's cost the same at 300 frames as at 24."""
    frames = state.folded[1:]
    good = [f for f in frames if not any(f in seg.skipped for seg in state.segments)]
    frames = good or frames
    if 0 < max_frames < len(frames):
        in_time = sorted(frames)
        pick = torch.linspace(0, len(frames) - 1, max_frames, dtype=torch.float64).round().long().unique()
        chosen = {in_time[i] for i in pick.tolist()}
        frames = [f for f in frames if f in chosen]
    return frames


class CoverageFit:
    """The coverage term of the resolution: ``1/(2T) sum_k |D_k - H_k|^2`` and its gradient in q.

    points (V, 3) reference voxel centres; motions (S, T) frame_k_from_ref; hulls (T, X, Y,
    Z) bool on ``grid``; the P assignment pairs give voxel[p] to segment[p]. D_k is the
    trilinear splat (the adjoint of trilinear sampling, voxel centres on the integer
    indices) of every pair's moved point weighted by q (P,); mass splatted beyond the grid
    counts as over-covering, with a residual of 1. Each frame is fitted over only the cells its
    pairs reach; the splat corners are computed once and kept for as many frames as fit
    ``chunk_bytes``, and recomputed at each call for the rest (a frame at a time, so the memory
    stays that of the kept frames and one more).

    fixed (P,) bool, optional: pairs whose weight stays 1 (a voxel only one segment may
    take). Their splat is taken off the targets once, so each call splats and gathers only
    the other pairs; their gradient entries are 0. ignore (T, X, Y, Z) bool, optional: cells
    left out of the sum (neither covering them nor leaving them empty costs anything).
    """

    PAIR_BYTES = 512  # corner indices, weights and their intermediates per pair

    def __init__(self, points: torch.Tensor, motions: RigidMotion, hulls: torch.Tensor, grid: VoxelGrid,
                 segment: torch.Tensor, voxel: torch.Tensor, chunk_bytes: int = 256 * 2**20,
                 fixed: torch.Tensor | None = None, mass: torch.Tensor | None = None,
                 ignore: torch.Tensor | None = None):
        self.points, self.motions, self.grid = points, motions, grid
        self.mass = mass
        self.free = None if fixed is None else (~fixed).nonzero()[:, 0]
        self.cells = hulls[0].numel()
        T = hulls.shape[0]
        # the hull of each frame, with one cell more for everything beyond the grid (always counted)
        targets = torch.cat([hulls.reshape(T, -1), hulls.new_zeros(T, 1)], 1).to(points.dtype)
        counted = None if ignore is None else torch.cat([~ignore.reshape(T, -1), ignore.new_ones(T, 1)], 1)
        self.frames = T
        step = max(1, chunk_bytes // self.PAIR_BYTES)
        if fixed is not None:  # the fixed pairs' coverage, taken off the targets once
            self.segment, self.voxel = segment[fixed], voxel[fixed]
            for t in range(T):
                for c in _slices(self.segment.shape[0], step):
                    lin, w = self._corners(t, c)
                    targets[t].index_add_(0, lin.reshape(-1), -w.reshape(-1))
            segment, voxel = segment[self.free], voxel[self.free]
        self.segment, self.voxel = segment, voxel
        self.chunks = _slices(segment.shape[0], step)  # pairs are batched in contiguous chunks
        # each frame over only the cells its pairs reach; the corners kept for as many frames as fit the budget
        per_frame = max(1, segment.shape[0] * 8 * (8 + points.element_size()))
        kept = min(T, chunk_bytes // per_frame)
        self._frame = [self._compact(t, targets[t], None if counted is None else counted[t], keep=t < kept)
                       for t in range(T)]

    def _corners(self, t: int, chunk: slice) -> tuple[torch.Tensor, torch.Tensor]:
        R = self.motions.R[:, t].to(self.points.dtype)
        off = self.motions.t[:, t].to(self.points.dtype)
        lin, w = _splat_corners(self.points, R, off, self.grid, self.segment[chunk], self.voxel[chunk], self.cells)
        return lin, (w if self.mass is None else w * self.mass[self.voxel[chunk]][:, None])

    def _compact(self, t: int, target: torch.Tensor, counted: torch.Tensor | None, keep: bool):
        """Frame t over only the cells the pairs reach: (target (U,), beyond (U,) bool, counted (U,) float
        (0 where left out) or None, cells (U,) sorted flat indices, and [(local index (p, 8), w (p, 8))] per
        chunk where kept, else None)."""
        corners = [self._corners(t, c) for c in self.chunks]
        cells, inverse = torch.unique(torch.cat([lin.reshape(-1) for lin, _ in corners]), return_inverse=True)
        local = None
        if keep:
            sizes = [lin.numel() for lin, _ in corners]
            local = [(i.reshape(-1, 8), w) for i, (_, w) in zip(inverse.split(sizes), corners)]
        counted = None if counted is None else counted[cells].to(target.dtype)
        return target[cells], cells == self.cells, counted, cells, local

    def gradient(self, q: torch.Tensor) -> torch.Tensor:
        """(P,) the gradient of the coverage term at the assignment weights q (P,)."""
        if self.free is not None:
            out = torch.zeros_like(q)
            out[self.free] = self._gradient(q[self.free])
            return out
        return self._gradient(q)

    def _gradient(self, q: torch.Tensor) -> torch.Tensor:
        grad = torch.zeros_like(q)
        for t in range(self.frames):  # a loop over frames; pairs are batched in chunks
            target, beyond, counted, cells, local = self._frame[t]
            if local is None:  # recomputed, mapped to the frame's cells: the same indices as kept ones
                local = [(torch.searchsorted(cells, lin), w) for lin, w in (self._corners(t, c) for c in self.chunks)]
            cover = torch.zeros_like(target)
            for (lin, w), c in zip(local, self.chunks):
                cover.index_add_(0, lin.reshape(-1), (w * q[c, None]).reshape(-1))
            residual = cover - target if counted is None else (cover - target) * counted
            residual = torch.where(beyond, 1.0, residual)
            for (lin, w), c in zip(local, self.chunks):
                grad[c] += (residual.index_select(0, lin.reshape(-1)).view_as(w) * w).sum(1)
        return grad / self.frames


def _slices(n: int, step: int) -> list[slice]:
    """[0, n) in slices of ``step``; one empty slice for n = 0."""
    return [slice(s, min(s + step, n)) for s in range(0, n, step)] or [slice(0, 0)]


def _splat_corners(points, R, t, grid: VoxelGrid, segment, voxel, beyond: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(P, 8) flat grid indices (``beyond`` where off the grid) and trilinear weights of moved points."""
    x = (R[segment] @ points[voxel][..., None])[..., 0] + t[segment]
    q = grid.world_to_index(x)
    base = torch.floor(q)
    frac = q - base
    bits = torch.tensor([[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)], device=q.device)
    idx = base.long()[:, None, :] + bits  # (P, 8, 3)
    w = torch.where(bits.bool(), frac[:, None, :], 1 - frac[:, None, :]).prod(-1)
    size = torch.tensor(grid.shape, device=q.device)
    inside = ((idx >= 0) & (idx < size)).all(-1)
    lin = (idx[..., 0] * size[1] + idx[..., 1]) * size[2] + idx[..., 2]
    return torch.where(inside, lin, beyond), w


def _face_neighbours(state) -> torch.Tensor:
    """(V, 6) index of each hull voxel's face neighbour in the hull, -1 where there is none."""
    idx = state.hull_index
    lookup = torch.full(state.grid.shape, -1, dtype=torch.long, device=idx.device)
    lookup[idx[:, 0], idx[:, 1], idx[:, 2]] = torch.arange(idx.shape[0], device=idx.device)
    size = torch.tensor(state.grid.shape, device=idx.device)
    steps = torch.tensor([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], device=idx.device)
    j = idx[:, None, :] + steps  # (V, 6, 3)
    inside = ((j >= 0) & (j < size)).all(-1)
    j = torch.where(inside[..., None], j, 0)
    return torch.where(inside, lookup[j[..., 0], j[..., 1], j[..., 2]], -1)


def _laplacian(q: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
    """(S, V): sum over each voxel's hull neighbours u of q_v - q_u (the gradient of the smoothness term)."""
    has = neighbours >= 0
    near = q.index_select(1, neighbours.clamp_min(0).view(-1)).view(*q.shape, -1)  # (S, V, 6)
    around = torch.where(has, near, 0.0).sum(-1)  # (S, V)
    return has.sum(1) * q - around


def _log_sum_per_voxel(log_q: torch.Tensor, voxel: torch.Tensor, V: int) -> torch.Tensor:
    """(P,) log of the sum of exp(log_q) over each pair's voxel."""
    top = torch.full((V,), -math.inf, dtype=log_q.dtype, device=log_q.device)
    top = top.scatter_reduce(0, voxel, log_q, "amax")
    total = torch.zeros(V, dtype=log_q.dtype, device=log_q.device).index_add_(0, voxel, (log_q - top[voxel]).exp())
    return (top + total.log())[voxel]
