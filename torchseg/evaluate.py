"""Scores against ground truth: clustering agreement, segment IoU, motion error.

Used by the tests, the benchmarks and the report; never by the pipeline itself.
"""

from __future__ import annotations

import torch

from .errors import ShapeError, check_shape


def adjusted_rand_index(labels_a: torch.Tensor, labels_b: torch.Tensor) -> float:
    """Adjusted Rand index of two labellings (N,) of the same items (1.0: identical up to renaming)."""
    check_shape("labels_a", labels_a, ("N",))
    check_shape("labels_b", labels_b, ("N",))
    if labels_a.shape != labels_b.shape:
        raise ShapeError(f"labels: expected equal lengths, got {labels_a.shape[0]} and {labels_b.shape[0]}")
    n = labels_a.shape[0]
    if n < 2:
        return 1.0
    _, a = torch.unique(labels_a, return_inverse=True)
    _, b = torch.unique(labels_b, return_inverse=True)
    table = torch.zeros(int(a.max()) + 1, int(b.max()) + 1, dtype=torch.float64)
    table.index_put_((a.cpu(), b.cpu()), torch.ones(n, dtype=torch.float64), accumulate=True)

    def comb2(x):
        return (x * (x - 1) / 2).sum()

    index = comb2(table)
    sum_a, sum_b = comb2(table.sum(1)), comb2(table.sum(0))
    expected = sum_a * sum_b / (n * (n - 1) / 2)
    maximum = (sum_a + sum_b) / 2
    if maximum == expected:
        return 1.0
    return float((index - expected) / (maximum - expected))


def mask_iou(a: torch.Tensor, b: torch.Tensor) -> float:
    """Intersection over union of two boolean masks of one shape (1.0 when both are empty)."""
    if a.shape != b.shape:
        raise ShapeError(f"masks: expected equal shapes, got {tuple(a.shape)} and {tuple(b.shape)}")
    union = (a | b).sum()
    if union == 0:
        return 1.0
    return float((a & b).sum() / union)


def truth_partition(labels_inside: torch.Tensor, hull: torch.Tensor, chunk: int = 4096) -> torch.Tensor:
    """Ground-truth labels of every hull voxel (X, Y, Z) long, 0 outside the hull.

    ``labels_inside`` (X, Y, Z): 1 + segment index for voxel centres inside a true mesh
    (``GroundTruth.labels``), 0 elsewhere. Hull voxels outside every mesh (the hull's
    phantom volume and its discretisation shell) take the label of the nearest inside
    voxel, so the truth partitions the hull as a segmentation must.
    """
    check_shape("hull", hull, tuple(labels_inside.shape))
    out = torch.zeros_like(labels_inside, dtype=torch.long)
    idx = hull.nonzero()
    lab = labels_inside[hull].long()
    inside = lab > 0
    if bool(inside.any()) and not bool(inside.all()):
        src, src_lab = idx[inside].float(), lab[inside]
        far = idx[~inside].float()
        nearest = torch.cat([torch.cdist(c, src).argmin(1) for c in far.split(chunk)])
        lab[~inside] = src_lab[nearest]
    out[hull] = lab
    return out


def score_segmentation(labels: torch.Tensor, resolved: torch.Tensor, segment_ids, truth: torch.Tensor,
                       motions=None, true_motions=None, centroids=None) -> dict:
    """Per true segment: the best-matching predicted segment, its IoU and motion error.

    labels/resolved (X, Y, Z) predicted (FORMAT.md values), truth (X, Y, Z) from
    ``truth_partition`` (1 + true segment index). The match is the predicted segment whose
    resolved mask overlaps the true segment best. With motions (S, F) predicted,
    true_motions (S_true, F) and centroids (S_true, 3), motion errors are measured at the
    true segment's centroid. Returns {"segments": [...], "mean_iou", "mean_iou_labels",
    "max_rotation_deg", "max_translation_mm"}.
    """
    from .motion import motion_error

    ids = [int(i) for i in segment_ids]
    rows = []
    for s in range(1, int(truth.max()) + 1):
        true_mask = truth == s
        ious = [mask_iou(resolved == i, true_mask) for i in ids]
        k = max(range(len(ids)), key=lambda j: ious[j]) if ids else None
        row = {"truth": s, "match": ids[k] if k is not None else None, "iou": ious[k] if k is not None else 0.0,
               "iou_labels": mask_iou(labels == ids[k], true_mask) if k is not None else 0.0}
        if k is not None and motions is not None and true_motions is not None:
            F = motions.batch_shape[1]
            c = centroids[s - 1].to(motions.t).expand(F, 3)
            rot, trans = motion_error(motions[k], true_motions[s - 1].to(motions.device, motions.dtype), c)
            row["rotation_deg"] = float(rot.max()) * 180 / 3.141592653589793
            row["translation_mm"] = float(trans.max()) * 1000
        rows.append(row)
    out = {"segments": rows, "mean_iou": sum(r["iou"] for r in rows) / max(len(rows), 1),
           "mean_iou_labels": sum(r["iou_labels"] for r in rows) / max(len(rows), 1)}
    if rows and "rotation_deg" in rows[0]:
        out["max_rotation_deg"] = max(r["rotation_deg"] for r in rows)
        out["max_translation_mm"] = max(r["translation_mm"] for r in rows)
    return out


