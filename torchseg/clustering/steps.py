"""One folded frame's update of the labels: split, then join and form until nothing moves
(``_step``; new clusters ``_form``, the challenge test ``_challenged``)."""

from __future__ import annotations

import torch

from .config import ClusteringConfig
from .evidence import _Series
from .joint_test import _fit, _fit_scores
from .partition import _compact, _linkage, _merge_rigid, _partition


def _step(labels: torch.Tensor, link: torch.Tensor, series: _Series, k: int, quantiles, config: ClusteringConfig,
          last: bool = False):
    """Labels (N,) after the k-th folded frame from those before (N,): split, then join and form
    until nothing moves (see the module docstring). ``link`` (N, N) the pair ratios, NaN: no
    evidence. ``last``: no frame follows, so a point open for several clusters no longer waits for
    the evidence to reject all but one: it joins the one of them that the best partition puts it with,
    where it fits that one by ``threshold_sigmas`` better than the others (``_clearly_best``); and clusters
    whose union is mutually rigid and that the best partition puts together merge (their history alone kept
    them apart)."""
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
        against = _against(labels, best, G)  # (N, G): the best partition keeps p from one of the members
        # the clusters a point may join: while frames follow, its only open one; after the last, the one of its open
        # ones that the best partition puts it with, where it fits by k sigma better than the others it was seen with
        eligible = _clearly_best(candidates, together, best, against, pool, series, k, labels, config) if last \
            else candidates
        target = eligible.to(torch.uint8).argmax(1) if G else torch.zeros_like(labels)
        join = pool & (eligible.sum(1) == 1) & together[rows, target] if G else torch.zeros_like(pool)
        join &= ~_challenged(barred, (pool & (count == 0))[None, :], candidates, target)
        if G:  # the best partition must put p with all of the target's members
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
    if last:  # clusters apart only because clusters never merge while frames follow
        together_best = (best[:, None] == best[None, :]) & (best >= 0)[:, None]
        labels = _merge_rigid(torch.where(together_best, link, float("inf")), labels)
    return labels


def _clearly_best(candidates, together, best, against, pool, series: _Series, k: int, labels: torch.Tensor,
                  config: ClusteringConfig) -> torch.Tensor:
    """(N, G) bool: for each point of the pool (N,), the open cluster (candidates (N, G), seen with it: together)
    that the best partition puts it with (``best``, ``against``), where the joint test's fit score (``_fit_scores``,
    ~N(0, 1) where it fits) is better than with every other open cluster seen with it by ``threshold_sigmas``."""
    seen = candidates & together & pool[:, None]
    eligible = seen & (best >= 0)[:, None] & ~against
    if not bool(eligible.any()):
        return eligible
    z = _fit_scores(series, k, labels, seen, config)  # (N, G), inf where not seen
    mine = torch.where(eligible, z, float("inf")).amin(1)
    other = torch.where(seen & ~eligible, z, float("inf")).amin(1)
    return eligible & (other - mine >= config.threshold_sigmas)[:, None]


def _against(labels: torch.Tensor, best: torch.Tensor, G: int) -> torch.Tensor:
    """(N, G) bool: whether the best partition ``best`` (N,) puts point p apart from some member of cluster g
    (labels (N,) in 0..G-1, -1 undecided)."""
    N = labels.shape[0]
    if G == 0:
        return torch.zeros(N, 0, dtype=torch.bool, device=labels.device)
    cols = labels.clamp_min(0)[None, :].expand(N, -1).contiguous()
    differ = (labels >= 0)[None, :] & (best[:, None] != best[None, :])
    return torch.zeros(N, G, dtype=torch.uint8, device=labels.device).scatter_reduce(
        1, cols, differ.to(torch.uint8), "amax").bool()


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
