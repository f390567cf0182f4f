"""The scorer of the searches: a band (region plus its empty shell) and a target prepared once, scored two ways.

``_Scorer`` wraps the ``OccupancyTarget`` / ``ScoredRegion`` of ``scoring`` for one search:
the coarse score on the hull as given, the fine one on blurred hulls (``_blur``), the band
of region voxels and the empty shell around them (``_band``), and the checks of what the
public entry points hand it (``_Scorer.build``, ``_check_init``).
"""

from __future__ import annotations

import math
import weakref

import torch
import torch.nn.functional as F

from ..errors import ConfigError, ShapeError, check_all_finite, check_finite, check_shape
from ..grid import VoxelGrid, dilate
from ..motion import RigidMotion
from ..scoring import OccupancyTarget
from .config import MotionSearchConfig


class _Scorer:
    """A band (region plus its empty shell) and a target prepared once, scored two ways.

    Coarse: ``score_mode`` on the target as given. Fine: ``fine_mode`` on a bool target blurred
    by ``fine_blur_voxels``, against the reference hull blurred the same way (sampled at the
    band points), so the fine score compares two smooth fields; a float target (fractions)
    is scored as given against the reference fractions.
    """

    def __init__(self, region, target, grid: VoxelGrid, config: MotionSearchConfig, weights, ref_hull, band=None):
        self.config = config
        dtype = region.dtype
        # band: (points, weights, values) prepared by the caller (the sub-voxel refinement's, on another grid)
        points, weights, values = _band(region, grid, ref_hull, config, weights) if band is None else band
        # a frame's hull serves many searches and is kept; a box carved for one refinement is not
        prepare = OccupancyTarget.cached if band is None else OccupancyTarget
        coarse = prepare(target, grid.origin, grid.voxel_size, dtype=dtype)
        self.full = coarse.region(points, weights, values)
        self.sub = _subsample(coarse, self.full, points, weights, values, config.coarse_max_points)
        self._screen_inputs = (coarse, points, weights, values)  # the 6-D search's first screen, made when asked
        self._screen = None
        # fractions are already smooth below the voxel size; blurring them only loses detail
        sigma = config.fine_blur_voxels if target.dtype == torch.bool else 0.0
        if sigma > 0:
            fine = OccupancyTarget.cached(_blur(target, sigma, dtype), grid.origin, grid.voxel_size, dtype=dtype)
            if ref_hull is not None:
                blurred = OccupancyTarget.cached(_blur(ref_hull.to(target.device), sigma, dtype),
                                                 grid.origin, grid.voxel_size, dtype=dtype)
                values = blurred.sample(points, config.fine_mode)
            # a blurred bool hull samples to values in [0, 1]: only a float reference needs its check
            checked = ref_hull is not None and ref_hull.is_floating_point()
            self.fine_region = fine.region(points, weights, values, validate=checked)
        else:
            self.fine_region = self.full
        self.centroid = self.full.centroid
        self.voxel_size = grid.voxel_size
        self.dtype = dtype
        self.device = target.device

    @classmethod
    def build(cls, region, target, grid, config, weights=None, ref_hull=None) -> _Scorer:
        if not isinstance(grid, VoxelGrid):
            raise ShapeError(f"grid: expected a torchseg.VoxelGrid, got {type(grid).__name__}")
        if not isinstance(config, MotionSearchConfig):
            raise ConfigError(f"config: expected a MotionSearchConfig, got {type(config).__name__}")
        check_shape("region", region, ("V", 3))
        _check_hull("target", target, grid)
        if ref_hull is not None:
            _check_hull("ref_hull", ref_hull, grid)
        if weights is not None:
            check_shape("weights", weights, (region.shape[0],))
        dtype = region.dtype if region.is_floating_point() else torch.float32
        region = region.to(device=target.device, dtype=dtype)
        check_finite("region", region)
        return cls(region, target, grid, config, weights, ref_hull)

    def _score(self, region, motion: RigidMotion, mode: str) -> torch.Tensor:
        c = self.config
        return region.score(motion.R, motion.t, mode, chunk_bytes=c.chunk_bytes, backend=c.backend,
                            block_evaluations=c.block_evaluations)

    def coarse(self, motion: RigidMotion) -> torch.Tensor:
        return self._score(self.sub, motion, self.config.score_mode)

    @property
    def screen(self):
        """The region on a quarter of the coarse points: the first screen of the largest candidate sets (6-D)."""
        if self._screen is None:
            coarse, points, weights, values = self._screen_inputs
            self._screen = _subsample(coarse, self.sub, points, weights, values,
                                      max(1, self.config.coarse_max_points // 4))
        return self._screen

    def screened(self, motion: RigidMotion, keep: int) -> torch.Tensor:
        """The index of the best ``coarse`` score among the ``keep`` best of a coarser subsample (``screen``)."""
        if motion.batch_shape[0] <= keep or self.screen is self.sub:
            return self.coarse(motion).argmax()
        # in candidate order, so that ties go to the first candidate (nearest the guess) as with argmax
        top = self._score(self.screen, motion, self.config.score_mode).topk(keep).indices.sort().values
        return top[self.coarse(RigidMotion(motion.R[top], motion.t[top])).argmax()]

    def fine(self, motion: RigidMotion) -> torch.Tensor:
        return self._score(self.fine_region, motion, self.config.fine_mode)

    def score_one(self, motion: RigidMotion) -> float:
        return float(self._score(self.full, RigidMotion(motion.R[None], motion.t[None]), self.config.score_mode)[0])

    def best_of(self, inits: RigidMotion) -> RigidMotion:
        """The best-scoring of guesses (M,); the first on ties."""
        if inits.batch_shape[0] == 1:
            return inits[0]
        return _pick(inits, self.fine(inits).argmax())


def _subsample(target, whole, points, weights, values, most: int):
    """``whole`` (the region of all ``points``) where it has at most ``most`` points, else the region of an even
    subsample of them (already checked with ``whole``)."""
    V = points.shape[0]
    stride = -(-V // most) if V else 1
    if stride == 1:
        return whole
    return target.region(points[::stride], None if weights is None else weights[::stride], values[::stride],
                         validate=False)


def _blur(occupancy: torch.Tensor, sigma: float, dtype: torch.dtype) -> torch.Tensor:
    """Separable Gaussian blur (sigma in voxels) of an occupancy (X, Y, Z) in ``dtype``, zero outside the grid.

    A search blurs the same hulls again and again (every segment, every frame): the last
    few results are kept, keyed by the very tensor object and its version counter.
    """
    key = (id(occupancy), occupancy._version, float(sigma), dtype)
    hit = _BLURRED.get(key)
    if hit is not None and hit[0]() is occupancy:
        return hit[1]
    out = _blur_uncached(occupancy.to(dtype), sigma)
    if len(_BLURRED) >= _BLUR_CACHE_SIZE:
        _BLURRED.pop(next(iter(_BLURRED)))
    _BLURRED[key] = (weakref.ref(occupancy), out)
    return out


_BLUR_CACHE_SIZE = 16
_BLURRED: dict = {}


def _blur_uncached(occupancy: torch.Tensor, sigma: float) -> torch.Tensor:
    r = max(1, int(math.ceil(3 * sigma)))
    x = torch.arange(-r, r + 1, device=occupancy.device, dtype=occupancy.dtype)
    g = torch.exp(-x.square() / (2 * sigma**2))
    g = g / g.sum()
    v = occupancy[None, None]
    v = F.conv3d(F.pad(v, (0, 0, 0, 0, r, r)), g.view(1, 1, -1, 1, 1))
    v = F.conv3d(F.pad(v, (0, 0, r, r, 0, 0)), g.view(1, 1, 1, -1, 1))
    v = F.conv3d(F.pad(v, (r, r, 0, 0, 0, 0)), g.view(1, 1, 1, 1, -1))
    return v[0, 0].clamp(0, 1)


def _check_hull(name: str, hull, grid: VoxelGrid) -> None:
    check_shape(name, hull, grid.shape)
    if hull.dtype != torch.bool and not hull.is_floating_point():
        raise ShapeError(f"{name}: expected dtype bool (or float occupancy in [0, 1]), got {hull.dtype}")


def _band(region, grid: VoxelGrid, ref_hull, config: MotionSearchConfig, weights):
    """Scored points (B, 3), weights (B,) or None and values (B,): the region, then its empty shell.

    A region point should find the occupancy the reference hull has there (1 for a bool
    hull); the voxels within ``config.shell_voxels`` of the region that the reference hull
    leaves empty should stay empty. Voxels of the hull outside the region belong to other
    segments and are left out.
    """
    V = region.shape[0]
    device, dtype = region.device, region.dtype
    if ref_hull is None:
        return region, weights, torch.ones(V, device=device, dtype=dtype)
    ref_hull = ref_hull.to(device)
    size = torch.tensor(grid.shape, device=device)
    idx = torch.minimum(grid.voxel_of(region).clamp_min(0), size - 1)
    values = torch.ones(V, device=device, dtype=dtype)
    if ref_hull.is_floating_point():
        values = ref_hull[idx.unbind(-1)].to(dtype).clamp(0, 1)
        occupied = ref_hull >= 0.5
    else:
        occupied = ref_hull
    r = config.shell_voxels
    if r == 0 or V == 0:
        return region, weights, values
    # the shell lies within r voxels of the region: dilate inside the region's box grown by r only
    lo = (idx.min(0).values - r).clamp_min(0)
    hi = torch.minimum(idx.max(0).values + r + 1, size)
    x0, y0, z0, x1, y1, z1 = torch.cat([lo, hi]).tolist()  # one sync for the box
    mask = torch.zeros((x1 - x0, y1 - y0, z1 - z0), dtype=torch.bool, device=device)
    mask[(idx - lo).unbind(-1)] = True
    grown = dilate(mask, r)
    shell = grown & ~mask & ~occupied[x0:x1, y0:y1, z0:z1]
    shell_idx = shell.nonzero() + lo
    shell_points = grid.index_to_world(shell_idx.to(dtype))
    shell_values = torch.zeros(shell_points.shape[0], device=device, dtype=dtype)
    if ref_hull.is_floating_point():
        shell_values = ref_hull[shell_idx.unbind(-1)].to(dtype).clamp(0, 1)
    if weights is not None:
        shell_w = torch.full((shell_points.shape[0],), config.shell_weight, device=device, dtype=dtype)
        weights = torch.cat([weights.to(device=device, dtype=dtype), shell_w])
    elif config.shell_weight != 1:
        weights = torch.cat([torch.ones(V, device=device, dtype=dtype),
                             torch.full((shell_points.shape[0],), config.shell_weight, device=device, dtype=dtype)])
    return torch.cat([region, shell_points]), weights, torch.cat([values, shell_values])



def _check_init(init, scorer: _Scorer) -> RigidMotion:
    if init is None:
        return RigidMotion.identity(1, device=scorer.device, dtype=scorer.dtype)
    if not isinstance(init, RigidMotion):
        raise ShapeError(f"init: expected a RigidMotion, got {type(init).__name__}")
    if init.R.ndim == 2:
        init = RigidMotion(init.R[None], init.t[None])
    if init.R.ndim != 3 or init.batch_shape[0] < 1:
        raise ShapeError(f"init: expected a RigidMotion of batch shape () or (M,), got {tuple(init.batch_shape)}")
    check_all_finite({"init.R": init.R, "init.t": init.t})
    return init.to(device=scorer.device, dtype=scorer.dtype)


def _pick(motions: RigidMotion, index: torch.Tensor) -> RigidMotion:
    """motions[index] () for a 0-dim index tensor, gathered on the device (indexing by a 0-dim tensor syncs)."""
    i = index.reshape(1)
    return RigidMotion(motions.R.index_select(0, i)[0], motions.t.index_select(0, i)[0])
