"""Rigidity clusters of observation points, folded in frame by frame.

Evidence. Every pair (i, j) has an *anchor*: its distance in the first folded frame
where both are present (the reference frame when both are seen there). In every later
folded frame where both are present the pair is *compared*: its deviation
``|d_ij(t) - d_ij(anchor)|`` is divided by the pair's threshold

    threshold = max(floor_m, threshold_sigmas * sqrt(s_i(t)^2 + s_j(t)^2 + s_i(a)^2 + s_j(a)^2))

where s is ``Tracks.sigma``, the per-point 3-D standard deviation that triangulation
derives from the measured reprojection residuals and the camera geometry (its worst
direction, so the sum bounds the variance of the distance change). A pair's *ratio* is
the largest of these quotients so far; the pair is rigid (compatible) while it is <= 1.
A pair present together but not compared yet (one common frame) counts as rigid so far
(ratio 0: no evidence against it); a pair never present together has no evidence at all
and neither joins nor blocks a merge.

Clusters. A cluster is a set of *mutually* rigid points (every pair inside it that was
present together has ratio <= 1). The partition is built by complete linkage on the
ratios, cut at 1: the two groups whose worst pair is the most rigid merge first, and
only while that worst pair stays rigid. Unlike single linkage, a point near a joint,
rigid with both segments, cannot chain them together; and because the tightest pairs
merge first, such a point joins the points it moves with most closely (it is flagged
``ambiguous``). Ties go to the lowest point index, so the result is deterministic.

Sequence. The reference frame alone gives one cluster of all points present in it;
every later frame can only add evidence, and a pair found non-rigid stays non-rigid, so
two points once separated never share a cluster again and two clusters never merge
back (between any two clusters complete linkage left a non-rigid pair, or no pair ever
seen together). The partition is recomputed from all the evidence whenever a frame
brings a decision (a pair newly non-rigid, points present together or compared for the
first time) and kept unchanged otherwise, so it stops changing once the motion has
separated the segments. While evidence is partial, a point rigid with two groups may
move between them. ``refine_only=True`` instead only ever splits the clusters it has
(each frame re-partitions just the clusters holding a non-rigid pair; new points join
with the existing clusters held fixed): a strict refinement sequence, but it commits
ambiguous points early and, under pixel noise, keeps those mistakes (see the tests).
Points never present together with another point in a folded frame have label -1.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace

import torch

from .errors import ConfigError, ShapeError
from .triangulation import Tracks


@dataclass(frozen=True)
class ClusteringConfig:
    """Tunables of the rigidity clustering stage."""

    threshold_sigmas: float = 4.0
    """a pair stays rigid while its distance change is within this many standard deviations"""
    floor_m: float = 0.004
    """smallest pair threshold (m): covers what the noise model misses (calibration, rounding)"""
    refine_only: bool = False
    """True: each frame only splits existing clusters (strict refinement, fragile under noise)"""
    chunk_bytes: int = 256 * 2**20
    """memory budget (bytes) of the (frames, N, N) pair intermediates of one chunk of frames"""

    def __post_init__(self):
        if not (self.threshold_sigmas >= 0 and math.isfinite(self.threshold_sigmas)):
            raise ConfigError(f"threshold_sigmas: expected a finite number >= 0, got {self.threshold_sigmas}")
        if not (self.floor_m > 0 and math.isfinite(self.floor_m)):
            raise ConfigError(f"floor_m: expected a finite number > 0, got {self.floor_m}")
        if self.chunk_bytes < 1:
            raise ConfigError(f"chunk_bytes: expected a positive integer, got {self.chunk_bytes}")


@dataclass(frozen=True)
class PointClusters:
    """Rigidity clusters of N points after folding k frames (``frames[0]`` is the reference).

    - ``labels`` (N,) long: cluster index, -1 for a point never present with another.
    - ``ambiguous`` (N,) bool: points also rigid with every compared member of another
      cluster (near a joint, or seen too little): the evidence does not decide, the label
      is the closer fit.
    - ``clusters`` (S,) tuples of point indices, ascending; clusters ordered by first index.
    - ``parents`` (S,): index of the cluster (in the input of the update that made this
      result) most of its points came from, -1 for a cluster of newly compared points.
    - Evidence per cluster and folded frame: ``max_deviation`` (S, k) m, the largest
      ``|d(t) - d(anchor)|`` over member pairs present in frame t (NaN: no such pair);
      ``max_ratio`` (S, k), the same pairs' largest deviation / threshold (<= 1);
      ``members_present`` (S, k) long.
    - Pair state (N, N), for further updates: ``anchor`` distance and ``anchor_var``
      (summed sigma^2 at the anchor) NaN where never present together, ``ratio`` the
      largest deviation / threshold so far, NaN where never compared.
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
        moved = {k: getattr(self, k).to(device) for k in (
            "labels", "ambiguous", "max_deviation", "max_ratio", "members_present", "anchor", "anchor_var", "ratio")}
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
    empty = PointClusters(
        labels=torch.full((N,), -1, dtype=torch.long, device=dev),
        ambiguous=torch.zeros(N, dtype=torch.bool, device=dev), clusters=(), parents=(), frames=(),
        max_deviation=torch.zeros(0, 0, device=dev, dtype=dt), max_ratio=torch.zeros(0, 0, device=dev, dtype=dt),
        members_present=torch.zeros(0, 0, dtype=torch.long, device=dev),
        anchor=nan, anchor_var=nan.clone(), ratio=nan.clone(), point_ids=tracks.point_ids,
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
    and ``config`` the same; see the module docstring for what may change between calls.
    """
    config = config or ClusteringConfig()
    if not isinstance(clusters, PointClusters):
        raise ShapeError(f"clusters: expected PointClusters, got {type(clusters).__name__}")
    _check_tracks(tracks)
    F, N = tracks.frames, tracks.num_points
    if clusters.num_points != N:
        raise ShapeError(f"tracks: expected {clusters.num_points} points like the clusters, got {N}")
    frames = [_frame("frames", f, F) for f in (frames if isinstance(frames, Iterable) else [frames])]
    seen = set(clusters.frames)
    for f in frames:
        if f in seen:
            raise ShapeError(f"frames: expected frames not folded yet, got {f} twice (folded: {clusters.frames})")
        seen.add(f)
    dev = tracks.device
    labels = clusters.labels.to(dev)
    anchor, anchor_var, ratio = (getattr(clusters, k).to(dev, tracks.points.dtype)
                                 for k in ("anchor", "anchor_var", "ratio"))

    per_frame = max(1, config.chunk_bytes // max(1, 16 * N * N * tracks.points.element_size()))
    link = _link(ratio, torch.isfinite(anchor))
    for s in range(0, len(frames), per_frame):
        chunk = frames[s : s + per_frame]
        anchor, anchor_var, ratios, together = _fold(tracks, chunk, anchor, anchor_var, ratio, config)
        for t in range(len(chunk)):  # the partition follows the evidence frame by frame
            before, ratio = (ratio, link), ratios[t]
            link = _link(ratio, together[t])
            if config.refine_only:
                labels = _enter(_split(labels, link), link)
            elif _decides(*before, ratio, link):
                labels = _regroup(link)
        del ratios, together

    groups, labels = _canonical(labels)
    prev = clusters.labels.to(dev)
    parents = tuple(_majority(prev[list(g)]) for g in groups)
    all_frames = (*clusters.frames, *frames)
    old = {g: i for i, g in enumerate(clusters.clusters)}
    S, k = len(groups), len(all_frames)
    max_dev = torch.full((S, k), float("nan"), device=dev, dtype=tracks.points.dtype)
    max_ratio = torch.full_like(max_dev, float("nan"))
    present = torch.zeros(S, k, dtype=torch.long, device=dev)
    kept = [s for s, g in enumerate(groups) if g in old]
    fresh = [s for s, g in enumerate(groups) if g not in old]
    if kept and clusters.frames:
        src = torch.tensor([old[groups[s]] for s in kept], device=dev)
        dst = torch.tensor(kept, device=dev)
        k0 = len(clusters.frames)
        max_dev[dst, :k0] = clusters.max_deviation.to(dev, max_dev.dtype)[src]
        max_ratio[dst, :k0] = clusters.max_ratio.to(dev, max_dev.dtype)[src]
        present[dst, :k0] = clusters.members_present.to(dev)[src]
    for rows, cols in ((kept, list(range(len(clusters.frames), k))), (fresh, list(range(k)))):
        for s in range(0, len(cols) if rows else 0, per_frame):
            part = cols[s : s + per_frame]
            ev = _evidence(tracks, [all_frames[c] for c in part], [groups[g] for g in rows], anchor, anchor_var,
                           config)
            r = torch.tensor(rows, device=dev)[:, None]
            c = torch.tensor(part, device=dev)[None, :]
            max_dev[r, c], max_ratio[r, c], present[r, c] = ev
    return PointClusters(
        labels=labels, ambiguous=_ambiguous(link, labels) & (labels >= 0), clusters=groups, parents=parents,
        frames=all_frames, max_deviation=max_dev,
        max_ratio=max_ratio, members_present=present, anchor=anchor, anchor_var=anchor_var, ratio=ratio,
        point_ids=tracks.point_ids,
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
    if bool(bad.any()):
        f, n = bad.nonzero()[0].tolist()
        raise ShapeError(f"tracks: expected finite points and sigma >= 0 where present, got point "
                         f"{tracks.points[f, n].tolist()}, sigma {float(tracks.sigma[f, n])} at frame {f}, point {n}")


def _pair_distances(X: torch.Tensor) -> torch.Tensor:
    """Distances (m, N, N) of points X (m, N, 3); differences, not the Gram trick, for float32 accuracy."""
    return (X[:, :, None, :] - X[:, None, :, :]).norm(dim=-1)


def _fold(tracks: Tracks, frames: list[int], anchor, anchor_var, ratio, config: ClusteringConfig):
    """Fold frames (m,) into the pair state.

    Returns the new anchor and anchor_var (N, N), and after each frame the ratio (m, N, N)
    and whether each pair has been present together (m, N, N).
    """
    idx = torch.tensor(frames, device=tracks.device)
    pres = tracks.present[idx]  # (m, N)
    X = torch.where(pres[..., None], tracks.points[idx], 0.0)
    var = torch.where(pres, tracks.sigma[idx], 0.0).square()  # (m, N)
    D = _pair_distances(X)  # (m, N, N)
    both = pres[:, :, None] & pres[:, None, :]
    both = both & ~torch.eye(both.shape[-1], dtype=torch.bool, device=both.device)
    S = var[:, :, None] + var[:, None, :]
    had = torch.isfinite(anchor)
    first = both.to(torch.uint8).argmax(0)  # (N, N) first frame of the chunk with both present
    new = ~had & both.any(0)
    anchor = torch.where(new, D.gather(0, first[None]).squeeze(0), anchor)
    anchor_var = torch.where(new, S.gather(0, first[None]).squeeze(0), anchor_var)
    step = torch.arange(len(frames), device=tracks.device)[:, None, None]
    compared = both & (had | (step > first))
    threshold = (config.threshold_sigmas * (S + anchor_var).sqrt()).clamp_min(config.floor_m)
    q = torch.where(compared, (D - anchor).abs() / threshold, float("-inf"))
    q = torch.cummax(q, 0).values
    q = torch.maximum(q, torch.nan_to_num(ratio, nan=float("-inf")))
    together = had | (new & (step >= first))  # (m, N, N) anchored by each frame
    return anchor, anchor_var, torch.where(torch.isinf(q), float("nan"), q), together


def _linkage(ratio: torch.Tensor, node: torch.Tensor | None = None, fixed: torch.Tensor | None = None):
    """Complete linkage of items (M,) starting from groups ``node`` (M,) in 0..G-1, cut at ratio 1.

    ``ratio`` (M, M), NaN where unknown; ``fixed`` (G,) bool marks groups that may not
    merge with one another. ``node`` None: every item starts alone, none fixed. Returns
    the final group of every item (M,), in 0..G-1.
    """
    known = torch.isfinite(ratio)
    r = torch.where(known, ratio, float("-inf"))
    M = r.shape[0]
    if node is None:
        node = torch.arange(M, device=r.device)
        fixed = torch.zeros(M, dtype=torch.bool, device=r.device)
        Dn, Kn = r.clone(), known.clone()
    else:
        G = fixed.shape[0]
        rows = node[:, None].expand_as(r)
        cols = node[None, :].expand(G, -1)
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


def _decides(ratio_before, link_before, ratio, link) -> bool:
    """Whether a frame brought a decision: new pairs together, first comparisons, new non-rigid pairs."""
    together = torch.isfinite(link_before) != torch.isfinite(link)
    compared = torch.isfinite(ratio_before).any(1) != torch.isfinite(ratio).any(1)
    return bool(together.any() or compared.any() or ((ratio > 1) != (ratio_before > 1)).any())


def _regroup(link: torch.Tensor) -> torch.Tensor:
    """Labels (N,) of the complete-linkage partition of the points ever present with another, else -1."""
    items = torch.isfinite(link).any(1).nonzero().squeeze(1)
    labels = torch.full((link.shape[0],), -1, dtype=torch.long, device=link.device)
    if items.numel():
        labels[items] = _linkage(link[items][:, items])
    return labels


def _majority(old: torch.Tensor) -> int:
    """The most common non-negative label of ``old`` (lowest on ties), -1 if none."""
    old = old[old >= 0]
    return int(torch.bincount(old).argmax()) if old.numel() else -1


def _split(labels: torch.Tensor, ratio: torch.Tensor) -> torch.Tensor:
    """Re-partition every cluster holding a pair that is no longer rigid (labels (N,))."""
    same = (labels[:, None] == labels[None, :]) & (labels[:, None] >= 0)
    broken = labels[(same & (ratio > 1)).any(1)].unique()
    if broken.numel() == 0:
        return labels
    labels = labels.clone()
    top = int(labels.max()) + 1
    for c in broken.tolist():  # a loop over broken clusters
        members = (labels == c).nonzero().squeeze(1)
        sub = ratio[members][:, members]
        _, part = _linkage(sub).unique(return_inverse=True)
        labels[members] = torch.where(part == 0, c, top + part - 1)
        top += int(part.max())
    return labels


def _enter(labels: torch.Tensor, ratio: torch.Tensor) -> torch.Tensor:
    """Let points with label -1 now present with another join clusters or form new ones."""
    entering = (labels < 0) & torch.isfinite(ratio).any(1)
    if not bool(entering.any()):
        return labels
    _, old = labels.unique(return_inverse=True)
    old = old - 1  # label -1 comes first: existing clusters 0..G0-1, unlabelled -1
    G0 = int(old.max()) + 1 if old.numel() else 0
    items = ((labels >= 0) | entering).nonzero().squeeze(1)
    E = int(entering.sum())
    node = old[items].clone()
    node[entering[items]] = G0 + torch.arange(E, device=labels.device)
    fixed = torch.arange(G0 + E, device=labels.device) < G0
    group = _linkage(ratio[items][:, items], node, fixed)
    out = labels.clone()
    _, group = group.unique(return_inverse=True)
    out[items] = group + int(labels.max()) + 1  # fresh ids; _canonical renumbers
    return out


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


def _evidence(tracks: Tracks, frames: list[int], groups: list[tuple[int, ...]], anchor, anchor_var,
              config: ClusteringConfig):
    """Per group and frame: max deviation (G, m), max ratio (G, m), members present (G, m)."""
    dev = tracks.device
    sel = torch.tensor([i for g in groups for i in g], device=dev)
    lab = torch.tensor([s for s, g in enumerate(groups) for _ in g], device=dev)
    G, m = len(groups), len(frames)
    idx = torch.tensor(frames, device=dev)
    pres = tracks.present[idx][:, sel]  # (m, M)
    X = torch.where(pres[..., None], tracks.points[idx][:, sel], 0.0)
    var = torch.where(pres, tracks.sigma[idx][:, sel], 0.0).square()
    A, AV = anchor[sel][:, sel], anchor_var[sel][:, sel]
    same = (lab[:, None] == lab[None, :]) & ~torch.eye(sel.numel(), dtype=torch.bool, device=dev)
    both = pres[:, :, None] & pres[:, None, :] & same & torch.isfinite(A)
    D = _pair_distances(X)
    d = (D - A).abs()
    threshold = (config.threshold_sigmas * (var[:, :, None] + var[:, None, :] + AV).sqrt()).clamp_min(config.floor_m)
    ninf = float("-inf")
    pair_group = lab[:, None].expand_as(same).reshape(-1)  # (M * M,)
    out = []
    for value in (d, d / threshold):
        v = torch.where(both, value, ninf).reshape(m, -1)
        g = torch.full((m, G), ninf, device=dev, dtype=v.dtype).scatter_reduce(
            1, pair_group[None].expand(m, -1), v, "amax")
        out.append(torch.where(torch.isinf(g), float("nan"), g).T)
    count = torch.zeros(m, G, dtype=torch.long, device=dev).index_add(1, lab, pres.long())
    return out[0], out[1], count.T


def _fits(ratio: torch.Tensor, part: torch.Tensor) -> torch.Tensor:
    """(M, G) whether each item is rigid with every compared member of group g (and compared with one).

    ``ratio`` (M, M) NaN where unknown; ``part`` (M,) group 0..G-1 of each item, -1 for none.
    """
    G = int(part.max()) + 1 if part.numel() else 0
    M = part.shape[0]
    if G == 0:
        return torch.zeros(M, 0, dtype=torch.bool, device=ratio.device)
    cols = part.clamp_min(0)[None, :].expand(M, -1)
    known = torch.isfinite(ratio) & (part >= 0)[None, :]
    worst = torch.full((M, G), float("-inf"), device=ratio.device, dtype=ratio.dtype).scatter_reduce(
        1, cols, torch.where(known, ratio, float("-inf")), "amax")
    return (worst > float("-inf")) & (worst <= 1)


def _ambiguous(ratio: torch.Tensor, part: torch.Tensor) -> torch.Tensor:
    """(M,) items rigid with every compared member of some group other than their own."""
    fits = _fits(ratio, part)
    own = part[:, None] == torch.arange(fits.shape[1], device=part.device)
    return (fits & ~own).any(1)
