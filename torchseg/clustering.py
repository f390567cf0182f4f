"""Rigidity clusters of observation points, folded in frame by frame.

Evidence. The distance d_ij(t) of a pair present together in folded frame t has the
variance ``s_ij(t)^2 = u^T (Sigma_i(t) + Sigma_j(t)) u + floor_m^2 / (2 k^2)``: the 3-D
covariances of the two points (``Tracks.covariances()``, from triangulation) projected
on the unit vector u joining them (only that component changes a distance), plus a
term for what the noise model misses, sized so that a change of ``floor_m`` between
two noise-free frames is exactly at the threshold (k = ``threshold_sigmas``). A rigid
pair has a constant distance, so over its n common frames

    chi2_ij = sum_t (d_ij(t) - dbar_ij)^2 / s_ij(t)^2,   dbar_ij the weighted mean,

is chi-square with n - 1 degrees of freedom. The pair's *ratio* is
``sqrt(chi2_ij / q(n - 1))``, q the chi-square quantile at the two-sided tail
probability of k standard deviations (for two frames: ``|d(t) - d(a)| / (k s)``, the
k-sigma test on the change), maximised over the folded prefixes so that a pair once
found non-rigid stays so. Evidence accumulates: a pair whose distance is off by 2-3
sigma in many frames is non-rigid although no single frame is. The sums are kept
relative to the pair's *anchor*, its distance in the first folded frame with both
present (float32 accuracy). A pair present together in one frame only counts as rigid
so far (ratio 0); a pair never present together has no evidence at all.

Fit of a point to a cluster. Pairs alone cannot place a point near a joint, or on a
segment that moves little relative to its neighbour: it stays rigid with both. The
joint test is the generalised least-squares chi-square of "p's distances to all
members of C are constant" over the folded frames: the distances share p's noise, so
per frame their covariance is ``U Sigma_p U^T + diag(s_c^2)`` (U the unit vectors to
the members), not diagonal. C is *open* for p while no pair of p with a member is
non-rigid and that chi-square stays below its k-sigma quantile (the same tail as the
pair test); otherwise C *rejects* p.

Best partition. From all the evidence so far, the partition that explains it with the
fewest mutually rigid clusters: complete linkage on the pair ratios cut at 1 (unlike
single linkage, a point near a joint, rigid with both segments, cannot chain them),
then points rigid with several clusters are moved to the one they fit best (the joint
test's ``(chi2 - dof) / sqrt(2 dof)``), a cluster whose every member fits elsewhere is
dissolved, clusters whose union is mutually rigid merge; a point seen only while two
of its candidate clusters had not moved apart is left out. It may move points from
frame to frame, so it only *proposes*; the clusters follow it as far as the evidence
has decided.

Clusters only split. Every point is decided (in a cluster) or undecided (label -1).
After each folded frame:

1. Split: a cluster that now holds a non-rigid pair returns all its points to the
   undecided pool.
2. Join: an undecided point joins a cluster once that cluster is the only open one
   among those it may join, it was present with a member, the best partition puts it
   with all the members, and no *homeless* point (one that every cluster rejects)
   rigid with it is rejected by that cluster (the two may be a segment that has not
   moved against the cluster yet). Newcomers of one cluster must be rigid with each
   other (else the best fitting one enters), so clusters stay mutually rigid.
3. Form: homeless points, grouped as the best partition groups them (complete linkage
   within its clusters), found new clusters: each point once no other new group is
   open for it and no homeless point of another group, rigid with it and itself open
   for more than its own group, is rejected by its group. Steps 2 and 3 repeat until
   nothing moves.

A point *may join* a cluster only if none of its members was in a different cluster
than the point at the previous frame, so each partition of the decided points refines
the previous one: clusters never merge. A point rejected by every cluster only because
of that waits in the pool for a frame instead of founding a cluster. A point rigid
with several clusters stays undecided, label -1 and ``ambiguous``, until the evidence
rejects all but one; one seen only while the segments were in one relative pose stays
so for good. The reference frame alone gives one cluster of all points present in it;
points never present with another have label -1 and are not ambiguous. The result
depends only on the folded frames and their order: ``cluster_points`` folds them one
by one exactly as repeated ``update_clusters`` calls would.
"""

from __future__ import annotations

import functools
import math
import operator
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace

import torch

from .errors import ShapeError, check_number
from .triangulation import Tracks


@dataclass(frozen=True)
class ClusteringConfig:
    """Tunables of the rigidity clustering stage."""

    threshold_sigmas: float = 4.0
    """a pair is non-rigid once its distances vary more than noise would at this many sigma (chi-square, all frames)"""
    floor_m: float = 0.002
    """change (m) between two frames that flags a pair of noise-free points: covers what the noise model misses"""
    chunk_bytes: int = 256 * 2**20
    """memory budget (bytes) of the (frames, N, N) pair intermediates of one chunk of frames"""

    def __post_init__(self):
        check_number("clustering.threshold_sigmas", self.threshold_sigmas, above=0)
        check_number("clustering.floor_m", self.floor_m, above=0)
        check_number("clustering.chunk_bytes", self.chunk_bytes, integer=True, minimum=1)

    @property
    def floor_variance(self) -> float:
        """The variance (m^2) added to every distance for what the noise model misses."""
        return self.floor_m**2 / (2 * self.threshold_sigmas**2)


