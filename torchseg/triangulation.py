"""N-view triangulation of observation points, batched over frames and points in one solve.

For every point and frame (all at once, chunked to a memory budget):

1. the measured pixels are undistorted (``Cameras.undistort``, kornia) and mapped through
   K^-1 to normalised image coordinates;
2. linear DLT over every view that sees the point: the (2C, 4) system with zero rows for
   the other views, solved as the smallest eigenvector of A^T A. The world is first moved
   to the mean camera centre and scaled by the cameras' RMS spread about it, so that the
   columns of A have comparable size (Hartley's normalisation; K^-1 does the pixel side);
3. a few Gauss-Newton steps on the reprojection error in ideal (undistorted) pixels;
4. wrong clicks: while a point keeps at least ``min_views`` views, a point whose worst
   residual exceeds ``outlier_px`` is re-triangulated leaving out each view in turn (all
   variants batched). The view whose removal leaves the most consistent set is dropped
   when its error against that set's point exceeds ``max(outlier_px, outlier_ratio *
   median error of the set)``; at most ``max_outlier_rounds`` views per point;
5. a point behind (or on the plane of) a camera it uses is rejected.

A point seen by fewer than ``min_views`` cameras in a frame is *missing* there: NaN in
``Tracks.points`` and False in ``Tracks.present``, not an error.

Uncertainty: the pixel noise sigma_px is estimated robustly from the residuals of all
points and frames, ``1.4826 * median(|r_i| / sqrt(1 - h_i))`` over the residual components
r_i of the used views, h_i the leverage of component i (``J_i (J^T J)^-1 J_i^T``: the fit
shrinks residual i to variance sigma_px^2 (1 - h_i), so every studentised residual is
N(0, sigma_px^2) however many views the point has), floored at ``pixel_noise_floor_px``.
The 3-D covariance of a point is ``Tracks.covariance`` = sigma_px^2 (J^T J)^-1 with J
(2n, 3) the pixel Jacobian of its n used views (first-order propagation: depth, focal
length and the angle spread of the rays all enter through J); ``Tracks.sigma`` is the
standard deviation along its worst direction, ``sigma_px / sqrt(lambda_min(J^T J))``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from .cameras import Cameras
from .errors import ShapeError, check_number, check_shape

#: Scale of the median absolute deviation to the standard deviation of a normal variable.
_MAD_TO_SIGMA = 1.4826


@dataclass(frozen=True)
class TriangulationConfig:
    """Tunables of the triangulation stage."""

    min_views: int = 2
    """fewest cameras that must see a point in a frame for it to be triangulated there (>= 2)"""
    gauss_newton_steps: int = 3
    """Gauss-Newton iterations on the reprojection error after the linear DLT (0: DLT only)"""
    outlier_px: float = 4.0
    """a view is dropped only when its error (px) against the other views' point exceeds this"""
    outlier_ratio: float = 5.0
    """... and exceeds this many times the median error (px) of the views that remain"""
    max_outlier_rounds: int = 2
    """most views dropped per point and frame (one per round; 0 disables the outlier test)"""
    min_depth: float = 0.0
    """a point must lie more than this (m) in front of every camera it uses, else it is rejected"""
    pixel_noise_px: float | None = None
    """known pixel noise (px) for the 3-D uncertainty; None: estimated from the residuals"""
    pixel_noise_floor_px: float = 0.1
    """lower bound (px) on the estimated pixel noise (noise-free data would give sigma 0)"""
    points3d_sigma_m: float = 0.0
    """3-D uncertainty (m) given to tracks read from points3d.csv (0: the clustering floor decides)"""
    undistort_iters: int = 10
    """iterations of kornia's undistortion"""
    chunk_bytes: int = 256 * 2**20
    """memory budget (bytes) of the intermediates of one chunk of points"""

    def __post_init__(self):
        check_number("triangulation.min_views", self.min_views, integer=True, minimum=2)
        for name in ("gauss_newton_steps", "max_outlier_rounds", "undistort_iters"):
            check_number(f"triangulation.{name}", getattr(self, name), integer=True, minimum=0)
        for name in ("outlier_px", "outlier_ratio", "pixel_noise_floor_px", "min_depth", "points3d_sigma_m"):
            check_number(f"triangulation.{name}", getattr(self, name), minimum=0)
        if self.pixel_noise_px is not None:
            check_number("triangulation.pixel_noise_px", self.pixel_noise_px, above=0,
                         expected="None or a number > 0")
        check_number("triangulation.chunk_bytes", self.chunk_bytes, integer=True, minimum=1)


