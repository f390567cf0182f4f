"""The best partition of the evidence: complete linkage cut at ratio 1 (``_linkage``), points
moved to the cluster they fit best, clusters dissolved and merged (``_partition``), and the label
bookkeeping (``_compact``, ``_canonical``, ``_majority``)."""

from __future__ import annotations

import torch

from .config import ClusteringConfig
from .evidence import _Series
from .joint_test import _fit_scores, _fits, _undecided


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


def _compact(labels: torch.Tensor) -> torch.Tensor:
    """Labels (N,) renumbered 0..G-1 in the order of the old numbers, -1 kept: no empty cluster."""
    ok = labels >= 0
    out = torch.full_like(labels, -1)
    out[ok] = labels[ok].unique(return_inverse=True)[1]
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


def _majority(old: torch.Tensor) -> int:
    """The most common non-negative label of ``old`` (lowest on ties), -1 if none."""
    old = old[old >= 0]
    return int(torch.bincount(old).argmax()) if old.numel() else -1