@dataclass(frozen=True)
class PointClusters:
    """Rigidity clusters of N points after folding k frames (``frames[0]`` is the reference).

    - ``labels`` (N,) long: cluster index; -1 for an undecided point (rigid with several
      clusters so far) or one never present with another.
    - ``ambiguous`` (N,) bool: undecided points with evidence (label -1), and decided points
      for which another cluster is open too (near a joint: not rejected by the pair or the
      joint test, though ruled out when the point was placed).
    - ``clusters`` (S,) tuples of point indices, ascending; clusters ordered by first index.
    - ``parents`` (S,): index of the cluster (in the input of the update that made this
      result) most of its points came from, -1 for a cluster of points undecided there.
    - Evidence per cluster and folded frame: ``max_deviation`` (S, k) m, the largest
      ``|d(t) - d(anchor)|`` over member pairs present in frame t (NaN: no such pair);
      ``max_ratio`` (S, k), the same pairs' largest ``|d(t) - d(anchor)| / (k s)`` with
      s^2 the summed distance variance of the two frames (the two-frame test; the
      rigidity test accumulates all frames, so a single frame may exceed 1);
      ``members_present`` (S, k) long.
    - Pair state (N, N), for further updates: ``anchor`` distance and ``anchor_var`` (its
      variance s^2) NaN where never present together; ``pair_frames`` the folded frames
      with both present; ``pair_weight`` sum of 1 / s^2, ``pair_offset`` sum of
      (d - anchor) / s^2, ``pair_square`` sum of (d - anchor)^2 / s^2 over them (0 where
      never together); ``ratio`` the rigidity statistic (largest
      ``sqrt(chi2 / q(n - 1))`` so far), NaN where never compared.
    """

    labels: torch.Tensor
    ambiguous: torch.Tensor
    clusters: tuple[tuple[int, ...], ...]
    parents: tuple[int, ...]
    frames: tuple[int, ...]
    max_deviation: torch.Tensor
    max_ratio: torch.Tensor
    members_present: torch.Tensor
    anchor: torch.Tensor
    anchor_var: torch.Tensor
    ratio: torch.Tensor
    point_ids: tuple[str, ...] | None = None
    pair_frames: torch.Tensor | None = None
    pair_weight: torch.Tensor | None = None
    pair_offset: torch.Tensor | None = None
    pair_square: torch.Tensor | None = None

    @property
    def reference_frame(self) -> int:
        return self.frames[0]

    @property
    def num_points(self) -> int:
        return self.labels.shape[0]

    def cluster_point_ids(self) -> tuple[tuple[str, ...], ...]:
        """The clusters as point ids (needs ``point_ids``)."""
        if self.point_ids is None:
            raise ShapeError("point_ids: expected the tracks' point ids, got None")
        return tuple(tuple(self.point_ids[i] for i in c) for c in self.clusters)

    def to(self, device) -> PointClusters:
        names = ("labels", "ambiguous", "max_deviation", "max_ratio", "members_present", "anchor", "anchor_var",
                 "ratio", "pair_frames", "pair_weight", "pair_offset", "pair_square")
        moved = {k: getattr(self, k).to(device) for k in names if getattr(self, k) is not None}
        return replace(self, **moved)


def cluster_points(
    tracks: Tracks,
    frames: Sequence[int] | None = None,
    reference_frame: int = 0,
    config: ClusteringConfig | None = None,
) -> PointClusters:
    """Cluster the points of tracks (points (F, N, 3)) by rigidity over ``frames``.

    The reference frame is folded first, then ``frames`` (default: every other frame in
    order) one after the other, exactly as repeated ``update_clusters`` calls would.
    """
    config = config or ClusteringConfig()
    _check_tracks(tracks)
    F, N = tracks.frames, tracks.num_points
    reference_frame = _frame("reference_frame", reference_frame, F)
    if frames is None:
        frames = [f for f in range(F) if f != reference_frame]
    dev, dt = tracks.device, tracks.points.dtype
    nan = torch.full((N, N), float("nan"), device=dev, dtype=dt)
    zero = torch.zeros(N, N, device=dev, dtype=dt)
    empty = PointClusters(
        labels=torch.full((N,), -1, dtype=torch.long, device=dev),
        ambiguous=torch.zeros(N, dtype=torch.bool, device=dev), clusters=(), parents=(), frames=(),
        max_deviation=torch.zeros(0, 0, device=dev, dtype=dt), max_ratio=torch.zeros(0, 0, device=dev, dtype=dt),
        members_present=torch.zeros(0, 0, dtype=torch.long, device=dev),
        anchor=nan, anchor_var=nan.clone(), ratio=nan.clone(), point_ids=tracks.point_ids,
        pair_frames=torch.zeros(N, N, dtype=torch.long, device=dev), pair_weight=zero,
        pair_offset=zero.clone(), pair_square=zero.clone(),
    )
    return update_clusters(empty, tracks, [reference_frame, *frames], config)


