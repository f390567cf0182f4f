"""The stage's result: ``PointClusters``, the clusters after k folded frames with their
evidence and the pair state further updates continue from."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch

from ..errors import ShapeError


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
    joint_sums: object | None = field(default=None, compare=False, repr=False)
    """The joint test's sums over these frames (``evidence._JointSums``), which the next update extends."""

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
