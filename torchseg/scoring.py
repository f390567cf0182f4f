"""Volume-overlap scores of K candidate rigid motions of a region, all at once.

``score_rigid_motions`` is public and takes plain tensors, so that other torch projects
can use it without torchseg's types. A region (V, 3) of world points is moved by each
candidate ``R @ p + t``; the score is the (weighted) fraction of moved points that land
inside a target occupancy (X, Y, Z) whose voxel [i, j, k] has its centre at
``origin + voxel_size * (i, j, k)``.

Conventions:

- ``nearest``: a moved point is inside when the voxel whose cell
  ``[i - 1/2, i + 1/2)`` (per axis, in voxel units) holds it is occupied: the index is
  ``floor(x + 1/2)``, halves round up (``grid.nearest_index``, the rule the segmentation's
  voxel tests use too). Points outside the grid count as outside. Not differentiable.
- ``trilinear``: ``torch.nn.functional.grid_sample`` with ``align_corners=True``, so
  normalised -1 and +1 are the *centres* of the first and last voxels (which matches the
  voxel-centre convention exactly), and ``padding_mode="zeros"`` on a grid padded by one
  empty voxel per side: a point half a voxel beyond the last centre samples half of it.
  The grid axes are (X, Y, Z) = (D, H, W) of ``grid_sample``, so its sample coordinates are
  given in the order (z, y, x). Differentiable in R and t.

Internally a candidate becomes a 3 x 4 affine map from the region's centred points, kept
in voxel units, to (padded) voxel indices; the target is flattened once so that a
candidate-point evaluation costs 9 multiply-adds, a clamp and one gather. ``backend="eager"``
runs this as a chain of tensor ops in cache-sized blocks; ``backend="compiled"`` fuses it
into one kernel with ``torch.compile`` (3-5x faster on CPU; one compile of 5-30 s per process,
dtype and score kind (overlap or agreement); eager fallback with a warning if compiling fails).

Inputs are checked where they enter (``score_rigid_motions``, ``OccupancyTarget``,
``ScoredRegion``), each with at most one host sync; ``ScoredRegion.score``, the searches'
hot path, trusts its candidates and never waits on the device: its bounds and strides are
built once per target, and an empty region's zero score is a ``torch.where``.

The fused kernel lives in ``scoring_compiled``, the regions' input preparation and checks in
``scoring_inputs``; their names are importable from here as before.
"""

from __future__ import annotations

import functools
import math
import weakref

import torch
import torch.nn.functional as F

from .errors import ConfigError, ShapeError, check_all_finite, check_finite, check_shape
from .grid import HALF, nearest_index
from .scoring_compiled import (  # noqa: F401  (the names as before the split)
    _COMPILED_CANDIDATES,
    _PAD_POINTS,
    _compiled,
    _compiled_available,
    _nearest_compiled,
    _nearest_kernel,
)
from .scoring_inputs import _check_region, _padded_regions

MODES = ("nearest", "trilinear")
BACKENDS = ("eager", "compiled")
#: Default memory budget of one chunk of intermediates.
DEFAULT_CHUNK_BYTES = 256 * 2**20
#: Default number of candidate-point evaluations per eager block: sized so a block's
#: intermediates (about 40 bytes per evaluation) stay in a 2-4 MiB cache.
DEFAULT_BLOCK_EVALUATIONS = 1 << 16

# bytes of autograd-visible intermediates per evaluation of the trilinear path
_TRILINEAR_BYTES = 64


