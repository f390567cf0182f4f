"""Connected components of voxel masks in torch, and the component queries segmentation needs.

The mask is cut into runs (maximal intervals of set voxels along the last, contiguous axis).
Runs in neighbouring rows are joined when their intervals overlap, widened by one voxel for
the offsets whose connectivity includes a step along the run axis. The run graph is then
solved by min-label hooking with full pointer jumping (Shiloach-Vishkin style), which needs
O(log runs) rounds whatever the shape: a long serpentine costs its number of runs, not its length.
The root of every component is its first run in C order, so labels come out numbered by
first voxel in C order, exactly as ``scipy.ndimage.label`` numbers them.

The run axis is the one along which the mask has the fewest runs (estimated on a sparse
sample), when that saves more than the two transposes it costs: a tube laid across z has
one-voxel runs along z but long ones along its own axis. The components are then renumbered
by their first voxel in the original C order. Everything runs on
the input's device from the same code; scipy is never imported.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch

from .errors import ConfigError, ShapeError, check_number, check_shape

# Neighbouring rows, each as (dx, dy, widen), that a run's row reaches among the rows after it.
# A run [s, e] in row (x, y) touches a run [s', e'] in row (x + dx, y + dy) when
# s' <= e + widen and e' >= s - widen; the rows before are covered by symmetry.
_ROW_OFFSETS: dict[int, tuple[tuple[int, int, int], ...]] = {
    6: ((1, 0, 0), (0, 1, 0)),
    18: ((1, 0, 1), (0, 1, 1), (1, 1, 0), (1, -1, 0)),
    26: ((1, 0, 1), (0, 1, 1), (1, 1, 1), (1, -1, 1)),
}
# A 2-D (H, W) mask is labelled as (1, H, W); these 3-D connectivities give the planar ones.
_PLANAR: dict[int, int] = {4: 6, 8: 26}

# Run boundaries are searched word by word when fewer than one 8-byte word in this many holds one.
_DENSE_WORDS = 4

# Bytes held per run-graph edge while a batch of edges is built and hooked (a dozen int64s).
_BYTES_PER_EDGE = 96

# Volume-sized buffers at least this large come from numpy's allocator on the CPU (see _zeros).
_LARGE_BYTES = 1 << 22

# Another run axis is taken when it saves more runs than one per this many voxels: a run costs
# about as much as this many voxels of the two transposes (mask in, labels out) it needs.
_VOXELS_PER_RUN = 256
# Every this many-th row of the other two axes is sampled to estimate the runs along an axis.
_SAMPLE_STRIDE = 8


@dataclass(frozen=True)
class LabellingConfig:
    """Tunables of connected-component labelling."""

    chunk_bytes: int = 256 * 2**20
    """Memory budget (bytes) per batch of run-graph edges; volume-sized buffers (int8, output) come on top."""

    def __post_init__(self):
        check_number("labelling.chunk_bytes", self.chunk_bytes, integer=True, minimum=_BYTES_PER_EDGE)


def connected_components(
    mask: torch.Tensor, connectivity: int = 26, config: LabellingConfig | None = None
) -> tuple[torch.Tensor, int]:
    """Label the connected components of a voxel mask.

    Args:
        mask: (X, Y, Z) bool, or (H, W) bool. Not modified; pass ``mask != 0`` for other dtypes.
        connectivity: 6, 18 or 26 for a 3-D mask (face, edge, vertex neighbours); 4 or 8 for 2-D.
        config: memory budget for the run graph; defaults to ``LabellingConfig()``.

    Returns:
        labels: same shape as ``mask``, int32 (int64 past 2**31 voxels), 0 on background and
            1..n on the components, numbered by their first voxel in C order (as scipy does).
        n: the number of components.
    """
    if not isinstance(mask, torch.Tensor):
        raise ShapeError(f"mask: expected a torch.Tensor of shape (X, Y, Z), got {type(mask).__name__}")
    if mask.dtype != torch.bool:
        raise ShapeError(f"mask: expected dtype torch.bool (pass mask != 0), got {mask.dtype}")
    if mask.dim() == 3:
        valid = tuple(_ROW_OFFSETS)
        volume = mask
    elif mask.dim() == 2:
        valid = tuple(_PLANAR)
        volume = mask.unsqueeze(0)
    else:
        raise ShapeError(f"mask: expected shape (X, Y, Z) or (H, W), got {tuple(mask.shape)}")
    if connectivity not in valid:
        raise ConfigError(
            f"connectivity: expected one of {valid} for a {mask.dim()}-D mask, got {connectivity!r}"
        )
    offsets = _ROW_OFFSETS[_PLANAR.get(connectivity, connectivity)]
    config = config or LabellingConfig()

    X, Y, Z = volume.shape
    numel = X * Y * Z
    label_dtype = torch.int32 if numel < 2**31 - 1 else torch.int64
    if numel == 0:
        return torch.zeros(mask.shape, dtype=label_dtype, device=mask.device), 0

    axis = _run_axis(volume)
    # The volume with the run axis last, as (A, B, L); the neighbourhoods are symmetric under
    # the swap of axes, so its components are the mask's.
    if axis == 2:
        runs_volume = volume
    elif axis == 1:
        runs_volume = _contiguous(volume.transpose(1, 2))  # (X, Z, Y)
    else:
        runs_volume = _contiguous(volume.reshape(X, Y * Z).t()).view(Y, Z, X)
    A, B, L = runs_volume.shape
    row, start, stop = _runs(runs_volume.reshape(A * B, L))  # (M,) each; a run covers [start, stop)
    if row.numel() == 0:
        return torch.zeros(mask.shape, dtype=label_dtype, device=mask.device), 0
    parent = torch.arange(row.numel(), device=mask.device)
    max_edges = config.chunk_bytes // _BYTES_PER_EDGE
    for a, b in _edge_batches(row, start, stop, (A, B, L), offsets, max_edges):
        parent = _hook_and_compress(parent, a, b)

    is_root = parent == torch.arange(parent.numel(), device=parent.device)
    n = int(is_root.sum())
    if axis == 2:
        # (M,) roots are first runs, in C order
        run_label = torch.cumsum(is_root, 0, dtype=label_dtype).index_select(0, parent)
        return _paint(row, start, stop, run_label, volume.shape).view(mask.shape), n
    # A run's first voxel is also its first in the original C order (the run axis is one of its axes).
    if axis == 1:
        x = torch.div(row, Z, rounding_mode="floor")
        first = x * (Y * Z) + start * Z + (row - x * Z)  # (M,)
    else:
        first = start * (Y * Z) + row
    component_first = torch.full_like(first, numel).scatter_reduce_(0, parent, first, reduce="amin")
    roots = is_root.nonzero().squeeze(1)  # (n,)
    order = torch.argsort(component_first.index_select(0, roots))
    root_label = torch.zeros(row.numel(), dtype=label_dtype, device=mask.device)
    root_label[roots[order]] = torch.arange(1, n + 1, dtype=label_dtype, device=mask.device)
    labels = _paint(row, start, stop, root_label.index_select(0, parent), (A, B, L))
    if axis == 1:
        labels = _contiguous(labels.transpose(1, 2))
    else:
        labels = _contiguous(labels.view(Y * Z, X).t())
    return labels.view(mask.shape), n


def components_touching(labels: torch.Tensor, seeds: torch.Tensor) -> torch.Tensor:
    """The voxels of every component that holds a seed.

    Args:
        labels: (X, Y, Z) integer labels from ``connected_components`` (0 is background).
        seeds: (X, Y, Z) bool mask, or (P, 3) integer voxel indices; seeds on background are ignored.

    Returns:
        (X, Y, Z) bool, True on every voxel of a component that contains at least one seed.
    """
    if not isinstance(labels, torch.Tensor):
        raise ShapeError(f"labels: expected a torch.Tensor of shape (X, Y, Z), got {type(labels).__name__}")
    if not isinstance(seeds, torch.Tensor):
        raise ShapeError(
            f"seeds: expected a torch.Tensor (X, Y, Z) bool or (P, 3) int, got {type(seeds).__name__}"
        )
    if labels.dtype.is_floating_point or labels.dtype.is_complex or labels.dtype == torch.bool:
        raise ShapeError(f"labels: expected an integer dtype, got {labels.dtype}")
    if seeds.dtype == torch.bool:
        if seeds.shape != labels.shape:
            raise ShapeError(
                f"seeds: expected a bool mask of the labels' shape {tuple(labels.shape)}, "
                f"got {tuple(seeds.shape)}"
            )
        seed_labels = labels[seeds.to(labels.device)]
    else:
        check_shape("seeds", seeds, ("P", labels.dim()))
        if seeds.dtype.is_floating_point or seeds.dtype.is_complex:
            raise ShapeError(f"seeds: expected integer voxel indices or a bool mask, got {seeds.dtype}")
        seeds = seeds.to(labels.device, torch.int64)
        size = torch.tensor(labels.shape, device=labels.device)
        if seeds.numel() and bool(((seeds < 0) | (seeds >= size)).any()):
            bad = seeds[((seeds < 0) | (seeds >= size)).any(1)][0].tolist()
            raise ShapeError(f"seeds: expected indices inside {tuple(labels.shape)}, got {bad}")
        seed_labels = labels[tuple(seeds.unbind(1))]
    n = int(labels.max()) if labels.numel() else 0
    return components_with(labels, seed_labels, n)


def component_sizes(labels: torch.Tensor, n: int) -> torch.Tensor:
    """Voxel count of every label: (n + 1,) int64, entry 0 the background, entry k component k."""
    if not isinstance(labels, torch.Tensor):
        raise ShapeError(f"labels: expected a torch.Tensor of shape (X, Y, Z), got {type(labels).__name__}")
    if labels.dtype.is_floating_point or labels.dtype.is_complex or labels.dtype == torch.bool:
        raise ShapeError(f"labels: expected an integer dtype, got {labels.dtype}")
    if n < 0:
        raise ShapeError(f"n: expected a count >= 0, got {n}")
    flat = labels.reshape(-1)
    if flat.numel() and (int(flat.min()) < 0 or int(flat.max()) > n):
        raise ShapeError(f"labels: expected values in 0..{n}, got {int(flat.min())}..{int(flat.max())}")
    return label_counts(flat, n)


def components_with(labels: torch.Tensor, seed_labels: torch.Tensor, n: int) -> torch.Tensor:
    """``components_touching`` unchecked, for callers that know their labels: True (labels' shape) on every
    voxel whose label 1..n is among ``seed_labels`` (any shape, values in 0..n; the background 0 never)."""
    chosen = torch.zeros(n + 1, dtype=torch.bool, device=labels.device)
    chosen[seed_labels] = True
    chosen[0] = False
    return chosen[labels]


def label_counts(labels: torch.Tensor, n: int) -> torch.Tensor:
    """``component_sizes`` unchecked: (n + 1,) int64 voxel count of every label 0..n of ``labels`` (any shape)."""
    return torch.bincount(labels.reshape(-1), minlength=n + 1)


def _zeros(shape: tuple[int, ...], dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``torch.zeros``, but a large CPU buffer comes from numpy's allocator.

    numpy's zeros are calloc'ed (pages nobody writes stay the shared zero page: a label volume
    of a hull is mostly untouched rows) and advised into transparent huge pages, which fault
    in several times faster than torch's 4 KiB pages: 12 ms against 70 ms for a 256^3 int32
    volume on the development machine, more than the whole labelling of a body-like volume.
    """
    size = torch.empty((), dtype=dtype).element_size() * int(np.prod(shape))
    if device.type != "cpu" or size < _LARGE_BYTES:
        return torch.zeros(shape, dtype=dtype, device=device)
    return torch.from_numpy(np.zeros(shape, dtype=torch.empty((), dtype=dtype).numpy().dtype))


def _contiguous(tensor: torch.Tensor) -> torch.Tensor:
    """``tensor.contiguous()`` into a buffer from ``_zeros`` (huge pages on the CPU)."""
    return _zeros(tuple(tensor.shape), tensor.dtype, tensor.device).copy_(tensor)


def _paint(
    row: torch.Tensor, start: torch.Tensor, stop: torch.Tensor, value: torch.Tensor, shape: tuple[int, int, int]
) -> torch.Tensor:
    """The (X, Y, Z) volume holding ``value`` (M,) on each run and 0 elsewhere."""
    X, Y, Z = shape
    occupied = torch.zeros(X * Y, dtype=torch.bool, device=row.device)
    occupied.index_fill_(0, row, True)
    used = occupied.nonzero().squeeze(1)  # (R',)
    # A hull fills few rows: paint only those, unless most are filled anyway.
    compact = used.numel() * 2 < X * Y
    slot = (torch.cumsum(occupied, 0) - 1).index_select(0, row) if compact else row  # (M,) row in the painted block
    painted = used.numel() if compact else X * Y
    # +value at each run's first voxel, -value just past its last, then one prefix sum over the
    # block (a run that ends a row cancels at the start of the next one).
    flat = _zeros((painted * Z + 1,), value.dtype, row.device)
    flat.index_add_(0, slot * Z + start, value)
    flat.index_add_(0, slot * Z + stop, -value)
    flat.cumsum_(0)
    block = flat[:-1].view(painted, Z)
    if not compact:
        return block.view(X, Y, Z)
    volume = _zeros((X * Y, Z), value.dtype, row.device)
    volume.index_copy_(0, used, block)
    return volume.view(X, Y, Z)


def _run_axis(volume: torch.Tensor) -> int:
    """The axis (0, 1 or 2) to cut the (X, Y, Z) bool volume into runs along.

    z unless another axis has fewer runs by more than one per ``_VOXELS_PER_RUN`` voxels; the run
    counts are estimated on every ``_SAMPLE_STRIDE``-th line along each axis.
    """
    if volume.shape[0] == 1 or volume.numel() < _VOXELS_PER_RUN * 64:
        return 2  # planar or small: nothing to win against the fixed cost of swapping
    v = volume.view(torch.int8)
    s = _SAMPLE_STRIDE
    estimates = []
    for axis in range(3):
        lines = v.movedim(axis, 2)[::s, ::s]  # (A', B', L): a sample of the lines along `axis`
        starts = lines[..., 0].sum() + (lines[..., 1:] > lines[..., :-1]).sum()
        estimates.append(starts * (volume.numel() / (lines.numel() or 1)))
    counts = torch.stack(estimates).tolist()
    best = min(range(3), key=counts.__getitem__)
    if counts[2] - counts[best] > volume.numel() / _VOXELS_PER_RUN:
        return best
    return 2


def _runs(rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Runs of a (R, Z) bool array: row (M,), start (M,) and stop (M,), sorted in C order.

    A hull leaves most rows empty: the rows holding a set voxel are found first (a max over
    8-byte words where the rows are whole words) and only those are scanned, unless most are.
    """
    R, Z = rows.shape
    if R == 0 or Z == 0:
        empty = torch.zeros(0, dtype=torch.long, device=rows.device)
        return empty, empty, empty
    v = rows.view(torch.uint8)
    if Z % 8 == 0 and v.stride(1) == 1 and v.stride(0) % 8 == 0 and v.storage_offset() % 8 == 0:
        occupied = v.view(torch.int64).amax(1) != 0
    else:
        occupied = v.amax(1) != 0
    used = occupied.nonzero().squeeze(1)  # (R',)
    if used.numel() * 2 >= R:
        return _scan_runs(rows)
    row, start, stop = _scan_runs(rows.index_select(0, used))
    return used.index_select(0, row), start, stop


def _scan_runs(rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``_runs`` of every row."""
    R, Z = rows.shape
    v = rows.view(torch.int8)
    # Row-wise differences with a zero on both sides: +1 where a run starts, -1 one past its end,
    # alternating in C order. The buffer is padded to whole 8-byte words, for the scan below.
    width = R * (Z + 1)
    # every byte of ``edges`` is written below: only the padding needs zeros
    buffer = torch.empty(-(-width // 8) * 8, dtype=torch.int8, device=rows.device)
    buffer[width:] = 0
    edges = buffer[:width].view(R, Z + 1)
    edges[:, 0] = v[:, 0]
    torch.sub(v[:, 1:], v[:, :-1], out=edges[:, 1:Z])
    torch.neg(v[:, Z - 1], out=edges[:, Z])
    # Hulls are mostly long runs: find the few nonzero words first, then the bytes inside them.
    words = (buffer.view(torch.int64) != 0).nonzero().squeeze(1)
    if words.numel() * _DENSE_WORDS < buffer.numel() // 8:
        inside = buffer.view(-1, 8).index_select(0, words).nonzero()  # (2M, 2) word, byte
        where = (words.index_select(0, inside[:, 0]) * 8 + inside[:, 1]).view(-1, 2)  # (M, 2)
    else:
        where = buffer[:width].nonzero().view(-1, 2)
    row = torch.div(where[:, 0], Z + 1, rounding_mode="floor")
    start = where[:, 0] - row * (Z + 1)
    stop = where[:, 1] - row * (Z + 1)
    return row, start, stop


def _edge_batches(
    row: torch.Tensor,
    start: torch.Tensor,
    stop: torch.Tensor,
    shape: tuple[int, int, int],
    offsets: tuple[tuple[int, int, int], ...],
    max_edges: int,
) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """Edges (a, b) between touching runs, a < b in C order, in batches of about ``max_edges``.

    Runs are taken ``max_edges`` / offsets at a time, every offset together (the cost of a small
    volume is per operation), so that no temporary outgrows the batch budget.
    """
    X, Y, Z = shape
    R, M = X * Y, row.numel()
    device = row.device
    # Row-major keys; a stride of Z + 2 keeps positions widened by one inside their own row.
    # The sentinels stand for -inf and +inf, so that a guess at either end can be checked.
    stride = Z + 2
    low, high = torch.tensor([-1], device=device), torch.tensor([R * stride], device=device)
    key_start = torch.cat([low, row * stride + start + 1, high])  # (M + 2,)
    key_end = torch.cat([low, row * stride + stop, high])  # last voxel (stop - 1), + 1
    row_count = torch.bincount(row, minlength=R)  # (R,)
    row_first = torch.cumsum(row_count, 0) - row_count
    rank = torch.arange(M, device=device) - row_first.index_select(0, row)  # (M,) place of each run in its row
    run_x = torch.div(row, Y, rounding_mode="floor")
    run_y = row - run_x * Y
    # Every offset at once for a block of runs: (offsets, runs) tables of the row reached and
    # whether it holds runs; the live pairs, offset-major, are the block's sources.
    shifts = torch.tensor([dx * Y + dy for dx, dy, _ in offsets], device=device)
    widens = torch.tensor([widen for *_, widen in offsets], device=device)
    dxs = torch.tensor([dx for dx, _, _ in offsets], device=device)[:, None]
    dys = torch.tensor([dy for _, dy, _ in offsets], device=device)[:, None]
    per_block = max(1, max_edges // len(offsets))
    pending: list[tuple[torch.Tensor, torch.Tensor]] = []
    pending_edges = 0
    for r0 in range(0, M, per_block):
        m = min(per_block, M - r0)
        ty = run_y[r0:r0 + m] + dys  # (O, m)
        live = (run_x[r0:r0 + m] + dxs < X) & (ty >= 0) & (ty < Y)
        reached = row[r0:r0 + m] + shifts[:, None]  # (O, m)
        live &= row_count.index_select(0, torch.where(live, reached, 0).view(-1)).view_as(live) > 0
        picked = live.view(-1).nonzero().squeeze(1)  # (M',)
        if not picked.numel():
            continue
        which = torch.div(picked, m, rounding_mode="floor")  # the offset of each pair
        source = picked - which * m + r0
        shift, widen = shifts.index_select(0, which), widens.index_select(0, which)
        target = reached.view(-1).index_select(0, picked)
        begin = row_first.index_select(0, target)
        end = begin + row_count.index_select(0, target)
        move = shift * stride
        # The touching runs of the target row are the slice [first, last) of the sorted runs.
        # Neighbouring rows mostly repeat each other's runs, so guess the run of equal rank.
        guess = torch.minimum(begin + rank.index_select(0, source), end)
        first = _search(key_end, key_start.index_select(0, source + 1) + move - widen, guess, right=False)
        guess = torch.minimum(first + 1, end)
        last = _search(key_start, key_end.index_select(0, source + 1) + move + widen, guess, right=True)
        for a, b in _expand(source, first, (last - first).clamp_min(0), max_edges):
            pending.append((a, b))
            pending_edges += a.numel()
            if pending_edges >= max_edges:
                yield torch.cat([p[0] for p in pending]), torch.cat([p[1] for p in pending])
                pending, pending_edges = [], 0
    if pending:
        yield torch.cat([p[0] for p in pending]), torch.cat([p[1] for p in pending])


def _expand(
    source: torch.Tensor, first: torch.Tensor, count: torch.Tensor, max_edges: int
) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """Edges (source[i], first[i] + j) for j < count[i], (M',) each, in pieces of about ``max_edges``."""
    ends = torch.cumsum(count, 0)  # (M',)
    total = int(ends[-1])
    # Cut where the running edge count crosses a multiple of max_edges.
    marks = torch.arange(max_edges, max(total, max_edges), max_edges, device=source.device)
    bounds = [0, *torch.searchsorted(ends, marks).tolist(), source.numel()]
    for r0, r1 in zip(bounds[:-1], bounds[1:], strict=True):
        local = count[r0:r1]
        local_ends = ends[r0:r1] - (ends[r0 - 1] if r0 else 0)
        num = int(local_ends[-1]) if r1 > r0 else 0
        if num:
            pick = torch.repeat_interleave(torch.arange(r0, r1, device=source.device), local, output_size=num)
            within = torch.arange(num, device=source.device) - (local_ends - local).index_select(0, pick - r0)
            yield source.index_select(0, pick), first.index_select(0, pick) + within


def _search(padded: torch.Tensor, query: torch.Tensor, guess: torch.Tensor, right: bool) -> torch.Tensor:
    """``searchsorted(padded[1:-1], query, right=right)`` (M,), starting from a guess (M,).

    ``padded`` is the sorted keys between a -inf and a +inf sentinel; a guess g is the answer
    iff padded[g] < query <= padded[g + 1] (<= and < for ``right``); only wrong guesses are searched.
    """
    below, above = padded.index_select(0, guess), padded.index_select(0, guess + 1)
    ok = (below <= query) & (query < above) if right else (below < query) & (query <= above)
    wrong = (~ok).nonzero().squeeze(1)
    if wrong.numel():
        guess = guess.clone()
        guess[wrong] = torch.searchsorted(padded[1:-1], query.index_select(0, wrong), right=right)
    return guess


def _hook_and_compress(parent: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Merge the trees of a flat forest ``parent`` (M,) along edges (a, b); returns it flat again.

    Every round hooks each root onto the smallest root it has an edge to, then jumps pointers
    until every node points at its root. A tree that cannot hook (its root is the smallest
    around) is hooked into by a neighbour or can hook in the next round, so the number of
    trees with outside edges halves every two rounds: O(log M) rounds, none per path length.
    """
    while True:
        ra, rb = parent.index_select(0, a), parent.index_select(0, b)
        open_ = (ra != rb).nonzero().squeeze(1)
        if not open_.numel():
            return parent
        a, b, ra, rb = (x.index_select(0, open_) for x in (a, b, ra, rb))
        parent = parent.scatter_reduce(0, torch.maximum(ra, rb), torch.minimum(ra, rb), reduce="amin")
        while True:
            jumped = parent.index_select(0, parent)
            if torch.equal(jumped, parent):
                break
            parent = jumped
