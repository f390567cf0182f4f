"""What the cluster's points alone give: the rows present in a frame, robust Kabsch, and the region near them."""

from __future__ import annotations

import math
import warnings

import torch

from ..errors import ShapeError, TorchsegWarning, check_all_finite, check_shape
from ..motion import RigidMotion, kabsch
from ..scoring import DEFAULT_CHUNK_BYTES


def _present_points(ref_points, cur_points, scorer) -> tuple[torch.Tensor, torch.Tensor]:
    """The rows (P', 3) present in both, on the scorer's device and dtype, degenerate pairs merged."""
    if ref_points is None and cur_points is None:
        empty = torch.zeros(0, 3, device=scorer.device, dtype=scorer.dtype)
        return empty, empty
    if ref_points is None or cur_points is None:
        raise ShapeError("ref_points and cur_points: expected both or neither")
    check_shape("ref_points", ref_points, ("P", 3))
    check_shape("cur_points", cur_points, (ref_points.shape[0], 3))
    cur_points = cur_points.to(ref_points.device)
    present = ~(torch.isnan(ref_points).any(-1) | torch.isnan(cur_points).any(-1))
    ref = ref_points[present].to(device=scorer.device, dtype=scorer.dtype)
    cur = cur_points[present].to(device=scorer.device, dtype=scorer.dtype)
    check_all_finite({"ref_points": ref, "cur_points": cur})
    if ref.shape[0] == 2 and float((ref[1] - ref[0]).norm()) < scorer.config.degenerate_distance:
        ref, cur = ref.mean(0, keepdim=True), cur.mean(0, keepdim=True)
    return ref, cur



def region_near_points(ref_hull_points: torch.Tensor, points: torch.Tensor, radius: float,
                       chunk_bytes: int = DEFAULT_CHUNK_BYTES) -> torch.Tensor:
    """(V,) bool: hull points (V, 3) within ``radius`` (m) of any of ``points`` (P, 3) (NaN rows ignored)."""
    check_shape("ref_hull_points", ref_hull_points, ("V", 3))
    check_shape("points", points, ("P", 3))
    if not (isinstance(radius, (int, float)) and radius >= 0 and math.isfinite(radius)):
        raise ShapeError(f"radius: expected a finite number >= 0, got {radius!r}")
    p = points[~torch.isnan(points).any(-1)].to(device=ref_hull_points.device, dtype=ref_hull_points.dtype)
    V = ref_hull_points.shape[0]
    if p.shape[0] == 0 or V == 0:
        return torch.zeros(V, dtype=torch.bool, device=ref_hull_points.device)
    step = max(1, chunk_bytes // (p.shape[0] * ref_hull_points.element_size()))
    out = [torch.cdist(h, p).min(-1).values <= radius for h in ref_hull_points.split(step)]
    return torch.cat(out)



def robust_kabsch(source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None,
                  inlier_distance: float = 0.02) -> tuple[RigidMotion, torch.Tensor]:
    """Kabsch that survives one wrong point: source, target (P, 3), weights (P,) or None.

    With every residual under ``inlier_distance`` (m) this is plain weighted Kabsch. Else,
    for P >= 4, the P leave-one-out fits are solved in one batch, the one whose kept points
    fit best is taken, and the points within ``inlier_distance`` of it are refitted. Returns
    the motion () and the inlier mask (P,) bool (all True when nothing could be rejected;
    with P == 3 a wrong point cannot be told from the points alone).
    """
    check_shape("source", source, ("P", 3))
    check_shape("target", target, ("P", 3))
    P = source.shape[0]
    if P < 3:
        raise ShapeError(f"source: expected at least 3 points, got {P}")
    w = torch.ones(P, device=source.device, dtype=source.dtype) if weights is None else weights.to(source)
    check_shape("weights", w, (P,))
    full = kabsch(source, target, w)
    residual = (full.apply(source) - target).norm(dim=-1)
    inliers = torch.ones(P, dtype=torch.bool, device=source.device)
    if P < 4 or float(residual.max()) <= inlier_distance:
        return full, inliers
    keep = ~torch.eye(P, dtype=torch.bool, device=source.device)  # (P, P): fit j drops point j
    loo = kabsch(source.expand(P, P, 3), target.expand(P, P, 3), w * keep)
    r = (loo.apply(source.expand(P, P, 3)) - target).norm(dim=-1)  # (P fits, P points)
    cost = (w * keep * r.square()).sum(-1)
    best = int(cost.argmin())
    inliers = r[best] <= inlier_distance
    if int(inliers.sum()) < 3:
        warnings.warn(f"robust_kabsch: no 3-point fit has 3 of the {P} points within {inlier_distance} m; "
                      "the plain fit of all of them is used", TorchsegWarning, stacklevel=2)
        return full, torch.ones(P, dtype=torch.bool, device=source.device)
    return kabsch(source, target, w * inliers), inliers