def update_clusters(
    clusters: PointClusters,
    tracks: Tracks,
    frames: int | Sequence[int],
    config: ClusteringConfig | None = None,
) -> PointClusters:
    """Fold more frames (an int or a sequence, in order) of the same tracks into clusters.

    ``tracks`` must be the tracks the clusters were built from (possibly with more frames)
    and ``config`` the same. The clusters of the result refine those of ``clusters`` (see
    the module docstring); undecided points may join them.
    """
    config = config or ClusteringConfig()
    if not isinstance(clusters, PointClusters):
        raise ShapeError(f"clusters: expected PointClusters, got {type(clusters).__name__}")
    _check_tracks(tracks)
    F, N = tracks.frames, tracks.num_points
    if clusters.num_points != N:
        raise ShapeError(f"tracks: expected {clusters.num_points} points like the clusters, got {N}")
    if clusters.pair_frames is None:
        raise ShapeError("clusters: expected the pair state (pair_frames, ...) of cluster_points, got None")
    frames = [_frame("frames", f, F) for f in (frames if isinstance(frames, Iterable) else [frames])]
    seen = set(clusters.frames)
    for f in frames:
        if f in seen:
            raise ShapeError(f"frames: expected frames not folded yet, got {f} twice (folded: {clusters.frames})")
        seen.add(f)
    dev, dt = tracks.device, tracks.points.dtype
    labels = clusters.labels.to(dev)
    state = _PairState(*(getattr(clusters, k).to(dev, dt if k != "pair_frames" else None) for k in _PairState.FIELDS))
    all_frames = (*clusters.frames, *frames)
    series = _Series.of(tracks, all_frames, config)
    # the joint test has up to k frames x N members of degrees of freedom
    quantiles = _chi2_quantiles(len(all_frames) * max(N, 1), config.threshold_sigmas, dev, dt)

    per_frame = max(1, config.chunk_bytes // max(1, 48 * N * N * tracks.points.element_size()))
    link = _link(state.ratio, torch.isfinite(state.anchor))
    done = len(clusters.frames)
    for s in range(0, len(frames), per_frame):
        chunk = frames[s : s + per_frame]
        state, ratios, together = _fold(series, done, len(chunk), state, quantiles, config)
        for t in range(len(chunk)):  # the partition follows the evidence frame by frame
            link = _link(ratios[t], together[t])
            labels = _step(labels, link, series, done + t + 1, quantiles, config)
        done += len(chunk)
        del ratios, together

    groups, labels = _canonical(labels)
    prev = clusters.labels.to(dev)
    parents = tuple(_majority(prev[list(g)]) for g in groups)
    old = {g: i for i, g in enumerate(clusters.clusters)}
    S, k = len(groups), len(all_frames)
    max_dev = torch.full((S, k), float("nan"), device=dev, dtype=dt)
    max_ratio = torch.full_like(max_dev, float("nan"))
    present = torch.zeros(S, k, dtype=torch.long, device=dev)
    kept = [s for s, g in enumerate(groups) if g in old]
    fresh = [s for s, g in enumerate(groups) if g not in old]
    if kept and clusters.frames:
        src = torch.tensor([old[groups[s]] for s in kept], device=dev)
        dst = torch.tensor(kept, device=dev)
        k0 = len(clusters.frames)
        max_dev[dst, :k0] = clusters.max_deviation.to(dev, dt)[src]
        max_ratio[dst, :k0] = clusters.max_ratio.to(dev, dt)[src]
        present[dst, :k0] = clusters.members_present.to(dev)[src]
    for rows, cols in ((kept, list(range(len(clusters.frames), k))), (fresh, list(range(k)))):
        for s in range(0, len(cols) if rows else 0, per_frame):
            part = cols[s : s + per_frame]
            ev = _evidence(series, part, [groups[g] for g in rows], state, config)
            r = torch.tensor(rows, device=dev)[:, None]
            c = torch.tensor(part, device=dev)[None, :]
            max_dev[r, c], max_ratio[r, c], present[r, c] = ev
    decided = labels >= 0
    fit, together = _fit(link, labels, decided, series, k, quantiles, config)
    own = labels[:, None] == torch.arange(fit.shape[1], device=dev)
    ambiguous = torch.where(decided, ((fit <= 1) & together & ~own).any(1), torch.isfinite(link).any(1))
    return PointClusters(
        labels=labels, ambiguous=ambiguous, clusters=groups, parents=parents, frames=all_frames,
        max_deviation=max_dev, max_ratio=max_ratio, members_present=present, anchor=state.anchor,
        anchor_var=state.anchor_var, ratio=state.ratio, point_ids=tracks.point_ids,
        pair_frames=state.pair_frames, pair_weight=state.pair_weight, pair_offset=state.pair_offset,
        pair_square=state.pair_square,
    )


# internals ---------------------------------------------------------------------------
def _frame(name: str, f, F: int) -> int:
    try:
        i = operator.index(f)
    except TypeError:
        i = None
    if i is None or not 0 <= i < F:
        raise ShapeError(f"{name}: expected integers in [0, {F}), got {f!r}")
    return i


def _check_tracks(tracks: Tracks) -> None:
    if not isinstance(tracks, Tracks):
        raise ShapeError(f"tracks: expected torchseg.triangulation.Tracks, got {type(tracks).__name__}")
    bad = tracks.present & ~(torch.isfinite(tracks.points).all(-1) & torch.isfinite(tracks.sigma)
                             & (tracks.sigma >= 0))
    if tracks.covariance is not None:
        bad = bad | (tracks.present & ~torch.isfinite(tracks.covariance).flatten(-2).all(-1))
    if bool(bad.any()):
        f, n = bad.nonzero()[0].tolist()
        raise ShapeError(f"tracks: expected finite points, sigma >= 0 and covariance where present, got point "
                         f"{tracks.points[f, n].tolist()}, sigma {float(tracks.sigma[f, n])} at frame {f}, point {n}")


@functools.lru_cache(maxsize=64)
def _chi2_quantile_table(nu_max: int, sigmas: float) -> torch.Tensor:
    """(nu_max + 1,) float64: the chi-square quantiles q(nu) at the two-sided tail of ``sigmas``
    standard deviations, q(0) = inf (no degree of freedom: nothing can be rejected)."""
    p = math.erfc(sigmas / math.sqrt(2))
    nu = torch.arange(1, nu_max + 1, dtype=torch.float64)
    hi = nu + 4 * sigmas * (2 * nu).sqrt() + 4 * sigmas**2
    while bool((torch.special.gammaincc(nu / 2, hi / 2) > p).any()):
        hi = hi * 2
    lo = torch.zeros_like(hi)
    for _ in range(100):  # bisection on the upper tail: 2^-100 of the bracket
        mid = (lo + hi) / 2
        above = torch.special.gammaincc(nu / 2, mid / 2) > p
        lo, hi = torch.where(above, mid, lo), torch.where(above, hi, mid)
    return torch.cat([torch.tensor([float("inf")], dtype=torch.float64), (lo + hi) / 2])


def _chi2_quantiles(nu_max: int, sigmas: float, device, dtype) -> torch.Tensor:
    return _chi2_quantile_table(max(nu_max, 1), float(sigmas)).to(device=device, dtype=dtype)


@dataclass(frozen=True)
class _Series:
    """The tracks over the folded frames, in folding order: points (k, N, 3) zero where absent,
    covariances (k, N, 3, 3) zero where absent, present (k, N), and the floor variance."""

    X: torch.Tensor
    cov: torch.Tensor
    present: torch.Tensor
    floor_var: float

    @classmethod
    def of(cls, tracks: Tracks, frames, config: ClusteringConfig) -> _Series:
        idx = torch.tensor(list(frames), dtype=torch.long, device=tracks.device)
        pres = tracks.present[idx]
        X = torch.where(pres[..., None], tracks.points[idx], 0.0)
        cov = torch.where(pres[..., None, None], tracks.covariances()[idx], 0.0)
        return cls(X, cov, pres, config.floor_variance)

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


def _linkage(ratio: torch.Tensor, node: torch.Tensor | None = None, fixed: torch.Tensor | None = None):
    """Complete linkage of items (M,) starting from groups ``node`` (M,) in 0..G-1, cut at ratio 1.

    ``ratio`` (M, M), NaN where unknown (inf: kept apart); ``fixed`` (G,) bool marks groups that may not
    merge with one another. ``node`` None: every item starts alone, none fixed. Returns
    the final group of every item (M,), in 0..G-1.
    """
    known = ~torch.isnan(ratio)
    r = torch.where(known, ratio, float("-inf"))
    M = r.shape[0]
    if node is None:
        node = torch.arange(M, device=r.device)
        fixed = torch.zeros(M, dtype=torch.bool, device=r.device)
        Dn, Kn = r.clone(), known.clone()
    else:
        G = fixed.shape[0]
        # scatter_reduce is very slow on CPU with a stride-0 (expanded) index: materialise it
        rows = node[:, None].expand_as(r).contiguous()
        cols = node[None, :].expand(G, -1).contiguous()
        Dn = torch.full((G, M), float("-inf"), device=r.device, dtype=r.dtype).scatter_reduce(0, rows, r, "amax")
        Dn = torch.full((G, G), float("-inf"), device=r.device, dtype=r.dtype).scatter_reduce(
            1, cols, Dn, "amax")  # (G, G) worst ratio between groups
        Kn = torch.zeros(G, M, dtype=torch.uint8, device=r.device).scatter_reduce(
            0, rows, known.to(torch.uint8), "amax")
        Kn = torch.zeros(G, G, dtype=torch.uint8, device=r.device).scatter_reduce(1, cols, Kn, "amax").bool()
    G = fixed.shape[0]
    fixed = fixed.clone()
    active = torch.ones(G, dtype=torch.bool, device=r.device)
    eye = torch.eye(G, dtype=torch.bool, device=r.device)
    inf = torch.tensor(float("inf"), device=r.device, dtype=r.dtype)

    def cost_rows(Dr, Kr, fr):
        allowed = Kr & active & ~(fr[:, None] & fixed[None, :])
        return torch.where(allowed, Dr, inf)

    cost = torch.where(eye, inf, cost_rows(Dn, Kn, fixed))
    group = torch.arange(G, device=r.device)
    for _ in range(G - 1):  # one merge per step: a loop over clusters, each step vectorised
        best = int(cost.argmin())
        a, b = divmod(best, G)
        if not bool(cost[a, b] <= 1):
            break
        a, b = min(a, b), max(a, b)
        Dn[a] = torch.maximum(Dn[a], Dn[b])
        Dn[:, a] = Dn[a]
        Kn[a] = Kn[a] | Kn[b]
        Kn[:, a] = Kn[a]
        fixed[a] = fixed[a] | fixed[b]
        active[b] = False
        group = torch.where(group == b, a, group)
        row = cost_rows(Dn[a : a + 1], Kn[a : a + 1], fixed[a : a + 1])[0]
        row[a] = inf
        cost[a], cost[:, a] = row, row
        cost[b], cost[:, b] = inf, inf
    return group[node]


def _link(ratio: torch.Tensor, together: torch.Tensor) -> torch.Tensor:
    """The ratios (N, N) the partition uses: 0 for pairs present together but not compared yet
    (no deviation seen: rigid so far), NaN for pairs never present together (no evidence)."""
    return torch.where(torch.isfinite(ratio), ratio, torch.where(together, 0.0, float("nan")))


def _members(labels: torch.Tensor, G: int) -> torch.Tensor:
    """(G, M) the point indices of each cluster, ascending, padded with -1 (M the largest cluster)."""
    ok = labels >= 0
    order = torch.argsort(torch.where(ok, labels, G), stable=True)
    lab = labels[order]
    counts = torch.bincount(labels[ok], minlength=G)
    M = int(counts.max()) if G else 0
    starts = torch.cumsum(counts, 0) - counts
    n_ok = int(ok.sum())
    slot = torch.arange(n_ok, device=labels.device) - starts[lab[:n_ok]]
    out = torch.full((G, max(M, 1)), -1, dtype=torch.long, device=labels.device)
    out[lab[:n_ok], slot] = order[:n_ok]
    return out


def _regroup(link: torch.Tensor) -> torch.Tensor:
    """Labels (N,) of the complete-linkage partition of the points ever present with another, else -1."""
    items = torch.isfinite(link).any(1).nonzero().squeeze(1)
    labels = torch.full((link.shape[0],), -1, dtype=torch.long, device=link.device)
    if items.numel():
        labels[items] = _linkage(link[items][:, items])
    return labels


def _merge_rigid(link: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Merge clusters (labels (N,), -1 outside) whose union is mutually rigid: a maximal partition."""
    items = (labels >= 0).nonzero().squeeze(1)
    if items.numel() == 0:
        return labels
    _, node = labels[items].unique(return_inverse=True)
    G = int(node.max()) + 1
    group = _linkage(link[items][:, items], node, torch.zeros(G, dtype=torch.bool, device=labels.device))
    out = labels.clone()
    out[items] = group
    return _canonical(out)[1]


def _partition(link: torch.Tensor, series: _Series, k: int, quantiles, config: ClusteringConfig):
    """The partition (labels (N,)) of the evidence after k folded frames, and the undecided points (N,)."""
    N = link.shape[0]
    labels = _canonical(_regroup(link))[1]
    for _ in range(N):  # placement rounds (a loop over moves; each moves a point or dissolves a cluster)
        fits = _fits(link, labels)
        if not bool((fits.sum(1) >= 2).any()):
            break
        score = _fit_scores(series, k, labels, fits, config)  # (N, G), inf where p does not fit
        G = fits.shape[1]
        rows = torch.arange(N, device=labels.device)
        dissolved = _dissolve(link, labels, fits, score)
        if dissolved is not None:
            labels = _merge_rigid(link, dissolved)
            continue
        current = torch.where(labels >= 0, score[rows, labels.clamp_min(0)], float("inf"))
        best, target = score.min(1)
        gain = torch.where((labels >= 0) & (target != labels) & torch.isfinite(best), current - best, 0.0)
        gain = torch.nan_to_num(gain, posinf=torch.finfo(gain.dtype).max)
        # one newcomer per cluster and round: newcomers that fit the members need not fit each other
        top = torch.zeros(G, dtype=gain.dtype, device=gain.device).scatter_reduce(0, target, gain, "amax")
        tied = torch.where((gain > 0) & (gain == top[target]), rows, N)
        chosen = torch.full((G,), N, dtype=torch.long, device=gain.device).scatter_reduce(0, target, tied, "amin")
        movers = (gain > 0) & (chosen[target] == rows)
        if not bool(movers.any()):
            break
        labels = _merge_rigid(link, torch.where(movers, target, labels))
    undecided = _undecided(series, k, labels, _fits(link, labels), quantiles, config)
    labels = _merge_rigid(link, torch.where(undecided, -1, labels))
    return labels, undecided


def _dissolve(link: torch.Tensor, labels: torch.Tensor, fits: torch.Tensor, score: torch.Tensor):
    """Labels (N,) with the smallest cluster whose every member fits another cluster moved there
    (each member to its best fit; members sent to one cluster must be mutually rigid), or None.

    The fewest clusters the pair tests allow: a cluster whose points all fit elsewhere is
    not needed to explain the evidence (a few points tied by their own weak pairs, say).
    """
    N, G = fits.shape
    own = labels[:, None] == torch.arange(G, device=labels.device)
    elsewhere = torch.where(fits & ~own, score, float("inf"))
    best, target = elsewhere.min(1)
    placed = torch.isfinite(best)
    size = torch.bincount(labels[labels >= 0], minlength=G)
    ready = torch.bincount(labels[(labels >= 0) & placed], minlength=G)
    movable = (size > 0) & (ready == size)
    rigid = torch.nan_to_num(link, nan=0.0) <= 1
    for g in sorted(movable.nonzero().squeeze(1).tolist(), key=lambda c: (int(size[c]), c)):  # a loop over clusters
        members = labels == g
        new = torch.where(members, target, labels)
        moved_together = members[:, None] & members[None, :] & (target[:, None] == target[None, :])
        if bool((moved_together & ~rigid).any()):
            continue
        return new
    return None


def _fit_scores(series: _Series, k: int, labels: torch.Tensor, fits: torch.Tensor, config: ClusteringConfig):
    """(N, G) how badly each point fits each cluster it is rigid with, inf elsewhere.

    The generalised least-squares chi-square of "p's distances to the members of C (p
    left out) are constant over the k folded frames", with the per-frame covariance of
    those distances ``U Sigma_p U^T + diag(s_c^2)`` that p's noise makes non-diagonal;
    scored ``(chi2 - dof) / sqrt(2 dof)`` (0 without a degree of freedom).
    """
    N, G = fits.shape
    out = torch.full((N, G), float("inf"), device=labels.device, dtype=series.X.dtype)
    p, g = fits.nonzero(as_tuple=True)  # (Q,) candidate (point, cluster) pairs
    if p.numel() == 0:
        return out
    members = _members(labels, G)[g]  # (Q, M)
    members = torch.where(members == p[:, None], -1, members)
    M = members.shape[1]
    per = max(1, config.chunk_bytes // max(1, 24 * k * M * (M + 3) * series.X.element_size()))
    z = torch.cat([_gls_score(series, k, p[s : s + per], members[s : s + per]) for s in range(0, p.numel(), per)])
    out[p, g] = z
    return out


def _undecided(series: _Series, k: int, labels: torch.Tensor, fits: torch.Tensor, quantiles,
               config: ClusteringConfig) -> torch.Tensor:
    """(N,) labelled points with two candidate clusters (their own among them) that did not move
    apart while the point was seen: no pair between the two is non-rigid over its frames alone."""
    N, G = fits.shape
    undecided = torch.zeros(N, dtype=torch.bool, device=labels.device)
    upper = torch.ones(G, G, dtype=torch.bool, device=labels.device).triu(1)
    cand = fits & (labels >= 0)[:, None]
    p, g1, g2 = (cand[:, :, None] & cand[:, None, :] & upper).nonzero(as_tuple=True)  # (Q,)
    if p.numel() == 0:
        return undecided
    members = _members(labels, G)
    one, two = members[g1], members[g2]  # (Q, M): p itself left out of its own cluster
    one, two = torch.where(one == p[:, None], -1, one), torch.where(two == p[:, None], -1, two)
    M = members.shape[1]
    per = max(1, config.chunk_bytes // max(1, 32 * k * M * M * series.X.element_size()))
    apart = torch.cat([_apart(series, k, p[s : s + per], one[s : s + per], two[s : s + per], quantiles)
                       for s in range(0, p.numel(), per)])
    undecided[p[~apart]] = True
    return undecided


def _apart(series: _Series, k: int, p: torch.Tensor, one: torch.Tensor, two: torch.Tensor, quantiles):
    """(Q,) whether some pair between member sets one (Q, M) and two (Q, M) (-1 padded) is non-rigid
    over the frames (of the first k) where point p (Q,) is present."""
    t = slice(0, k)
    d, var, both = series.pairs(t, one[:, :, None], two[:, None, :])  # (k, Q, M, M)
    both &= series.present[t][:, p, None, None]
    first = both.to(torch.uint8).argmax(0)
    delta = torch.where(both, d - d.gather(0, first[None]).squeeze(0), 0.0)
    w = torch.where(both, 1 / var, 0.0)
    # the statistic over the growing prefixes, as the fold computes it: a point seen in every
    # frame sees exactly the pair ratios that keep its two clusters apart
    ratio = _ratio(w.cumsum(0), (w * delta).cumsum(0), (w * delta.square()).cumsum(0), both.long().cumsum(0),
                   quantiles)
    return (torch.nan_to_num(ratio, nan=0.0) > 1).flatten(2).any(2).any(0)


def _fits(ratio: torch.Tensor, part: torch.Tensor) -> torch.Tensor:
    """(M, G) whether each item is rigid with every compared member of group g (and compared with one).

    ``ratio`` (M, M) NaN where unknown; ``part`` (M,) group 0..G-1 of each item, -1 for none.
    """
    G = int(part.max()) + 1 if part.numel() else 0
    M = part.shape[0]
    if G == 0:
        return torch.zeros(M, 0, dtype=torch.bool, device=ratio.device)
    cols = part.clamp_min(0)[None, :].expand(M, -1).contiguous()
    known = torch.isfinite(ratio) & (part >= 0)[None, :]
    worst = torch.full((M, G), float("-inf"), device=ratio.device, dtype=ratio.dtype).scatter_reduce(
        1, cols, torch.where(known, ratio, float("-inf")), "amax")
    return (worst > float("-inf")) & (worst <= 1)


def _step(labels: torch.Tensor, link: torch.Tensor, series: _Series, k: int, quantiles, config: ClusteringConfig):
    """Labels (N,) after the k-th folded frame from those before (N,): split, then join and form
    until nothing moves (see the module docstring). ``link`` (N, N) the pair ratios, NaN: no
    evidence."""
    N = labels.shape[0]
    rows = torch.arange(N, device=labels.device)
    decided = labels >= 0
    # points of two clusters never share one in the next partition: as if non-rigid
    apart = decided[:, None] & decided[None, :] & (labels[:, None] != labels[None, :])
    barred = torch.where(apart, float("inf"), link)
    same = (labels[:, None] == labels[None, :]) & decided[:, None]
    broken = labels[(same & (link > 1)).any(1)]
    labels = _compact(torch.where(torch.isin(labels, broken), -1, labels))
    evidence = torch.isfinite(link).any(1)
    best, _ = _partition(link, series, k, quantiles, config)
    for _ in range(N + 1):  # rounds: each decides at least one point, or ends the loop
        pool = (labels < 0) & evidence
        if not bool(pool.any()):
            break
        fit, together = _fit(barred, labels, pool, series, k, quantiles, config)
        G = fit.shape[1]
        candidates = fit <= 1
        count = candidates.sum(1)
        target = candidates.to(torch.uint8).argmax(1) if G else torch.zeros_like(labels)
        join = pool & (count == 1) & together[rows, target] if G else torch.zeros_like(pool)
        join &= ~_challenged(barred, (pool & (count == 0))[None, :], candidates, target)
        if G and bool(join.any()):  # the best partition must put p with all of the target's members
            cols = labels.clamp_min(0)[None, :].expand(N, -1).contiguous()
            differ = (labels >= 0)[None, :] & (best[:, None] != best[None, :])
            against = torch.zeros(N, G, dtype=torch.uint8, device=labels.device).scatter_reduce(
                1, cols, differ.to(torch.uint8), "amax").bool()
            join &= (best >= 0) & ~against[rows, target]
        if bool(join.any()):
            # newcomers of one cluster must be rigid with each other too, else only the best fit enters
            co = join[:, None] & join[None, :] & (target[:, None] == target[None, :])
            clash = join & (co & (barred > 1)).any(1)
            crowded = torch.zeros(G, dtype=torch.bool, device=labels.device).index_fill(0, target[clash], True)
            score = torch.where(join & crowded[target], fit[rows, target], float("inf"))
            least = torch.full((G,), float("inf"), device=fit.device, dtype=fit.dtype).scatter_reduce(
                0, target, score, "amin")
            tied = torch.where(torch.isfinite(score) & (score == least[target]), rows, N)
            first = torch.full((G,), N, dtype=torch.long, device=labels.device).scatter_reduce(0, target, tied, "amin")
            enter = join & (~crowded[target] | (first[target] == rows))
            labels = torch.where(enter, target, labels)
            continue
        # a point kept from a cluster by apartness alone waits for the next frame rather than
        # found a cluster that could never merge with the one it fits
        homeless = pool & (count == 0)
        if bool(homeless.any()) and G:
            homeless &= ~(_fit(link, labels, homeless, series, k, quantiles, config)[0] <= 1).any(1)
        formed = _form(barred, labels, best, homeless & (best >= 0), series, k, quantiles, config)
        if formed is None:
            break
        labels = formed
    return labels


def _form(link: torch.Tensor, labels: torch.Tensor, best: torch.Tensor, rows: torch.Tensor, series: _Series, k: int,
          quantiles, config: ClusteringConfig):
    """Labels (N,) with new clusters of the points ``rows`` (N,) bool that no cluster can take,
    or None if none is decided: grouped as the best partition ``best`` (N,) groups them (kept
    apart where ``link`` is above 1), each decided into its group once no other is open for it
    and no point of another group challenges it."""
    items = rows.nonzero().squeeze(1)
    if items.numel() == 0:
        return None
    group = torch.full_like(labels, -1)
    sub = torch.where(best[items][:, None] == best[items][None, :], link[items][:, items], float("inf"))
    group[items] = _linkage(sub)
    group = _compact(group)
    fit, _ = _fit(link, group, rows, series, k, quantiles, config)
    candidates = fit <= 1
    own = group[:, None] == torch.arange(fit.shape[1], device=labels.device)
    alone = rows & ~(candidates & ~own).any(1)  # no other group is open for it
    # a challenger that belongs to its own group as firmly does not hold the point back
    others = rows[None, :] & ~alone[None, :] & (group[:, None] != group[None, :])
    decided = alone & ~_challenged(link, others, candidates, group.clamp_min(0))
    if not bool(decided.any()):
        return None
    top = int(labels.max()) + 1 if labels.numel() else 0
    return _compact(torch.where(decided, top + group, labels))


def _challenged(link: torch.Tensor, others: torch.Tensor, candidates: torch.Tensor, target: torch.Tensor):
    """(N,) points p with a point q (``others`` (N, N) bool: the q that may challenge each p) rigid
    with p, for which p's target cluster (target (N,)) is not open (candidates (N, G)): p and q
    may be one segment that has not moved against the target yet, so p waits."""
    N = link.shape[0]
    if candidates.shape[1] == 0:
        return torch.zeros(N, dtype=torch.bool, device=link.device)
    rigid = (link <= 1) & others & ~torch.eye(N, dtype=torch.bool, device=link.device)
    return (rigid & ~candidates[:, target].T).any(1)


def _compact(labels: torch.Tensor) -> torch.Tensor:
    """Labels (N,) renumbered 0..G-1 in the order of the old numbers, -1 kept: no empty cluster."""
    ok = labels >= 0
    out = torch.full_like(labels, -1)
    out[ok] = labels[ok].unique(return_inverse=True)[1]
    return out


def _gls_score(series: _Series, k: int, p: torch.Tensor, members: torch.Tensor) -> torch.Tensor:
    """(Q,) the fit score ``(chi2 - dof) / sqrt(2 dof)`` of points p (Q,) to member sets (Q, M)
    (-1 padded) over k frames (0 without a degree of freedom): ~N(0, 1) where p fits."""
    chi2, dof = _gls_chi2(series, k, p, members)
    dof = dof.to(chi2.dtype)
    return torch.where(dof > 0, (chi2 - dof) / (2 * dof).clamp_min(1).sqrt(), 0.0)


def _fit(link: torch.Tensor, labels: torch.Tensor, rows: torch.Tensor, series: _Series, k: int, quantiles,
         config: ClusteringConfig):
    """(N, G) how each point of ``rows`` (N,) bool fits each cluster (labels (N,) in 0..G-1), and
    (N, G) whether it was ever present with a member.

    The fit is inf where a pair with a member is above 1 (and for points not in rows), else
    the joint test's ``sqrt(chi2 / q(dof))`` (0 without a degree of freedom): open <= 1.
    A point is left out of its own cluster; a cluster never present with it stays open.
    """
    N = labels.shape[0]
    G = int(labels.max()) + 1 if N else 0
    if G == 0:
        return (torch.zeros(N, 0, device=link.device, dtype=link.dtype),
                torch.zeros(N, 0, dtype=torch.bool, device=link.device))
    cols = labels.clamp_min(0)[None, :].expand(N, -1).contiguous()
    known = ~torch.isnan(link) & (labels >= 0)[None, :]
    worst = torch.full((N, G), float("-inf"), device=link.device, dtype=link.dtype).scatter_reduce(
        1, cols, torch.where(known, link, float("-inf")), "amax")  # (N, G)
    fit = torch.full((N, G), float("inf"), device=link.device, dtype=link.dtype)
    p, g = (rows[:, None] & (worst <= 1)).nonzero(as_tuple=True)  # (Q,) the pairs the joint test decides
    if p.numel():
        members = _members(labels, G)[g]  # (Q, M)
        members = torch.where(members == p[:, None], -1, members)
        M = members.shape[1]
        per = max(1, config.chunk_bytes // max(1, 24 * k * M * (M + 3) * series.X.element_size()))
        chi2, dof = map(torch.cat, zip(*(_gls_chi2(series, k, p[s : s + per], members[s : s + per])
                                         for s in range(0, p.numel(), per)), strict=True))
        fit[p, g] = (chi2 / quantiles[dof.clamp(0, quantiles.shape[0] - 1)]).sqrt()
    return fit, worst > float("-inf")


def _gls_chi2(series: _Series, k: int, p: torch.Tensor, members: torch.Tensor):
    """(Q,) the joint chi-square of points p (Q,) against member sets (Q, M) (-1 padded) over k
    frames, and its (Q,) degrees of freedom (observed distances less the M constants fitted)."""
    t = slice(0, k)
    X, cov, pres = series.X[t], series.cov[t], series.present[t]
    valid = members >= 0
    mem = members.clamp_min(0)
    obs = pres[:, p, None] & pres[:, mem] & valid  # (k, Q, M)
    diff = X[:, p, None, :] - X[:, mem]  # (k, Q, M, 3)
    d = diff.norm(dim=-1)
    u = diff / d.clamp_min(torch.finfo(d.dtype).tiny)[..., None]
    shared = torch.einsum("tqmi,tqij,tqnj->tqmn", u, cov[:, p], u)  # p's noise, common to all its distances
    own = torch.einsum("tqmi,tqmij,tqmj->tqm", u, cov[:, mem], u) + series.floor_var
    S = shared + torch.diag_embed(own)
    pair = obs[..., :, None] & obs[..., None, :]
    eye = torch.eye(S.shape[-1], dtype=S.dtype, device=S.device)
    P = torch.where(pair, torch.linalg.inv(torch.where(pair, S, eye)), 0.0)  # precision of the observed block
    # offsets from the first observed distance of each member (float32 accuracy)
    first = obs.to(torch.uint8).argmax(0)  # (Q, M)
    ref = d.gather(0, first[None]).squeeze(0)
    delta = torch.where(obs, d - ref, 0.0)
    seen = obs.any(0)
    A = P.sum(0) + torch.diag_embed((~seen).to(P.dtype))  # members never observed: a decoupled unknown
    b = torch.einsum("tqmn,tqn->qm", P, delta)
    level = torch.linalg.solve(A, b)  # (Q, M) the constant distances (minus ref) that fit best
    r = torch.where(obs, delta - level, 0.0)
    chi2 = torch.einsum("tqm,tqmn,tqn->q", r, P, r)
    return chi2, obs.sum((0, 2)) - seen.sum(1)


def _majority(old: torch.Tensor) -> int:
    """The most common non-negative label of ``old`` (lowest on ties), -1 if none."""
    old = old[old >= 0]
    return int(torch.bincount(old).argmax()) if old.numel() else -1


def _canonical(labels: torch.Tensor):
    """Clusters as ascending index tuples ordered by first index, and labels to match."""
    order = labels.argsort(stable=True)
    lab = labels[order].tolist()
    idx = order.tolist()
    groups: dict[int, list[int]] = {}
    for l, i in zip(lab, idx, strict=True):  # N python ints: the output tuples themselves
        if l >= 0:
            groups.setdefault(l, []).append(i)
    clusters = sorted(tuple(sorted(g)) for g in groups.values())
    out = torch.full_like(labels, -1)
    for s, g in enumerate(clusters):
        out[list(g)] = s
    return tuple(clusters), out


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


