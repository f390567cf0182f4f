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
the previous one: clusters never merge while frames follow. A point rejected by every
cluster only because of that waits in the pool for a frame instead of founding a cluster.
A point rigid with several clusters stays undecided, label -1 and ``ambiguous``, until the
evidence rejects all but one; one seen only while the segments were in one relative pose
stays so for good. After the last frame (``last``) no evidence is left to wait for: a point open
for several clusters joins the one the best partition puts it with, where its joint-test
score ``(chi2 - dof) / sqrt(2 dof)`` is better than with every other open cluster it was
seen with by k (= ``threshold_sigmas``) standard deviations; a point near a joint, which
fits both about as well, stays undecided. (A thigh that moves a few degrees against its
shin keeps most of its points rigid with both, and without this they were left out of
its segment for good: procedural quadruped seed 32 kept 1 of its 4 points.) And clusters
that the history alone kept apart merge: those whose union is mutually rigid and that the
best partition puts together. (A pair ratio near 1 that crosses it a frame early can send
two points of one segment through different clusters in the early folds; procedural chain
seed 35 with its cameras turned 0.1 degrees grew two one-point segments out of one link.) The
reference frame alone gives one cluster of all points present in it; points never
present with another have label -1 and are not ambiguous. The result depends only on
the folded frames and their order: ``cluster_points`` folds them one by one exactly as
repeated ``update_clusters`` calls would (``last`` at the last).

Layout, one concept a module; each imports only those above it in this list:

- ``config``: ``ClusteringConfig``
- ``result``: ``PointClusters``                                     (imports none of these)
- ``evidence``: the pair evidence (``_Series``, ``_PairState``, ``_fold``, ``_ratio``,
  ``_evidence``) and the joint test's sums kept between folds (``_JointSums``)  (config)
- ``joint_test``: the fit of a point to a cluster (``_fits``, ``_fit``, ``_gls_chi2``, ``_gls_sums``)
                                                                     (config, evidence)
- ``partition``: the best partition (``_linkage``, ``_partition``) and the label
  bookkeeping (``_compact``, ``_canonical``)                         (config, evidence, joint_test)
- ``steps``: one folded frame's split, join and form (``_step``)     (config, evidence, joint_test, partition)
- ``folding``: ``cluster_points``, ``update_clusters``: what the pipeline calls  (all of the above)

Every name is importable from ``torchseg.clustering`` as before the split.
"""

from .config import ClusteringConfig
from .evidence import (
    _chi2_quantile_table,
    _chi2_quantiles,
    _evidence,
    _fold,
    _JointSums,
    _link,
    _PairState,
    _ratio,
    _Series,
    _Sums,
)
from .folding import _check_tracks, _frame, cluster_points, update_clusters
from .joint_test import _apart, _fit, _fit_scores, _fits, _gls_chi2, _gls_score, _gls_sums, _members, _undecided
from .partition import _canonical, _compact, _dissolve, _linkage, _majority, _merge_rigid, _partition, _regroup
from .result import PointClusters
from .steps import _challenged, _form, _step

__all__ = [
    "ClusteringConfig", "PointClusters", "cluster_points", "update_clusters",
    # private names, importable as before the split (tests reach some)
    "_JointSums", "_PairState", "_Series", "_Sums", "_apart", "_canonical", "_challenged", "_check_tracks",
    "_chi2_quantile_table", "_chi2_quantiles", "_compact", "_dissolve", "_evidence", "_fit", "_fit_scores", "_fits",
    "_fold", "_form", "_frame", "_gls_chi2", "_gls_score", "_gls_sums", "_link",
    "_linkage", "_majority", "_members", "_merge_rigid", "_partition", "_ratio", "_regroup", "_step", "_undecided",
]
