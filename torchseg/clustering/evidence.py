"""The pair evidence: the tracks over the folded frames (``_Series``), the accumulated pair
sums (``_PairState``, folded in by ``_fold``), the rigidity ratio and its chi-square quantiles, and
the per-cluster evidence of the result (``_evidence``)."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

from ..triangulation import Tracks
from .config import ClusteringConfig


@functools.lru_cache(maxsize=64)
def _chi2_quantile_table(nu_max: int, sigmas: float) -> torch.Tensor:
    """(nu_max + 1,) float64: the chi-square quantiles q(nu) at the two-sided tail of ``sigmas``
    standard deviations, q(0) = inf (no degree of freedom: nothing can be rejected)."""
    p = math.erfc(sigmas / math.sqrt(2))
    nu = torch.arange(1, nu_max + 1, dtype=torch.float64)
    hi = nu + 4 * sigmas * (2 * nu).sqrt() + 4 * sigmas**2
    while bool((low := torch.special.gammaincc(nu / 2, hi / 2) > p).any()):
        hi = torch.where(low, hi * 2, hi)  # each bracket its own: a quantile does not depend on nu_max
    lo = torch.zeros_like(hi)
    for _ in range(100):  # bisection on the upper tail: 2^-100 of the bracket
        mid = (lo + hi) / 2
        above = torch.special.gammaincc(nu / 2, mid / 2) > p
        lo, hi = torch.where(above, mid, lo), torch.where(above, hi, mid)
    return torch.cat([torch.tensor([float("inf")], dtype=torch.float64), (lo + hi) / 2])


def _chi2_quantiles(nu_max: int, sigmas: float, device, dtype) -> torch.Tensor:
    return _chi2_quantile_table(max(nu_max, 1), float(sigmas)).to(device=device, dtype=dtype)


class _Sums(NamedTuple):
    """The joint test's sums of one point against one member layout over the first ``k`` folded frames: the
    precisions A (M, M), b (M,) = sum P delta, c () = sum delta P delta, the first observed distances ref (M,),
    which members were ever observed (M,) and the observed distances n ()."""

    k: int
    A: torch.Tensor
    b: torch.Tensor
    c: torch.Tensor
    ref: torch.Tensor
    seen: torch.Tensor
    n: torch.Tensor


@dataclass(frozen=True)
class _JointSums:
    """The joint test's sums (``_Sums``) per point and member layout, key (p, *members), kept from fold to fold: a
    fold adds its own frame, where the test over k frames would otherwise sum all k again. Valid for the tracks
    ``points`` folded in the order ``frames``; entries are replaced, never changed, so that an earlier result
    folded on differently keeps its own."""

    points: torch.Tensor
    frames: tuple[int, ...]
    floor_var: float
    entries: dict[tuple[int, ...], _Sums]

    @classmethod
    def following(cls, earlier: _JointSums | None, tracks: Tracks, done: tuple[int, ...], frames: tuple[int, ...],
                  config: ClusteringConfig) -> _JointSums:
        """The sums for folding ``frames`` (the folded ``done`` first): ``earlier``'s, where it was kept for the
        same tracks, the same folded frames and the same floor variance, else none yet."""
        same = (earlier is not None and earlier.points is tracks.points and earlier.frames == done
                and earlier.floor_var == config.floor_variance)
        return cls(tracks.points, frames, config.floor_variance, dict(earlier.entries) if same else {})


@dataclass(frozen=True)
class _Series:
    """The tracks over the folded frames, in folding order: points (k, N, 3) zero where absent,
    covariances (k, N, 3, 3) zero where absent, present (k, N), and the floor variance."""

    X: torch.Tensor
    cov: torch.Tensor
    present: torch.Tensor
    floor_var: float
    sums: _JointSums | None = None
    """The joint test's sums kept from earlier folds of these frames (None: summed over every frame)."""

    @classmethod
    def of(cls, tracks: Tracks, frames, config: ClusteringConfig, sums: _JointSums | None = None) -> _Series:
        idx = torch.tensor(list(frames), dtype=torch.long, device=tracks.device)
        pres = tracks.present[idx]
        X = torch.where(pres[..., None], tracks.points[idx], 0.0)
        cov = torch.where(pres[..., None, None], tracks.covariances()[idx], 0.0)
        return cls(X, cov, pres, config.floor_variance, sums)

    def pairs(self, t: slice, i: torch.Tensor, j: torch.Tensor):
        """Distances d, variances s^2 and presence of pairs (i, j) (any equal shapes, -1 for none)
        over frames t: each (m, *shape)."""
        valid = (i >= 0) & (j >= 0) & (i != j)
        i, j = i.clamp_min(0), j.clamp_min(0)
        X, cov, pres = self.X[t], self.cov[t], self.present[t]
        diff = X[:, i] - X[:, j]  # (m, *shape, 3)
        d = diff.norm(dim=-1)
        u = diff / d.clamp_min(torch.finfo(d.dtype).tiny)[..., None]
        var = torch.einsum("...a,...ab,...b->...", u, cov[:, i] + cov[:, j], u) + self.floor_var
        return d, var, pres[:, i] & pres[:, j] & valid


