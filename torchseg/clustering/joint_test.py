"""The fit of a point to a cluster: the pair test against every member (``_fits``), the joint
generalised least-squares chi-square (``_gls_chi2``, ``_fit``, ``_fit_scores``), and whether two
candidate clusters moved apart while a point was seen (``_undecided``)."""

from __future__ import annotations

import torch

from .config import ClusteringConfig
from .evidence import _ratio, _Series, _Sums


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


def _gls_score(series: _Series, k: int, p: torch.Tensor, members: torch.Tensor) -> torch.Tensor:
    """(Q,) the fit score ``(chi2 - dof) / sqrt(2 dof)`` of points p (Q,) to member sets (Q, M)
    (-1 padded) over k frames (0 without a degree of freedom): ~N(0, 1) where p fits."""
    chi2, dof = _gls_chi2(series, k, p, members)
    dof = dof.to(chi2.dtype)
    return torch.where(dof > 0, (chi2 - dof) / (2 * dof).clamp_min(1).sqrt(), 0.0)


def _gls_chi2(series: _Series, k: int, p: torch.Tensor, members: torch.Tensor):
    """(Q,) the joint chi-square of points p (Q,) against member sets (Q, M) (-1 padded) over k
    frames, and its (Q,) degrees of freedom (observed distances less the M constants fitted).

    With ``series.sums`` the sums of earlier folds are extended by the frames after them only,
    and kept for the next fold; the chi-square is then ``c - 2 level b + level A level``, the
    residual form expanded.
    """
    Q, M = members.shape
    sums = series.sums
    keys = [tuple(row) for row in torch.cat([p[:, None], members], 1).tolist()] if sums is not None else []
    kept = [sums.entries.get(key) for key in keys] if sums is not None else [None] * Q
    kept = [e if e is not None and e.k <= k else None for e in kept]
    start = torch.tensor([0 if e is None else e.k for e in kept], dtype=torch.long)
    A = torch.zeros(Q, M, M, dtype=series.X.dtype, device=series.X.device)
    b, ref = A.new_zeros(Q, M), A.new_zeros(Q, M)
    c = A.new_zeros(Q)
    seen = torch.zeros(Q, M, dtype=torch.bool, device=A.device)
    n = torch.zeros(Q, dtype=torch.long, device=A.device)
    rows = [q for q, e in enumerate(kept) if e is not None]
    if rows:
        idx = torch.tensor(rows, device=A.device)
        for name, out in (("A", A), ("b", b), ("c", c), ("ref", ref), ("seen", seen), ("n", n)):
            out[idx] = torch.stack([getattr(kept[q], name) for q in rows])
    for s0 in sorted(set(start.tolist()) - {k}):  # the frames after each group's sums (0 for no sums)
        q = (start == s0).nonzero().squeeze(1).to(A.device)
        dA, db, dc, ref[q], seen[q], dn = _gls_sums(series, s0, k, p[q], members[q], ref[q], seen[q])
        A[q] += dA
        b[q] += db
        c[q] += dc
        n[q] += dn
    # members never observed: a decoupled unknown
    level = torch.linalg.solve(A + torch.diag_embed((~seen).to(A.dtype)), b)  # (Q, M) the constant distances
    chi2 = c - 2 * (level * b).sum(1) + torch.einsum("qm,qmn,qn->q", level, A, level)
    if sums is not None:
        for q, key in enumerate(keys):
            sums.entries[key] = _Sums(k, A[q], b[q], c[q], ref[q], seen[q], n[q])
    return chi2.clamp_min(0), n - seen.sum(1)


def _gls_sums(series: _Series, s0: int, k: int, p: torch.Tensor, members: torch.Tensor, ref: torch.Tensor,
              seen: torch.Tensor):
    """The joint test's sums of points p (Q,) against member sets (Q, M) over frames s0..k-1: sum P (Q, M, M),
    sum P delta (Q, M), sum delta P delta (Q,), the first observed distances (Q, M) (``ref`` where ``seen``
    before s0), which members are observed by k (Q, M) and the observed distances (Q,).

    P is the precision of each frame's observed distances of p to its members, whose covariance
    ``U Sigma_p U^T + diag(s_m^2)`` p's own noise makes non-diagonal; delta a distance less the member's first.
    """
    t = slice(s0, k)
    X, cov, pres = series.X[t], series.cov[t], series.present[t]
    valid = members >= 0
    mem = members.clamp_min(0)
    obs = pres[:, p, None] & pres[:, mem] & valid  # (m, Q, M)
    diff = X[:, p, None, :] - X[:, mem]  # (m, Q, M, 3)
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
    ref = torch.where(seen, ref, d.gather(0, first[None]).squeeze(0))
    delta = torch.where(obs, d - ref, 0.0)
    Pd = torch.einsum("tqmn,tqn->tqm", P, delta)
    return (P.sum(0), Pd.sum(0), (delta * Pd).sum((0, 2)), ref, seen | obs.any(0), obs.sum((0, 2)))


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