@dataclass(frozen=True)
class Tracks:
    """3-D tracks of N points over F frames, seen by C cameras (C = 0 for given 3-D tracks).

    - ``points`` (F, N, 3) metres, NaN where missing; ``present`` (F, N) bool.
    - ``views`` (F, C, N) bool: the views the final point used; ``dropped`` (F, C, N) bool:
      views that saw the point but were dropped as wrong clicks.
    - ``reprojection_error`` (F, N) px: RMS over the used views (ideal pixels), NaN where
      missing or not measured; ``sigma`` (F, N) m: 3-D standard deviation along the worst
      direction, NaN where missing.
    - ``rejected`` (F, N) bool: seen by enough views but rejected (behind a camera,
      degenerate geometry). ``pixel_noise_px``: the pixel noise behind ``sigma``.
    - ``point_ids`` (N,) strings or None.
    - ``covariance`` (F, N, 3, 3) m^2: the 3-D covariance of every point, NaN where
      missing; None: isotropic, ``sigma^2 I`` (see ``covariances``).
    """

    points: torch.Tensor
    present: torch.Tensor
    views: torch.Tensor
    dropped: torch.Tensor
    reprojection_error: torch.Tensor
    sigma: torch.Tensor
    rejected: torch.Tensor
    pixel_noise_px: float
    point_ids: tuple[str, ...] | None = None
    covariance: torch.Tensor | None = None

    def __post_init__(self):
        check_shape("points", self.points, ("F", "N", 3))
        F, N = self.points.shape[:2]
        check_shape("present", self.present, (F, N))
        check_shape("views", self.views, (F, None, N))
        check_shape("dropped", self.dropped, tuple(self.views.shape))
        check_shape("reprojection_error", self.reprojection_error, (F, N))
        check_shape("sigma", self.sigma, (F, N))
        check_shape("rejected", self.rejected, (F, N))
        if self.covariance is not None:
            check_shape("covariance", self.covariance, (F, N, 3, 3))
        for name in ("present", "views", "dropped", "rejected"):
            if getattr(self, name).dtype != torch.bool:
                raise ShapeError(f"{name}: expected dtype torch.bool, got {getattr(self, name).dtype}")
        if self.point_ids is not None:
            if len(self.point_ids) != N:
                raise ShapeError(f"point_ids: expected {N} ids, got {len(self.point_ids)}")
            object.__setattr__(self, "point_ids", tuple(self.point_ids))

    @property
    def frames(self) -> int:
        return self.points.shape[0]

    @property
    def num_points(self) -> int:
        return self.points.shape[1]

    @property
    def device(self) -> torch.device:
        return self.points.device

    def covariances(self) -> torch.Tensor:
        """The 3-D covariance of every point (F, N, 3, 3): ``covariance``, else ``sigma^2 I``."""
        if self.covariance is not None:
            return self.covariance
        eye = torch.eye(3, dtype=self.sigma.dtype, device=self.sigma.device)
        return self.sigma.square()[..., None, None] * eye

    def to(self, device=None, dtype=None) -> Tracks:
        def move(x, floating):
            return x.to(device=device, dtype=dtype if floating else None)

        return replace(
            self,
            points=move(self.points, True), present=move(self.present, False), views=move(self.views, False),
            dropped=move(self.dropped, False), reprojection_error=move(self.reprojection_error, True),
            sigma=move(self.sigma, True), rejected=move(self.rejected, False),
            covariance=None if self.covariance is None else move(self.covariance, True),
        )