def score_rigid_motions(
    points: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    occupancy: torch.Tensor,
    origin,
    voxel_size: float,
    mode: str = "nearest",
    weights: torch.Tensor | None = None,
    *,
    values: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    chunk_bytes: int = DEFAULT_CHUNK_BYTES,
    backend: str = "eager",
    block_evaluations: int = DEFAULT_BLOCK_EVALUATIONS,
) -> torch.Tensor:
    """Overlap scores (K,) of K candidate motions of a region with a target occupancy.

    points (V, 3) world points of the region; R (K, 3, 3), t (K, 3) candidate motions
    ``R @ p + t``; occupancy (X, Y, Z) bool, or float in [0, 1]; origin (3,) (tensor or
    sequence) the world centre of voxel [0, 0, 0]; voxel_size in metres; weights (V,)
    non-negative or None. Returns the weighted fraction of moved points inside, in the
    dtype of ``points`` (0 for an empty region or zero total weight). With ``values`` (V,)
    in [0, 1] (what each point should find, e.g. 1 inside the object and 0 just outside
    it) the score is instead the agreement ``1 - sum w (s - v)^2 / sum w`` of the sampled
    occupancies s with them, a rigid-registration score that also penalises the region's
    surroundings moving into the target. ``mode`` is
    ``"nearest"`` or ``"trilinear"`` (differentiable in R and t); conventions in the module
    docstring. ``chunk_bytes`` bounds the memory of intermediates; ``backend`` is
    ``"eager"`` or ``"compiled"`` (nearest only; trilinear always runs eagerly).

    A batch of B regions, each with its own K candidates, is scored in one call: points
    (B, V, 3) with ``mask`` (B, V) bool (False: padding, whatever its value, NaN included)
    or a list of B tensors (V_b, 3); R (B, K, 3, 3), t (B, K, 3); weights and values (B, V)
    (with a list: lists of (V_b,) tensors). Returns (B, K), each row what the region alone
    would get (up to summation order); it runs eagerly, B x K x max V evaluations.
    """
    if isinstance(points, (list, tuple)) or (isinstance(points, torch.Tensor) and points.ndim == 3):
        return _score_regions(points, R, t, occupancy, origin, voxel_size, mode, weights, values, mask,
                              int(chunk_bytes), int(block_evaluations))
    if mask is not None:
        raise ShapeError(f"mask: only for a batch of regions, points (B, V, 3); got points {tuple(points.shape)}")
    check_shape("points", points, ("V", 3))
    check_shape("R", R, ("K", 3, 3))
    check_shape("t", t, ("K", 3))
    if R.shape[0] != t.shape[0]:
        raise ShapeError(f"R (K, 3, 3) and t (K, 3) need the same K, got {tuple(R.shape)} and {tuple(t.shape)}")
    if occupancy.ndim != 3:
        raise ShapeError(f"occupancy: expected shape (X, Y, Z), got {tuple(occupancy.shape)}")
    if not points.is_floating_point():
        raise ShapeError(f"points: expected a floating dtype, got {points.dtype}")
    origin = torch.as_tensor(origin, dtype=points.dtype, device=points.device)
    check_shape("origin", origin, (3,))
    if weights is not None:
        check_shape("weights", weights, (points.shape[0],))
    check_all_finite({"R": R, "t": t})
    target = OccupancyTarget(occupancy, origin, voxel_size, dtype=points.dtype)
    region = target.region(points, weights, values)
    return region.score(R, t, mode, chunk_bytes=chunk_bytes, backend=backend, block_evaluations=block_evaluations)


