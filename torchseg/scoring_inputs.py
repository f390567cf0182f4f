"""The scored regions' inputs (``torchseg.scoring``): a batch of regions padded to (B, V) with its mask,
weights and values, and the value checks of points, weights and values, one host sync when all hold."""

from __future__ import annotations

import torch

from .errors import ShapeError, check_finite, check_shape


def _padded_regions(points, weights, values, mask):
    """Regions as points (B, V, 3) zero where padded, valid (B, V), weights (B, V) zero where padded, values."""
    if isinstance(points, (list, tuple)):
        if mask is not None:
            raise ShapeError("mask: not with a list of regions (each tensor holds its valid points), got a mask")
        for b, p in enumerate(points):
            check_shape(f"points[{b}]", p, ("V", 3))
        if not points:
            raise ShapeError("points: expected at least one region, got an empty list")
        dtype, device = points[0].dtype, points[0].device
        V = max(p.shape[0] for p in points)
        P = torch.zeros(len(points), V, 3, dtype=dtype, device=device)
        valid = torch.zeros(len(points), V, dtype=torch.bool, device=device)
        for b, p in enumerate(points):
            P[b, :p.shape[0]] = p.to(device=device, dtype=dtype)
            valid[b, :p.shape[0]] = True
        extras = []
        for name, given in (("weights", weights), ("values", values)):
            if given is None:
                extras.append(None)
                continue
            if not isinstance(given, (list, tuple)) or len(given) != len(points):
                raise ShapeError(f"{name}: expected a list of {len(points)} tensors (V_b,) with a list of regions, "
                                 f"got {type(given).__name__}")
            padded = torch.zeros(len(points), V, dtype=dtype, device=device)
            for b, (g, p) in enumerate(zip(given, points)):
                check_shape(f"{name}[{b}]", g, (p.shape[0],))
                padded[b, :p.shape[0]] = g.to(device=device, dtype=dtype)
            extras.append(padded)
        weights, values = extras
    else:
        check_shape("points", points, ("B", "V", 3))
        B, V = points.shape[:2]
        if mask is None:
            valid = torch.ones(B, V, dtype=torch.bool, device=points.device)
        else:
            check_shape("mask", mask, (B, V))
            if mask.dtype != torch.bool:
                raise ShapeError(f"mask: expected dtype bool, got {mask.dtype}")
            valid = mask.to(points.device)
        P = torch.where(valid[..., None], points, 0)
        for name, given in (("weights", weights), ("values", values)):
            if given is not None:
                check_shape(name, given, (B, V))
        weights = None if weights is None else torch.where(valid, weights.to(P), 0)
        values = None if values is None else torch.where(valid, values.to(P), 0)
    if not P.is_floating_point():
        raise ShapeError(f"points: expected a floating dtype, got {P.dtype}")
    W = valid.to(P.dtype) if weights is None else weights * valid
    _check_region(P, W, values)
    return P, valid, W, values


def _check_region(p: torch.Tensor, w: torch.Tensor | None, values: torch.Tensor | None) -> None:
    """Finite points, finite weights >= 0, values in [0, 1] (each when given): one host sync when all hold."""
    flags = [torch.isfinite(p).all()]
    if w is not None:
        flags += [torch.isfinite(w).all(), (w >= 0).all()]
    if values is not None:
        flags += [torch.isfinite(values).all(), ((values >= 0) & (values <= 1)).all()]
    if bool(torch.stack(flags).all()):
        return
    check_finite("points", p)
    if w is not None:
        check_finite("weights", w)
        if bool((w < 0).any()):
            raise ShapeError(f"weights: expected non-negative values, got minimum {float(w.min())}")
    if values is not None:
        check_finite("values", values)
        raise ShapeError(f"values: expected values in [0, 1], got range [{float(values.min())}, "
                         f"{float(values.max())}]")
