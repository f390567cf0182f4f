"""The pipeline-facing entry points: ``cluster_points`` and ``update_clusters`` fold frames
into the clusters, chunk by chunk of frames, and assemble the result."""

from __future__ import annotations

import operator
from collections.abc import Iterable, Sequence

import torch

from ..errors import ShapeError
from ..triangulation import Tracks
from .config import ClusteringConfig
from .evidence import _chi2_quantiles, _evidence, _fold, _JointSums, _link, _PairState, _Series
from .joint_test import _fit
from .partition import _canonical, _majority
from .result import PointClusters
from .steps import _step


def cluster_points(
    tracks: Tracks,
    frames: Sequence[int] | None = None,
    reference_frame: int = 0,
    config: ClusteringConfig | None = None,
    last: bool = True,
) -> PointClusters:
    """Cluster the points of tracks (points (F, N, 3)) by rigidity over ``frames``.

    The reference frame is folded first, then ``frames`` (default: every other frame in
    order) one after the other, exactly as repeated ``update_clusters`` calls would, the
    last of them with ``last`` (the default: these are all the frames there will be; False for
    clusters that more frames will update).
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
    return update_clusters(empty, tracks, [reference_frame, *frames], config, last=last)


def update_clusters(
    clusters: PointClusters,
    tracks: Tracks,
    frames: int | Sequence[int],
    config: ClusteringConfig | None = None,
    last: bool = False,
) -> PointClusters:
    """Fold more frames (an int or a sequence, in order) of the same tracks into clusters.

    ``tracks`` must be the tracks the clusters were built from (possibly with more frames)
    and ``config`` the same. The clusters of the result refine those of ``clusters`` (see
    the module docstring); undecided points may join them. ``last``: the last of these frames
    is the last there will be, so a point still open for several clusters after it joins the one
    the best partition puts it with, rather than wait for evidence that will not come, and
    clusters whose union is mutually rigid and that the best partition puts together merge.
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
    sums = _JointSums.following(clusters.joint_sums, tracks, clusters.frames, all_frames, config)
    series = _Series.of(tracks, all_frames, config, sums)
    # the joint test has up to k frames x N members of degrees of freedom: one table for every fold of these tracks
    quantiles = _chi2_quantiles(F * max(N, 1), config.threshold_sigmas, dev, dt)

    per_frame = max(1, config.chunk_bytes // max(1, 48 * N * N * tracks.points.element_size()))
    link = _link(state.ratio, torch.isfinite(state.anchor))
    done = len(clusters.frames)
    for s in range(0, len(frames), per_frame):
        chunk = frames[s : s + per_frame]
        state, ratios, together = _fold(series, done, len(chunk), state, quantiles, config)
        for t in range(len(chunk)):  # the partition follows the evidence frame by frame
            link = _link(ratios[t], together[t])
            final = last and s + t == len(frames) - 1
            labels = _step(labels, link, series, done + t + 1, quantiles, config, last=final)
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
    for key in [key for key, e in sums.entries.items() if e.k < k]:  # the sums no test of the last fold used
        del sums.entries[key]
    own = labels[:, None] == torch.arange(fit.shape[1], device=dev)
    ambiguous = torch.where(decided, ((fit <= 1) & together & ~own).any(1), torch.isfinite(link).any(1))
    return PointClusters(
        labels=labels, ambiguous=ambiguous, clusters=groups, parents=parents, frames=all_frames,
        max_deviation=max_dev, max_ratio=max_ratio, members_present=present, anchor=state.anchor,
        anchor_var=state.anchor_var, ratio=state.ratio, point_ids=tracks.point_ids,
        pair_frames=state.pair_frames, pair_weight=state.pair_weight, pair_offset=state.pair_offset,
        pair_square=state.pair_square, joint_sums=sums,
    )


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
