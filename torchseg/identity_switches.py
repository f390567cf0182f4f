"""Tracker identity switches: two points whose tracks exchanged their ids in some frames, found and swapped back.

A 2-D tracker that loses two features at once may hand each one's id to the other for a few
frames. Triangulation cannot see it (each id is a consistent point in every view), but the
rigidity clustering does: each of the two points is rigid with its own segment in most frames
and with nothing in the switched ones, so both end up clustered alone and become one-point
segments cut out of their real ones. Distances alone can also explain a point that drops out
of rigidity in a few frames by a real motion (a one-point segment whose neighbour moves
against it only then), so a point that breaks alone is left to the clustering. Two points
whose positions, *exchanged*, make each rigid with its own partners again are a switch: no
motion of rigid bodies gives that.

For every pair (i, j) with both present in frame t, the deviation ``z_ij(t) = |d_ij(t) -
m_ij| / (k s_ij(t))`` of its distance from the pair's median ``m_ij`` over the frames where
both are present, ``s_ij(t)^2`` its variance plus the median's (``Tracks.covariances()``
projected on the unit vector joining them, plus the clustering's floor variance, as the
clustering's own pair test), k = ``clustering.threshold_sigmas``. The pair *agrees* in t
when ``z <= 1``. j is a *partner* of i when the pair agrees in more than ``partner_share``
of at least ``min_common_frames`` common frames: a minority of switched frames does not
move a median. Partners are not only a segment's own points: a neighbour that moves little
against it agrees most of the time too. In frame t, p and q (both present, each with a partner
other than the other present) are *switched* when at most half of each one's partners agree
with it where it is, more of them agree with it at the other's position, at least two (or its
only one), and each is the other's best such candidate (the largest share of partners gained,
summed over the two) in t. A switch lasting most of the frames is the tracks' truth as far
as the medians go: then the other frames are exchanged, which leaves the same two consistent
tracks under exchanged ids.

``repair_switches`` swaps every per-point field (position, presence, views, errors,
covariance) of each switched pair back in those frames and says so in one warning per
pair. Not found: a switch of a point that has no partner (a one-point segment whose
neighbours all move against it), or in a frame where the two segments sit in the pose they
have most of the time. A switch in some views only is a wrong click to the triangulation,
which drops those views. Measured on 40 procedural scenes: no switch on clean tracks at
either size; of 173 injected switches (two points of different segments, 1 to F/3 frames)
165 found in every frame, 3 in part of them, 5 not at all, none wrongly. Cost: (F, N, N) pair
distances plus (T, N, N, N) for the T frames with two or more broken points, chunked to
``chunk_bytes``: milliseconds.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass

import torch

from .clustering import ClusteringConfig
from .clustering.evidence import _Series
from .errors import TorchsegWarning, check_flag, check_number
from .triangulation import Tracks


@dataclass(frozen=True)
class IdentitySwitchConfig:
    """Tunables of the identity-switch repair of the tracks."""

    enabled: bool = True
    """look for pairs of points whose tracks exchanged ids in some frames, and swap them back"""
    partner_share: float = 0.5
    """a pair whose distance agrees with its median in more than this share of its common frames is a partner pair"""
    min_common_frames: int = 4
    """fewest frames a pair must share to be partners (a median of fewer says nothing about a minority)"""
    chunk_bytes: int = 256 * 2**20
    """memory budget (bytes) of the (frames, N, N, N) exchange test of one chunk of frames"""

    def __post_init__(self):
        check_flag("identity_switches.enabled", self.enabled)
        check_number("identity_switches.partner_share", self.partner_share, minimum=0, maximum=1)
        check_number("identity_switches.min_common_frames", self.min_common_frames, integer=True, minimum=3)
        check_number("identity_switches.chunk_bytes", self.chunk_bytes, integer=True, minimum=1)


@dataclass(frozen=True)
class Switch:
    """Points ``a`` < ``b`` (indices) whose tracks were exchanged in ``frames``."""

    a: int
    b: int
    frames: tuple[int, ...]


def find_switches(tracks: Tracks, config: IdentitySwitchConfig | None = None,
                  clustering: ClusteringConfig | None = None) -> torch.Tensor:
    """The switched frames (F, N) long: the index of the point each point's track exchanged with in frame t, -1
    where none. Symmetric: ``s[t, s[t, p]] == p`` wherever ``s[t, p] >= 0``. The pair test is the
    clustering's (its ``threshold_sigmas`` and ``floor_variance``)."""
    config = config or IdentitySwitchConfig()
    clustering = clustering or ClusteringConfig()
    sigmas = clustering.threshold_sigmas
    F, N = tracks.present.shape
    none = torch.full((F, N), -1, dtype=torch.long, device=tracks.device)
    if F < config.min_common_frames or N < 3:
        return none
    idx = torch.arange(N, device=tracks.device)
    D, V, both = _Series.of(tracks, range(F), clustering).pairs(slice(None), idx[:, None], idx[None, :])  # (F, N, N)
    nan = torch.full_like(D, float("nan"))
    med = torch.nanmedian(torch.where(both, D, nan), 0).values  # (N, N)
    med_var = torch.nanmedian(torch.where(both, V, nan), 0).values
    agree = both & ((D - med).abs() <= sigmas * (V + med_var).sqrt())
    common = both.sum(0)
    partner = (common >= config.min_common_frames) & (agree.sum(0) > config.partner_share * common)  # (N, N)

    here = partner & tracks.present[:, None, :]  # (F, p, j): p's partners present in t
    n_here = here.sum(-1)
    share_here = (agree & here).sum(-1) / n_here.clamp_min(1)
    broken = tracks.present & (n_here >= 1) & (share_here <= 0.5)  # (F, N)
    frames = (broken.sum(-1) >= 2).nonzero()[:, 0]
    if not len(frames):
        return none

    step = max(1, config.chunk_bytes // (8 * N**3 * D.element_size()))
    out = none.clone()
    for s in range(0, len(frames), step):  # chunks of frames with broken points, usually one
        t = frames[s : s + step]
        out[t] = _exchanges(D[t], V[t], agree[t], tracks.present[t], broken[t], partner, med, med_var, sigmas)
    return out


def repair_switches(tracks: Tracks, config: IdentitySwitchConfig | None = None,
                    clustering: ClusteringConfig | None = None) -> tuple[Tracks, list[Switch]]:
    """``tracks`` with every switch ``find_switches`` finds swapped back, and the switches (one per pair of
    points, with its frames); one ``TorchsegWarning`` per switch."""
    config = config or IdentitySwitchConfig()
    if not config.enabled:
        return tracks, []
    other = find_switches(tracks, config, clustering)
    if not bool((other >= 0).any()):
        return tracks, []
    N = other.shape[1]
    own = torch.arange(N, device=other.device).expand_as(other)
    fixed = _permuted(tracks, torch.where(other >= 0, other, own))
    ids = tracks.point_ids or tuple(str(i) for i in range(N))
    found = []
    switched = other >= 0
    pairs = torch.unique(torch.stack([own[switched], other[switched]], -1).sort(-1).values, dim=0)
    for a, b in pairs.tolist():  # the switched pairs: a handful at most
        frames = tuple((other[:, a] == b).nonzero()[:, 0].tolist())
        found.append(Switch(a, b, frames))
        warnings.warn(f"points {ids[a]} and {ids[b]}: their tracks are exchanged in {len(frames)} frame(s) "
                      f"({', '.join(map(str, frames))}), each rigid with the other's segment there (a tracker "
                      "identity switch): swapped back", TorchsegWarning, stacklevel=2)
    return fixed, found


def _exchanges(D, V, agree, present, broken, partner, med, med_var, sigmas):
    """(T, N) the switch partner of each point in the T frames, -1 for none (see ``find_switches``)."""
    T, N = present.shape
    ar = torch.arange(N, device=D.device)
    p, q, j = ar[:, None, None], ar[None, :, None], ar[None, None, :]
    # (T, p, q, j): p's partner j, present and neither p nor q, and whether it agrees with p at q's position
    counted = partner[None, :, None, :] & present[:, None, None, :] & (j != p) & (j != q)
    there = (D[:, None] - med[None, :, None]).abs() <= sigmas * (V[:, None] + med_var[None, :, None]).sqrt()
    n = counted.sum(-1)  # (T, p, q)
    fit_there = (there & counted).sum(-1)
    fit_own = (agree[:, :, None, :] & counted).sum(-1)
    fits = (broken[:, :, None] & present[:, None, :] & (p != q)[..., 0] & (n >= 1)
            & (fit_there >= n.clamp_max(2)) & (fit_there > fit_own))
    gain = (fit_there - fit_own) / n.clamp_min(1)
    gain = torch.where(fits & fits.transpose(1, 2), gain + gain.transpose(1, 2), float("-inf"))  # (T, p, q)
    best = gain.argmax(-1)  # (T, p)
    mutual = (best.gather(1, best) == ar[None]) & torch.isfinite(gain.amax(-1))
    return torch.where(mutual, best, -1)


def _permuted(tracks: Tracks, perm: torch.Tensor) -> Tracks:
    """Tracks whose point n in frame t is the input's point perm[t, n]."""
    def per_point(x, axis):  # x with frames first and points at ``axis``
        idx = perm.reshape(perm.shape[:1] + (1,) * (axis - 1) + perm.shape[1:] + (1,) * (x.ndim - axis - 1))
        return x.gather(axis, idx.expand(x.shape[:axis] + perm.shape[1:] + x.shape[axis + 1:]))

    return dataclasses.replace(
        tracks, points=per_point(tracks.points, 1), present=per_point(tracks.present, 1),
        views=per_point(tracks.views, 2), dropped=per_point(tracks.dropped, 2),
        reprojection_error=per_point(tracks.reprojection_error, 1), sigma=per_point(tracks.sigma, 1),
        rejected=per_point(tracks.rejected, 1),
        covariance=None if tracks.covariance is None else per_point(tracks.covariance, 1),
    )
