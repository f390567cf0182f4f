"""The fused kernel of the ``nearest`` score (``backend="compiled"`` of ``torchseg.scoring``): one loop over
candidates and points under ``torch.compile``, padded to fixed sizes; eager from then on, with a warning, if
compiling fails."""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING

import torch

from .errors import TorchsegWarning

if TYPE_CHECKING:
    from .scoring import ScoredRegion


# the compiled kernel is traced with V and the candidate count as dynamic sizes; padding
# both keeps them away from the sizes 0 and 1 that torch.compile specialises on
_PAD_POINTS = 16
_COMPILED_CANDIDATES = 64


def _nearest_kernel(A, D, w, v, table, hi, strides):
    # A (c, 12) affine rows, D (3, V) centred voxel-unit points, w (V,) unit weights, v (V,)
    # values or None, hi (3,) clamp bounds, strides (3,) int32: one fused loop under torch.compile
    dx, dy, dz = D[0], D[1], D[2]
    a = A.unsqueeze(-1)
    x = (a[:, 0] * dx + a[:, 1] * dy + a[:, 2] * dz + a[:, 3]).clamp_min(0)
    y = (a[:, 4] * dx + a[:, 5] * dy + a[:, 6] * dz + a[:, 7]).clamp_min(0)
    z = (a[:, 8] * dx + a[:, 9] * dy + a[:, 10] * dz + a[:, 11]).clamp_min(0)
    i = torch.minimum(x, hi[0]).to(torch.int32)
    j = torch.minimum(y, hi[1]).to(torch.int32)
    k = torch.minimum(z, hi[2]).to(torch.int32)
    flat = i * strides[0] + j * strides[1] + k
    # a float64 sum: V ~ 1e5 float32 terms summed in sequence would lose ~1e-5
    if v is None:
        return (table[flat] * w).sum(-1, dtype=torch.float64).to(A.dtype)
    return (1 - ((table[flat] - v).square() * w).sum(-1, dtype=torch.float64)).to(A.dtype)


_compiled = {"fn": None, "failed": False}


def _compiled_available() -> bool:
    return not _compiled["failed"] and hasattr(torch, "compile")


def _nearest_compiled(region: ScoredRegion, A: torch.Tensor) -> torch.Tensor | None:
    """The fused kernel over fixed-size candidate chunks; None (and eager from then on) if compiling fails."""
    tg = region.target
    V = region.count
    Vp = -(-max(V, 2) // _PAD_POINTS) * _PAD_POINTS
    D = torch.zeros(3, Vp, device=tg.device, dtype=tg.dtype)
    D[:, :V] = region.homogeneous[:3]
    w = torch.zeros(Vp, device=tg.device, dtype=tg.dtype)
    w[:V] = region.unit_weights  # padded points weigh nothing
    v = None
    if region.values is not None:
        v = torch.zeros(Vp, device=tg.device, dtype=tg.dtype)
        v[:V] = region.values
    hi, strides = tg.upper, tg.int_strides
    K = A.shape[0]
    c = _COMPILED_CANDIDATES
    Kp = -(-K // c) * c
    Ap = torch.cat([A.reshape(K, 12), A[:1].reshape(1, 12).expand(Kp - K, 12)])
    if _compiled["fn"] is None:
        _compiled["fn"] = torch.compile(_nearest_kernel, dynamic=True)
    try:
        # a fresh tensor per chunk: torch.compile specialises on storage offsets
        out = [_compiled["fn"](Ap[s:s + c].clone(), D, w, v, tg.table, hi, strides) for s in range(0, Kp, c)]
    except Exception as error:  # noqa: BLE001 - any compiler failure falls back to eager
        _compiled["failed"] = True
        warnings.warn(f"score_rigid_motions: torch.compile failed ({error!r}); the eager backend scores from now on "
                      "(same scores, slower)", TorchsegWarning, stacklevel=3)
        return None
    return torch.cat(out)[:K]