class OccupancyTarget:
    """A target occupancy prepared once for many scoring calls (padded, flattened).

    occupancy (X, Y, Z) bool or float in [0, 1]; origin (3,); voxel_size > 0. The tables
    live on the occupancy's device in ``dtype``.
    """

    def __init__(self, occupancy: torch.Tensor, origin, voxel_size: float, dtype=torch.float32):
        if not isinstance(occupancy, torch.Tensor) or occupancy.ndim != 3:
            shape = tuple(occupancy.shape) if isinstance(occupancy, torch.Tensor) else type(occupancy).__name__
            raise ShapeError(f"occupancy: expected shape (X, Y, Z), got {shape}")
        if occupancy.dtype != torch.bool:
            if not occupancy.is_floating_point():
                raise ShapeError(f"occupancy: expected dtype bool or floating, got {occupancy.dtype}")
            if occupancy.numel():
                lo, hi = occupancy.aminmax()  # NaN propagates: one sync checks finite and range
                lo, hi = torch.stack([lo, hi]).tolist()
                if not (math.isfinite(lo) and math.isfinite(hi)):
                    check_finite("occupancy", occupancy)
                if lo < 0 or hi > 1:
                    raise ShapeError(f"occupancy: expected float values in [0, 1], got range [{lo}, {hi}]")
        voxel_size = float(voxel_size)
        if not (voxel_size > 0 and math.isfinite(voxel_size)):
            raise ShapeError(f"voxel_size: expected a positive finite number, got {voxel_size}")
        device = occupancy.device
        self.origin = torch.as_tensor(origin, dtype=dtype, device=device).reshape(-1)
        check_shape("origin", self.origin, (3,))
        check_finite("origin", self.origin)
        self.voxel_size = voxel_size
        self.shape = tuple(int(s) for s in occupancy.shape)
        self.dtype = dtype
        X, Y, Z = self.shape
        padded_shape = (X + 2, Y + 2, Z + 2)
        numel = padded_shape[0] * padded_shape[1] * padded_shape[2]
        # flat indices are formed in floating point; exact while below 2^mantissa
        if numel >= 2 / torch.finfo(dtype).eps:
            raise ShapeError(f"occupancy: grid of {numel} padded voxels is too large for {dtype}")
        self._padded_shape = padded_shape
        if occupancy.dtype == torch.bool:
            # A bool target is gathered as bytes by ``nearest``: a quarter of the cache lines of
            # float32 for the random reads that bound it; the float tables are built on first use.
            self.lookup = F.pad(occupancy.to(torch.uint8), (1, 1, 1, 1, 1, 1)).reshape(-1)
        else:
            self.padded = F.pad(occupancy.to(dtype), (1, 1, 1, 1, 1, 1))
            self.lookup = self.table
        self.strides = ((Y + 2) * (Z + 2), Z + 2, 1)
        self.index_dtype = torch.int32 if numel < 2**31 else torch.int64
        # built once here so that scoring never copies from the host
        self.padded_size = torch.tensor(padded_shape, device=device, dtype=dtype)  # (3,)
        self.stride_row = torch.tensor([self.strides], device=device, dtype=dtype)  # (1, 3)
        self.upper = self.padded_size - 1  # (3,) clamp bounds of the compiled kernel
        self.int_strides = torch.tensor(self.strides, device=device, dtype=torch.int32)

    @functools.cached_property
    def padded(self) -> torch.Tensor:
        """(X+2, Y+2, Z+2) in ``dtype``: one empty voxel on every side, so that clamping an index
        onto it stands for "outside". Built from the byte table on first use for a bool target."""
        return self.lookup.view(self._padded_shape).to(self.dtype)

    @property
    def table(self) -> torch.Tensor:
        """``padded`` flattened."""
        return self.padded.view(-1)

    @classmethod
    def cached(cls, occupancy: torch.Tensor, origin, voxel_size: float, dtype=torch.float32) -> OccupancyTarget:
        """``OccupancyTarget(...)``, shared by calls on the very same, unchanged tensor.

        A search scores one frame's hull for every segment: the last few targets are kept,
        keyed by the tensor object and its version counter (an in-place change rebuilds).
        ``origin`` must be a sequence of 3 numbers here.
        """
        key = (id(occupancy), occupancy._version, tuple(float(o) for o in origin), float(voxel_size), dtype)
        hit = _TARGETS.get(key)
        if hit is not None and hit[0]() is occupancy:
            return hit[1]
        target = cls(occupancy, origin, voxel_size, dtype)
        if len(_TARGETS) >= _TARGET_CACHE_SIZE:
            _TARGETS.pop(next(iter(_TARGETS)))
        _TARGETS[key] = (weakref.ref(occupancy), target)
        return target

    @property
    def device(self) -> torch.device:
        return self.lookup.device

    def sample(self, points: torch.Tensor, mode: str = "trilinear") -> torch.Tensor:
        """Occupancy (N,) at world points (N, 3), by the conventions of ``mode``."""
        check_shape("points", points, ("N", 3))
        if mode not in MODES:
            raise ConfigError(f"mode: expected one of {MODES}, got {mode!r}")
        u = (points.to(device=self.device, dtype=self.dtype) - self.origin) / self.voxel_size + 1  # padded index
        size = self.padded_size
        if mode == "nearest":
            ijk = torch.minimum(nearest_index(u).clamp_min(0), size - 1).long()
            return self.padded[ijk.unbind(-1)]
        grid = (2 * u / (size - 1) - 1).flip(-1).reshape(1, 1, 1, -1, 3)  # (z, y, x) order
        s = F.grid_sample(self.padded[None, None], grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        return s.reshape(-1)

    def region(self, points: torch.Tensor, weights: torch.Tensor | None = None,
               values: torch.Tensor | None = None, validate: bool = True) -> ScoredRegion:
        """Prepare region points (V, 3) (weights (V,), values (V,)) for scoring against this target.

        ``validate=False`` skips the value checks (one host sync) for inputs the caller has checked.
        """
        return ScoredRegion(self, points, weights, values, validate)


_TARGET_CACHE_SIZE = 8
_TARGETS: dict = {}


class ScoredRegion:
    """Region points kept centred and in voxel units, for scoring candidate motions fast."""

    def __init__(self, target: OccupancyTarget, points: torch.Tensor, weights: torch.Tensor | None,
                 values: torch.Tensor | None = None, validate: bool = True):
        check_shape("points", points, ("V", 3))
        dtype, device = target.dtype, target.device
        p = points.to(device=device, dtype=dtype)
        V = p.shape[0]
        if weights is None:
            w = torch.ones(V, device=device, dtype=dtype)
        else:
            check_shape("weights", weights, (V,))
            w = weights.to(device=device, dtype=dtype)
        if values is not None:
            check_shape("values", values, (V,))
            values = values.to(device=device, dtype=dtype)
        if validate and V:
            _check_region(p, None if weights is None else w, values)
        self.values = values
        self.target = target
        self.count = V
        total = w.sum()
        self.centroid = p.mean(0) if V else torch.zeros(3, device=device, dtype=dtype)
        d = ((p - self.centroid) / target.voxel_size).T.contiguous()  # (3, V) voxel units
        self.homogeneous = torch.cat([d, torch.ones(1, V, device=device, dtype=dtype)])  # (4, V)
        # normalised weights turn the gathered values into the score with one matvec
        self.unit_weights = w / total.clamp_min(torch.finfo(dtype).tiny)
        # () bool on the device: a zero total weight scores 0, chosen by torch.where, not on the host
        self.positive = total > 0

    def affine(self, R: torch.Tensor, t: torch.Tensor, offset: float) -> torch.Tensor:
        """Candidates R (K, 3, 3), t (K, 3) as affines (K, 3, 4) to voxel index + ``offset``."""
        tg = self.target
        b = (R @ self.centroid + t - tg.origin) / tg.voxel_size + offset  # (K, 3)
        return torch.cat([R, b.unsqueeze(-1)], -1)

    def score(self, R, t, mode="nearest", *, chunk_bytes=DEFAULT_CHUNK_BYTES, backend="eager",
              block_evaluations=DEFAULT_BLOCK_EVALUATIONS) -> torch.Tensor:
        """Scores (K,) of candidate motions R (K, 3, 3), t (K, 3); see ``score_rigid_motions``.

        R and t must be finite (``score_rigid_motions`` checks them; the searches build them
        from checked guesses): this hot path makes no host sync.
        """
        if mode not in MODES:
            raise ConfigError(f"mode: expected one of {MODES}, got {mode!r}")
        if backend not in BACKENDS:
            raise ConfigError(f"backend: expected one of {BACKENDS}, got {backend!r}")
        if int(chunk_bytes) < 1 or int(block_evaluations) < 1:
            raise ConfigError(f"chunk_bytes and block_evaluations: expected >= 1, "
                              f"got {chunk_bytes}, {block_evaluations}")
        tg = self.target
        R = R.to(device=tg.device, dtype=tg.dtype)
        t = t.to(device=tg.device, dtype=tg.dtype)
        K = R.shape[0]
        if K == 0 or self.count == 0:
            # kept on the autograd graph so that a caller's backward() still runs
            return torch.zeros(K, device=tg.device, dtype=tg.dtype) + 0 * (R.sum() + t.sum())
        if mode == "trilinear":
            out = self._trilinear(R, t, int(chunk_bytes))
        else:
            # +1 for the padding, + HALF so that flooring after clamping >= 0 is ``nearest_index``
            A = self.affine(R.detach(), t.detach(), 1 + HALF)
            out = _nearest_compiled(self, A) if backend == "compiled" and _compiled_available() else None
            if out is None:
                out = self._nearest_eager(A, int(chunk_bytes), int(block_evaluations))
        return torch.where(self.positive, out, 0)

    def _nearest_eager(self, A: torch.Tensor, chunk_bytes: int, block_evaluations: int) -> torch.Tensor:
        tg = self.target
        V = self.count
        K = A.shape[0]
        elem = torch.finfo(tg.dtype).bits // 8
        per_candidate = V * (4 * elem + 8)  # (3, V) coordinates, (V,) index, gathered (V,)
        c = min(K, max(1, min(block_evaluations // max(V, 1), chunk_bytes // per_candidate)))
        # One set of block buffers for every block, written with ``out=``: a fresh allocation
        # per block is a fresh mapping of pages on the CPU whenever the allocator has given
        # them back, which showed as 30-50 % of the time after other work.
        kw = {"dtype": tg.dtype, "device": tg.device}
        q = torch.empty(c, 3, V, **kw)
        flat = torch.empty(c, 1, V, **kw)
        index = torch.empty(c * V, dtype=tg.index_dtype, device=tg.device)
        gathered = torch.empty(c * V, dtype=tg.lookup.dtype, device=tg.device)
        sampled = torch.empty(c, V, **kw)
        out = torch.empty(K, **kw)
        # The views each block writes are taken once (and once more for a short last block):
        # at V ~ 1e4 a block is ~90 us of kernels, and a dozen slices per block cost 15-20 %.
        views = (q, flat.view(-1), flat, index, gathered, gathered.view(c, V), sampled)
        for a, o in zip(A.split(c), out.split(c)):
            n = a.shape[0]
            if n < c:
                views = (q[:n], flat[:n].view(-1), flat[:n], index[:n * V], gathered[:n * V],
                         gathered[:n * V].view(n, V), sampled[:n])
            qn, flat_1d, flat_n, idx, got, got_2d, samp = views
            torch.matmul(a, self.homogeneous, out=qn)  # (n, 3, V) padded index + 1/2
            _clamp_to_padded(qn, tg.shape).floor_()
            torch.matmul(tg.stride_row, qn, out=flat_n)  # (n, 1, V)
            idx.copy_(flat_1d)
            torch.index_select(tg.lookup, 0, idx, out=got)
            self._reduce(samp.copy_(got_2d), out=o)
        return out

    def _reduce(self, sampled: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        """Sampled occupancies (c, V) to scores (c,): the overlap, or the agreement with ``values``.

        With ``out`` (c,) (the nearest path, off the autograd graph) the scores are written
        there and ``sampled`` is overwritten.
        """
        if out is None:
            if self.values is None:
                return sampled @ self.unit_weights
            return 1 - (sampled - self.values).square() @ self.unit_weights
        if self.values is None:
            return torch.mv(sampled, self.unit_weights, out=out)
        return torch.mv(sampled.sub_(self.values).square_(), self.unit_weights, out=out).neg_().add_(1)

    def _trilinear(self, R: torch.Tensor, t: torch.Tensor, chunk_bytes: int) -> torch.Tensor:
        tg = self.target
        scale = (2 / (tg.padded_size - 1)).view(1, 3, 1)
        A = self.affine(R, t, 1.0) * scale  # normalised (align_corners=True) coordinates + 1
        volume = tg.padded[None, None]  # (1, 1, X+2, Y+2, Z+2): X, Y, Z are D, H, W
        c = max(1, chunk_bytes // (self.count * _TRILINEAR_BYTES))
        out = []
        for a in A.split(c):
            q = torch.matmul(a, self.homogeneous) - 1  # (c, 3, V) normalised x, y, z
            grid = q.flip(-2).transpose(-1, -2).reshape(1, 1, 1, -1, 3)  # (z, y, x) order
            s = F.grid_sample(volume, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
            out.append(self._reduce(s.reshape(-1, self.count)))
        return torch.cat(out)


def _clamp_to_padded(q: torch.Tensor, shape: tuple[int, int, int]) -> torch.Tensor:
    """Clamp padded voxel coordinates q (..., 3, V) into [0, size + 1] per axis, in place.

    Scalar bounds per axis: a clamp with broadcast tensor bounds is several times slower on the CPU.
    """
    if shape[0] == shape[1] == shape[2]:
        return q.clamp_(0, shape[0] + 1)
    for axis, size in enumerate(shape):
        q.select(-2, axis).clamp_(0, size + 1)
    return q


def _score_regions(points, R, t, occupancy, origin, voxel_size, mode, weights, values, mask, chunk_bytes,
                   block_evaluations) -> torch.Tensor:
    """``score_rigid_motions`` of a batch of regions: padded to (B, V), scored as B x K (region, candidate) pairs."""
    if mode not in MODES:
        raise ConfigError(f"mode: expected one of {MODES}, got {mode!r}")
    if chunk_bytes < 1 or block_evaluations < 1:
        raise ConfigError(f"chunk_bytes and block_evaluations: expected >= 1, got {chunk_bytes}, {block_evaluations}")
    P, valid, W, Val = _padded_regions(points, weights, values, mask)
    B, V = valid.shape
    check_shape("R", R, (B, "K", 3, 3))
    check_shape("t", t, (B, "K", 3))
    if R.shape[1] != t.shape[1]:
        raise ShapeError(f"R (B, K, 3, 3) and t (B, K, 3) need the same K, got {tuple(R.shape)} and {tuple(t.shape)}")
    check_all_finite({"R": R, "t": t})
    origin = torch.as_tensor(origin, dtype=P.dtype, device=P.device)
    check_shape("origin", origin, (3,))
    tg = OccupancyTarget(occupancy, origin, voxel_size, dtype=P.dtype)
    dtype, device = tg.dtype, tg.device
    P, valid, W = P.to(device=device, dtype=dtype), valid.to(device), W.to(device=device, dtype=dtype)
    Val = None if Val is None else Val.to(device=device, dtype=dtype)
    R, t = R.to(device=device, dtype=dtype), t.to(device=device, dtype=dtype)
    K = R.shape[1]
    if B * K == 0 or V == 0:
        return torch.zeros(B, K, device=device, dtype=dtype) + 0 * (R.sum() + t.sum())
    count = valid.sum(1, keepdim=True)  # (B, 1)
    centroid = (P * valid[..., None]).sum(1) / count.clamp_min(1)  # (B, 3)
    d = torch.where(valid[..., None], (P - centroid[:, None]) / tg.voxel_size, 0)  # (B, V, 3) voxel units
    H = torch.cat([d.transpose(1, 2), torch.ones(B, 1, V, device=device, dtype=dtype)], 1)  # (B, 4, V)
    total = W.sum(1, keepdim=True)
    unit = W / total.clamp_min(torch.finfo(dtype).tiny)  # (B, V)
    offset = 1.0 if mode == "trilinear" else 1 + HALF  # padding; + HALF so that floor after clamping rounds half up
    if mode == "nearest":
        R, t = R.detach(), t.detach()
    b = (R @ centroid[:, None, :, None]).squeeze(-1) + t  # (B, K, 3)
    A = torch.cat([R, ((b - tg.origin) / tg.voxel_size + offset)[..., None]], -1)  # (B, K, 3, 4)
    if mode == "trilinear":
        A = A * (2 / (tg.padded_size - 1)).view(3, 1)  # normalised (align_corners=True) coordinates + 1
        volume = tg.padded[None, None]  # (1, 1, X+2, Y+2, Z+2): X, Y, Z are D, H, W
        budget = max(1, chunk_bytes // _TRILINEAR_BYTES)
    else:
        elem = torch.finfo(dtype).bits // 8
        budget = max(1, min(block_evaluations, chunk_bytes // (4 * elem + 8)))
    # blocks of whole regions (one batched matmul of (K 3, 4) @ (4, V) each), or of one
    # region's candidates when a region alone is over the budget
    regions = max(1, budget // (K * V))
    kc = K if regions > 1 or K * V <= budget else max(1, budget // V)
    rows = []
    for b0 in range(0, B, regions):
        Hb, wb = H[b0:b0 + regions], unit[b0:b0 + regions, :, None]  # (r, 4, V), (r, V, 1)
        vb = None if Val is None else Val[b0:b0 + regions, None]  # (r, 1, V)
        parts = []
        for k0 in range(0, K, kc):
            a = A[b0:b0 + regions, k0:k0 + kc]  # (r, c, 3, 4)
            r, c = a.shape[:2]
            q = torch.bmm(a.reshape(r, c * 3, 4), Hb).view(r, c, 3, V)
            if mode == "trilinear":
                grid = (q - 1).flip(-2).transpose(-1, -2).reshape(1, 1, 1, -1, 3)  # (z, y, x) order
                sampled = F.grid_sample(volume, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
                sampled = sampled.view(r, c, V)
            else:
                q = _clamp_to_padded(q, tg.shape).floor_()
                flat = q[:, :, 0] * tg.strides[0] + q[:, :, 1] * tg.strides[1] + q[:, :, 2]  # (r, c, V)
                sampled = tg.lookup.index_select(0, flat.view(-1).to(tg.index_dtype)).view(r, c, V).to(dtype)
            if vb is not None:
                sampled = (sampled - vb).square()
            parts.append(torch.bmm(sampled, wb).squeeze(-1))  # (r, c)
        rows.append(torch.cat(parts, 1))
    scores = torch.cat(rows)
    if Val is not None:
        scores = 1 - scores
    return scores * (total > 0)