@dataclass(frozen=True)
class _PairState:
    """Accumulated pair evidence (N, N) each, see ``PointClusters``."""

    anchor: torch.Tensor
    anchor_var: torch.Tensor
    ratio: torch.Tensor
    pair_frames: torch.Tensor
    pair_weight: torch.Tensor
    pair_offset: torch.Tensor
    pair_square: torch.Tensor

    FIELDS = ("anchor", "anchor_var", "ratio", "pair_frames", "pair_weight", "pair_offset", "pair_square")


def _ratio(weight, offset, square, count, quantiles):
    """The rigidity statistic sqrt(chi2 / q(n - 1)) of pair sums (any shape); NaN below 2 frames."""
    chi2 = (square - offset.square() / weight.clamp_min(torch.finfo(weight.dtype).tiny)).clamp_min(0)
    q = quantiles[(count - 1).clamp(0, quantiles.shape[0] - 1)]
    return torch.where(count >= 2, (chi2 / q).sqrt(), float("nan"))


def _fold(series: _Series, start: int, m: int, state: _PairState, quantiles, config: ClusteringConfig):
    """Fold series frames start .. start + m - 1 into the pair state.

    Returns the new state, and after each frame the ratio (m, N, N) and whether each pair
    has been present together (m, N, N).
    """
    N = series.X.shape[1]
    idx = torch.arange(N, device=series.X.device)
    D, V, both = series.pairs(slice(start, start + m), idx[:, None], idx[None, :])  # (m, N, N)
    had = torch.isfinite(state.anchor)
    first = both.to(torch.uint8).argmax(0)  # (N, N) first frame of the chunk with both present
    new = ~had & both.any(0)
    anchor = torch.where(new, D.gather(0, first[None]).squeeze(0), state.anchor)
    anchor_var = torch.where(new, V.gather(0, first[None]).squeeze(0), state.anchor_var)
    w = torch.where(both, 1 / V, 0.0)
    delta = torch.where(both, D - torch.nan_to_num(anchor), 0.0)
    weight = state.pair_weight + w.cumsum(0)
    offset = state.pair_offset + (w * delta).cumsum(0)
    square = state.pair_square + (w * delta.square()).cumsum(0)
    count = state.pair_frames + both.long().cumsum(0)
    q = torch.nan_to_num(_ratio(weight, offset, square, count, quantiles), nan=float("-inf"))
    q = torch.maximum(torch.cummax(q, 0).values, torch.nan_to_num(state.ratio, nan=float("-inf")))
    ratios = torch.where(torch.isinf(q), float("nan"), q)
    step = torch.arange(m, device=D.device)[:, None, None]
    together = had | (new & (step >= first))  # (m, N, N) anchored by each frame
    state = _PairState(anchor, anchor_var, ratios[-1], count[-1], weight[-1], offset[-1], square[-1])
    return state, ratios, together


def _link(ratio: torch.Tensor, together: torch.Tensor) -> torch.Tensor:
    """The ratios (N, N) the partition uses: 0 for pairs present together but not compared yet
    (no deviation seen: rigid so far), NaN for pairs never present together (no evidence)."""
    return torch.where(torch.isfinite(ratio), ratio, torch.where(together, 0.0, float("nan")))


def _evidence(series: _Series, cols: list[int], groups: list[tuple[int, ...]], state: _PairState,
              config: ClusteringConfig):
    """Per group and series frame in cols (m,): max deviation (G, m), max ratio (G, m), members present (G, m)."""
    dev = series.X.device
    sel = torch.tensor([i for g in groups for i in g], device=dev)
    lab = torch.tensor([s for s, g in enumerate(groups) for _ in g], device=dev)
    G, m = len(groups), len(cols)
    idx = torch.tensor(cols, device=dev)
    sub = _Series(series.X[idx][:, sel], series.cov[idx][:, sel], series.present[idx][:, sel], series.floor_var)
    M = sel.numel()
    ar = torch.arange(M, device=dev)
    D, V, both = sub.pairs(slice(None), ar[:, None], ar[None, :])  # (m, M, M)
    A, AV = state.anchor[sel][:, sel], state.anchor_var[sel][:, sel]
    same = lab[:, None] == lab[None, :]
    both = both & same & torch.isfinite(A)
    d = (D - A).abs()
    ratio = d / (config.threshold_sigmas * (V + AV).sqrt())
    ninf = float("-inf")
    pair_group = lab[:, None].expand_as(same).reshape(-1)  # (M * M,)
    out = []
    for value in (d, ratio):
        v = torch.where(both, value, ninf).reshape(m, -1)
        g = torch.full((m, G), ninf, device=dev, dtype=v.dtype).scatter_reduce(
            1, pair_group[None].expand(m, -1).contiguous(), v, "amax")
        out.append(torch.where(torch.isinf(g), float("nan"), g).T)
    count = torch.zeros(m, G, dtype=torch.long, device=dev).index_add(1, lab, sub.present.long())
    return out[0], out[1], count.T