def triangulate(
    cameras: Cameras,
    uv: torch.Tensor,
    visible: torch.Tensor,
    config: TriangulationConfig | None = None,
    point_ids=None,
) -> Tracks:
    """Triangulate measured pixels uv (F, C, N, 2) seen where visible (F, C, N) into Tracks.

    ``uv`` holds distorted pixels (pixel (0, 0) is the centre of the top-left pixel); its
    entries where not visible are ignored (NaN is fine there) and must be finite where
    visible. Computes in uv's dtype on uv's device. Returns ``Tracks`` with points (F, N, 3).
    """
    config = config or TriangulationConfig()
    if not isinstance(cameras, Cameras):
        raise ShapeError(f"cameras: expected a torchseg.Cameras, got {type(cameras).__name__}")
    C = len(cameras)
    check_shape("uv", uv, ("F", C, "N", 2))
    F, _, N, _ = uv.shape
    check_shape("visible", visible, (F, C, N))
    if not uv.is_floating_point():
        raise ShapeError(f"uv: expected a floating-point tensor, got {uv.dtype}")
    if visible.dtype != torch.bool:
        raise ShapeError(f"visible: expected dtype torch.bool, got {visible.dtype}")
    visible = visible.to(uv.device)
    bad = visible & ~torch.isfinite(uv).all(-1)
    if bool(bad.any()):
        f, c, n = bad.nonzero()[0].tolist()
        raise ShapeError(
            f"uv: expected finite pixels wherever visible is True, got {uv[f, c, n].tolist()} "
            f"at frame {f}, camera {c}, point {n}"
        )
    if point_ids is not None and len(point_ids) != N:
        raise ShapeError(f"point_ids: expected {N} ids, got {len(point_ids)}")

    cams = cameras.to(device=uv.device, dtype=uv.dtype)
    geo = _Geometry.of(cams)
    centre = cams.K[:, :2, 2][None, :, None, :].expand_as(uv)
    ideal = cams.undistort(torch.where(visible[..., None], uv, centre), num_iters=config.undistort_iters)
    ideal = ideal.permute(0, 2, 1, 3).reshape(F * N, C, 2)  # (P, C, 2), P = F * N
    seen = visible.permute(0, 2, 1).reshape(F * N, C)  # (P, C)

    # the leave-one-out test solves C variants of a candidate point: budget for the worst case
    per_point = 64 * C * max(C, 1) * uv.element_size()
    step = max(1, config.chunk_bytes // per_point)
    parts = [_triangulate_chunk(geo, ideal[s : s + step], seen[s : s + step], config)
             for s in range(0, F * N, step)]
    if parts:
        cat = (torch.cat(p, 0) for p in zip(*parts, strict=True))
        X, used, dropped, ok, rejected, err, lam_min, unit_cov, noise_samples = cat
    else:
        X = uv.new_zeros(0, 3)
        used = dropped = seen
        ok = rejected = seen.new_zeros(0)
        err = lam_min = noise_samples = uv.new_zeros(0)
        unit_cov = uv.new_zeros(0, 3, 3)

    if config.pixel_noise_px is not None:
        noise = float(config.pixel_noise_px)
    elif noise_samples.numel():
        noise = max(_MAD_TO_SIGMA * float(noise_samples.median()), config.pixel_noise_floor_px)
    else:
        noise = config.pixel_noise_floor_px
    nan = torch.full_like(err, float("nan"))
    sigma = torch.where(ok, noise / lam_min.clamp_min(torch.finfo(uv.dtype).tiny).sqrt(), nan)
    covariance = torch.where(ok[:, None, None], noise**2 * unit_cov, float("nan"))
    return Tracks(
        points=torch.where(ok[:, None], X, float("nan")).reshape(F, N, 3),
        present=ok.reshape(F, N),
        views=(used & ok[:, None]).reshape(F, N, C).permute(0, 2, 1),
        dropped=dropped.reshape(F, N, C).permute(0, 2, 1),
        reprojection_error=torch.where(ok, err, nan).reshape(F, N),
        sigma=sigma.reshape(F, N),
        rejected=rejected.reshape(F, N),
        pixel_noise_px=noise,
        point_ids=None if point_ids is None else tuple(point_ids),
        covariance=covariance.reshape(F, N, 3, 3),
    )


def tracks_from_points3d(points3d: torch.Tensor, sigma: float | torch.Tensor = 0.0, point_ids=None) -> Tracks:
    """Tracks from given 3-D positions points3d (F, N, 3), NaN where missing.

    ``sigma`` (m) is the 3-D uncertainty of every point, a number or an (F, N) tensor
    (0: the clustering threshold's floor decides), isotropic: ``covariance`` is sigma^2 I.
    No views (C = 0), no reprojection error.
    """
    check_shape("points3d", points3d, ("F", "N", 3))
    if not points3d.is_floating_point():
        raise ShapeError(f"points3d: expected a floating-point tensor, got {points3d.dtype}")
    F, N, _ = points3d.shape
    finite = torch.isfinite(points3d)
    partial = finite.any(-1) & ~finite.all(-1)
    if bool(partial.any()):
        f, n = partial.nonzero()[0].tolist()
        raise ShapeError(f"points3d: expected all three coordinates or none, got {points3d[f, n].tolist()} "
                         f"at frame {f}, point {n}")
    present = finite.all(-1)
    sigma = torch.as_tensor(sigma, dtype=points3d.dtype, device=points3d.device)
    if sigma.ndim == 0:
        sigma = sigma.expand(F, N)
    check_shape("sigma", sigma, (F, N))
    if bool((present & ~(sigma >= 0)).any()):
        raise ShapeError(f"sigma: expected values >= 0 where points are present, got min {float(sigma.min())}")
    nan = torch.full((F, N), float("nan"), dtype=points3d.dtype, device=points3d.device)
    none = torch.zeros(F, 0, N, dtype=torch.bool, device=points3d.device)
    sigma = torch.where(present, sigma, nan)
    eye = torch.eye(3, dtype=points3d.dtype, device=points3d.device)
    return Tracks(
        points=torch.where(present[..., None], points3d, float("nan")),
        present=present, views=none, dropped=none, reprojection_error=nan,
        sigma=sigma, rejected=torch.zeros_like(present),
        pixel_noise_px=float("nan"), point_ids=None if point_ids is None else tuple(point_ids),
        covariance=sigma.square()[..., None, None] * eye,
    )


def scene_tracks(scene, config: TriangulationConfig | None = None) -> Tracks:
    """The Tracks of a Scene: its given ``points3d`` where present, else triangulated."""
    config = config or TriangulationConfig()
    if scene.points3d is not None:
        return tracks_from_points3d(scene.points3d, config.points3d_sigma_m, scene.point_ids)
    return triangulate(scene.cameras, scene.uv, scene.visible, config, scene.point_ids)


# internals: P = points of a chunk (frames x points flattened) ------------------------------
@dataclass(frozen=True)
class _Geometry:
    """The cameras in the form the solver uses."""

    K: torch.Tensor  # (C, 3, 3)
    R: torch.Tensor  # (C, 3, 3)
    t: torch.Tensor  # (C, 3)
    Pn: torch.Tensor  # (C, 3, 4) normalised coordinates from normalised world Y: X = origin + scale * Y
    origin: torch.Tensor  # (3,)
    scale: torch.Tensor  # ()

    @classmethod
    def of(cls, cams: Cameras) -> _Geometry:
        centres = cams.centres()  # (C, 3)
        origin = centres.mean(0)
        scale = (centres - origin).square().sum(-1).mean().sqrt()
        scale = torch.where(scale > 0, scale, torch.ones_like(scale))
        # x_cam = R (origin + scale Y) + t, divided by scale (a projective no-op)
        Pn = torch.cat([cams.R, ((cams.R @ origin + cams.t) / scale)[..., None]], -1)
        return cls(cams.K, cams.R, cams.t, Pn, origin, scale)

    def normalise(self, ideal: torch.Tensor) -> torch.Tensor:
        """Ideal pixels (P, C, 2) to normalised image coordinates (P, C, 2) (K^-1, with skew)."""
        K = self.K
        y = (ideal[..., 1] - K[:, 1, 2]) / K[:, 1, 1]
        x = (ideal[..., 0] - K[:, 0, 2] - K[:, 0, 1] * y) / K[:, 0, 0]
        return torch.stack([x, y], -1)

    def project(self, X: torch.Tensor):
        """Points X (P, 3) to ideal pixels (P, C, 2), depths (P, C), pixel Jacobians (P, C, 2, 3)."""
        Xc = torch.einsum("cij,pj->pci", self.R, X) + self.t  # (P, C, 3)
        z = Xc[..., 2]
        tiny = torch.finfo(X.dtype).eps
        zs = torch.where(z.abs() < tiny, torch.full_like(z, tiny), z)
        a, b = Xc[..., 0] / zs, Xc[..., 1] / zs
        K = self.K
        fx, s, cx, fy, cy = K[:, 0, 0], K[:, 0, 1], K[:, 0, 2], K[:, 1, 1], K[:, 1, 2]
        uv = torch.stack([fx * a + s * b + cx, fy * b + cy], -1)
        zero = torch.zeros_like(a)
        d_cam = torch.stack(
            [torch.stack([fx / zs, s / zs, -(fx * a + s * b) / zs], -1),
             torch.stack([zero, fy / zs, -fy * b / zs], -1)], -2,
        )  # (P, C, 2, 3) d pixel / d x_cam
        return uv, z, d_cam @ self.R


def _dlt(geo: _Geometry, xn: torch.Tensor, w: torch.Tensor):
    """Linear triangulation of normalised coordinates xn (P, C, 2) over views w (P, C) bool.

    Returns world points (P, 3) and whether each is finite (not at infinity), (P,).
    """
    rows = xn[..., None] * geo.Pn[:, 2:3, :] - geo.Pn[:, :2, :]  # (P, C, 2, 4)
    rows = rows * w[..., None, None].to(rows.dtype)
    M = torch.einsum("pcrk,pcrl->pkl", rows, rows)  # (P, 4, 4) = A^T A
    enough = w.sum(-1) >= 2
    # points without a system get distinct eigenvalues, so eigh and its gradient stay finite
    spare = torch.diag(torch.arange(4, 0, -1, dtype=M.dtype, device=M.device))
    M = torch.where(enough[:, None, None], M, spare)
    h = torch.linalg.eigh(M).eigenvectors[..., 0]  # (P, 4) smallest eigenvalue's vector
    hw = h[..., 3]
    finite = hw.abs() > torch.finfo(h.dtype).eps * h.norm(dim=-1)
    Y = h[..., :3] / torch.where(finite, hw, torch.ones_like(hw))[..., None]
    return geo.origin + geo.scale * Y, enough & finite


def _gauss_newton(geo: _Geometry, X: torch.Tensor, ideal: torch.Tensor, w: torch.Tensor, steps: int):
    """Refine X (P, 3) on the reprojection error of ideal pixels (P, C, 2) in views w (P, C)."""
    wf = w.to(X.dtype)[..., None]  # (P, C, 1)
    for _ in range(steps):
        uv, _, J = geo.project(X)
        r = (uv - ideal) * wf  # (P, C, 2)
        Jw = J * wf[..., None]
        H = torch.einsum("pcri,pcrj->pij", Jw, Jw)
        g = torch.einsum("pcri,pcr->pi", Jw, r)
        dX, info = torch.linalg.solve_ex(H, g)
        good = (info == 0) & torch.isfinite(dX).all(-1)
        X = X - torch.where(good[:, None], dX, torch.zeros_like(dX))
    return X


def _solve(geo: _Geometry, ideal: torch.Tensor, w: torch.Tensor, config: TriangulationConfig):
    """DLT then Gauss-Newton: points (P, 3) and whether each is usable (P,)."""
    X, ok = _dlt(geo, geo.normalise(ideal), w)
    X = _gauss_newton(geo, X, ideal, w, config.gauss_newton_steps)
    return X, ok & torch.isfinite(X).all(-1)


def _view_errors(geo: _Geometry, X: torch.Tensor, ideal: torch.Tensor):
    """Pixel error of X (P, 3) in every view (P, C), depths (P, C), Jacobians (P, C, 2, 3), residuals."""
    uv, z, J = geo.project(X)
    r = uv - ideal
    return r.norm(dim=-1), z, J, r


def _triangulate_chunk(geo: _Geometry, ideal: torch.Tensor, seen: torch.Tensor, config: TriangulationConfig):
    """One chunk of points: ideal pixels (P, C, 2) seen in views (P, C)."""
    P, C = seen.shape
    used = seen.clone()
    dropped = torch.zeros_like(seen)
    enough = seen.sum(-1) >= config.min_views
    X, solved = _solve(geo, ideal, used, config)
    ok = enough & solved
    err, *_ = _view_errors(geo, X, ideal)

    finished = torch.zeros_like(ok)
    for _ in range(config.max_outlier_rounds):
        worst = torch.where(used, err, torch.zeros_like(err)).amax(-1)
        cand = ok & ~finished & (used.sum(-1) >= config.min_views + 1) & (worst > config.outlier_px)
        idx = cand.nonzero().squeeze(1)  # (Q,)
        if idx.numel() == 0:
            break
        Q = idx.numel()
        wq = used[idx]  # (Q, C)
        keep = ~torch.eye(C, dtype=torch.bool, device=seen.device)  # variant k leaves out view k
        wv = (wq[:, None, :] & keep).reshape(Q * C, C)
        iv = ideal[idx].repeat_interleave(C, 0)  # (Q * C, C, 2)
        Xv, okv = _solve(geo, iv, wv, config)
        ev, *_ = _view_errors(geo, Xv, iv)
        ev, wv, okv, Xv = ev.reshape(Q, C, C), wv.reshape(Q, C, C), okv.reshape(Q, C), Xv.reshape(Q, C, 3)
        rest_sq = torch.where(wv, ev.square(), torch.zeros_like(ev)).sum(-1) / wv.sum(-1).clamp_min(1)
        rest_sq = torch.where(wq & okv, rest_sq, torch.full_like(rest_sq, float("inf")))
        k = rest_sq.argmin(-1)  # (Q,) the view whose removal leaves the most consistent set
        q = torch.arange(Q, device=seen.device)
        left_out = ev[q, k, k]
        rest = torch.where(wv[q, k], ev[q, k], torch.full_like(left_out[:, None], float("nan")))
        median = rest.nanmedian(-1).values
        drop = torch.isfinite(rest_sq[q, k]) & (left_out > torch.clamp(config.outlier_ratio * median,
                                                                        min=config.outlier_px))
        finished = finished.index_fill(0, idx[~drop], True)
        d_idx, d_k = idx[drop], k[drop]
        used[d_idx, d_k] = False
        dropped[d_idx, d_k] = True
        X = X.index_copy(0, d_idx, Xv[q[drop], d_k])
        err = err.index_copy(0, d_idx, ev[q[drop], d_k])

    err, z, J, r = _view_errors(geo, X, ideal)
    front = torch.where(used, z > config.min_depth, torch.ones_like(used)).all(-1)
    wf = used.to(X.dtype)
    n = wf.sum(-1)
    H = torch.einsum("pcri,pcrj->pij", J * wf[..., None, None], J)
    lam, vec = torch.linalg.eigh(H)
    lam_min = lam[..., 0]
    ok = ok & front & (lam_min > 0)
    rejected = enough & ~ok
    # (J^T J)^-1 from the eigen-decomposition: finite (and unused) where the point is rejected
    inv_lam = torch.where(ok[:, None], 1 / lam.clamp_min(torch.finfo(X.dtype).tiny), torch.zeros_like(lam))
    unit_cov = (vec * inv_lam[:, None, :]) @ vec.transpose(-1, -2)  # (P, 3, 3)
    rms = (torch.where(used, err.square(), torch.zeros_like(err)).sum(-1) / n.clamp_min(1)).sqrt()
    leverage = torch.einsum("pcri,pij,pcrj->pcr", J, unit_cov, J)  # (P, C, 2)
    # a residual that the fit absorbs entirely (h = 1) says nothing about the noise
    shrink = (1 - leverage).clamp_min(0)
    informative = (used & ok[:, None])[..., None] & (shrink > torch.finfo(X.dtype).eps ** 0.5)
    comp = r.abs() / shrink.clamp_min(torch.finfo(X.dtype).tiny).sqrt()  # studentised residuals
    noise_samples = comp[informative]
    return X, used, dropped, ok, rejected, rms, lam_min, unit_cov, noise_samples.detach()