def score_run(result, truth) -> dict:
    """Scores of a ``pipeline.RunResult`` against a synthetic ``GroundTruth``.

    Segment IoU (resolved labels, and the paper's exclusive labels), motion error at each
    true segment's centroid (max over frames), ambiguous voxels as a fraction of the
    reference hull, and the adjusted Rand index of the point clusters.
    """
    seg, grid = result.segmentation, result.grid
    hull = result.hulls[result.scene.reference_frame].cpu()
    part = truth_partition(truth.labels(grid), hull)
    centroids = torch.stack([
        grid.index_to_world((part == s).nonzero().double()).mean(0) if bool((part == s).any())
        else torch.full((3,), float("nan"), dtype=torch.float64)
        for s in range(1, len(truth.segment_names) + 1)
    ])
    out = score_segmentation(seg.labels.cpu(), seg.resolved.cpu(), seg.segment_ids, part,
                             seg.motions.to("cpu", torch.float64), truth.motions.to(dtype=torch.float64), centroids)
    for row in out["segments"]:
        row["name"] = truth.segment_names[row["truth"] - 1]
    out["ambiguous_fraction"] = seg.ambiguous_voxels / max(int(hull.sum()), 1)
    point_label = torch.full((len(result.scene.point_ids),), -1, dtype=torch.long)
    for i, pts in enumerate(seg.segment_points):
        point_label[list(pts)] = i
    clustered = point_label >= 0
    out["cluster_ari"] = (adjusted_rand_index(point_label[clustered], truth.point_segment[clustered])
                          if int(clustered.sum()) > 1 else 1.0)
    return out


def accuracy_table(scores: dict) -> dict:
    """``score_run`` scores flattened for the report: {measure: number or {segment: number}}."""
    rows = scores["segments"]
    out = {
        "mean IoU (resolved)": scores["mean_iou"],
        "mean IoU (exclusive labels)": scores["mean_iou_labels"],
        "ambiguous fraction of the hull": scores["ambiguous_fraction"],
        "point clusters ARI": scores["cluster_ari"],
        "IoU per segment": {r["name"]: r["iou"] for r in rows},
    }
    if "max_rotation_deg" in scores:
        out["max rotation error (deg)"] = {r["name"]: r["rotation_deg"] for r in rows}
        out["max translation error (mm)"] = {r["name"]: r["translation_mm"] for r in rows}
    return out


def naive_labels(result) -> torch.Tensor:
    """The naive baseline (X, Y, Z) long: every reference hull voxel takes the cluster of its nearest point.

    The clusters are the run's own (``result.segmentation.segment_points``), the points their
    triangulated reference positions; labels are 1 + segment index, 0 outside the hull (and
    everywhere when no point is present at the reference frame).
    """
    ref = result.scene.reference_frame
    hull = result.hulls[ref].cpu()
    out = torch.zeros(hull.shape, dtype=torch.long)
    pts, owner = [], []
    for s, members in enumerate(result.segmentation.segment_points):
        for n in members:
            p = result.tracks.points[ref, n].cpu().double()
            if not bool(torch.isnan(p).any()):
                pts.append(p)
                owner.append(s + 1)
    if not pts:
        return out
    centres = result.grid.index_to_world(hull.nonzero().double())
    P = torch.stack(pts)
    nearest = torch.cat([torch.cdist(c, P).argmin(1) for c in centres.split(8192)])
    out[hull] = torch.tensor(owner)[nearest]
    return out


def _partition(result, truth) -> torch.Tensor:
    return truth_partition(truth.labels(result.grid), result.hulls[result.scene.reference_frame].cpu())


def matched_segments(result, truth, part: torch.Tensor | None = None) -> list[int | None]:
    """Per true segment: the index (into ``segment_ids``) of the predicted segment whose resolved voxels match it best
    (IoU), None where the truth has no voxel in the hull or nothing was found."""
    part = _partition(result, truth) if part is None else part
    resolved = result.segmentation.resolved.cpu()
    ids = list(result.segmentation.segment_ids)
    out = []
    for s in range(len(truth.segment_names)):
        true_mask = part == s + 1
        if not ids or not bool(true_mask.any()):
            out.append(None)
            continue
        out.append(max(range(len(ids)), key=lambda j: mask_iou(resolved == ids[j], true_mask)))
    return out


def flat_bound(result, truth, part: torch.Tensor | None = None) -> tuple[float, float]:
    """What the voxels the resolution left flat cost: their share of the reference hull, and the mean resolved IoU
    (each true segment against its match, ``matched_segments``, as ``score_run``'s) were each of them given the
    segment matched to its true segment, where that segment's candidate mask (``membership``) holds it or no mask
    does. Flat: the resolution's margin (``confidence``) below ``segmentation.resolution_flat_margin``, the voxels
    its random walk settles. The decided voxels are kept, so the gap to the run's IoU is what a better settle of
    the flat ones could gain at most (with these segments and motions)."""
    seg = result.segmentation
    part = _partition(result, truth) if part is None else part
    resolved = seg.resolved.cpu().long()
    hull = resolved >= 0
    ids = list(seg.segment_ids)
    matched = matched_segments(result, truth, part)
    margin = result.config.segmentation.resolution_flat_margin
    flat = hull & (seg.confidence.cpu() < margin)
    # the index of the segment matched to each voxel's true segment, -1 where none
    match = torch.tensor([-1 if k is None else k for k in matched], dtype=torch.long)
    target = torch.where(part > 0, match[(part - 1).clamp_min(0)], -1)
    membership = seg.membership.cpu()
    claimed = membership.any(0)
    allowed = torch.zeros_like(flat)
    known = target >= 0
    at = known.nonzero()
    allowed[known] = membership[target[known], at[:, 0], at[:, 1], at[:, 2]] | ~claimed[known]
    lut = torch.tensor(ids, dtype=torch.long)
    bound = torch.where(flat & allowed, lut[target.clamp_min(0)], resolved)
    S = len(truth.segment_names)
    iou = sum(mask_iou(bound == ids[k], part == s + 1) if k is not None else 0.0 for s, k in enumerate(matched)) / S
    share = float(flat.sum() / hull.sum().clamp_min(1))
    return share, iou


def motion_errors(result, truth, part: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Per true segment and frame (S_true, F): rotation (degrees) and translation (mm at the true
    segment's centroid) error of the predicted segment that matches it best (resolved IoU)."""
    from .motion import motion_error

    seg, grid = result.segmentation, result.grid
    part = _partition(result, truth) if part is None else part
    S, F = len(truth.segment_names), truth.motions.batch_shape[1]
    rot = torch.full((S, F), float("nan"), dtype=torch.float64)
    trans = torch.full((S, F), float("nan"), dtype=torch.float64)
    motions = seg.motions.to("cpu", torch.float64)
    for s, k in enumerate(matched_segments(result, truth, part)):
        if k is None:
            continue
        true_mask = part == s + 1
        centre = grid.index_to_world(true_mask.nonzero().double()).mean(0).expand(F, 3)
        r, t = motion_error(motions[k], truth.motions[s].to(dtype=torch.float64), centre)
        rot[s], trans[s] = r * 180 / 3.141592653589793, t * 1000
    return rot, trans


def joint_errors(result, truth, part: torch.Tensor | None = None) -> list[float | None]:
    """Per true joint: the distance (mm) of the fitted joint centre between the two matched segments
    from the true centre (from the true axis line, for a hinge); None where no such joint was fitted."""
    seg, grid = result.segmentation, result.grid
    hull = result.hulls[result.scene.reference_frame].cpu()
    part = truth_partition(truth.labels(grid), hull) if part is None else part
    resolved = seg.resolved.cpu()
    ids = list(seg.segment_ids)
    match = {}
    for s in range(len(truth.segment_names)):
        true_mask = part == s + 1
        if ids and bool(true_mask.any()):
            match[s] = ids[max(range(len(ids)), key=lambda j: mask_iou(resolved == ids[j], true_mask))]
    fitted = {frozenset((j.parent, j.child)): j for j in result.kinematics.joints}
    out = []
    for tj in truth.joints:
        a, b = match.get(tj["parent"]), match.get(tj["child"])
        j = fitted.get(frozenset((a, b))) if a is not None and b is not None and a != b else None
        if j is None or j.type in ("rigid", "undetermined"):
            out.append(None)
            continue
        d = torch.tensor(j.center, dtype=torch.float64) - torch.tensor(tj["center"], dtype=torch.float64)
        if tj["axis"] is not None:
            axis = torch.tensor(tj["axis"], dtype=torch.float64)
            d = d - (d @ axis) * axis
        out.append(float(d.norm()) * 1000)
    return out
