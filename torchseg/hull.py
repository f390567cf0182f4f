"""Visual hull: carve a voxel grid with multi-view silhouettes, densely or coarse to fine.

The occupancy rule, shared exactly by every path: a camera *sees* a voxel when the voxel
centre is in front of it (depth > 0) and its projection (lens distortion included),
rounded to the nearest pixel centre, falls on that camera's image. A camera that sees a
voxel *votes outside* when that pixel is background. With ``outside_image="abstain"`` a
camera that does not see a voxel does not vote; with ``"empty"`` it carves the voxel. A
voxel is occupied when at least ``min_views`` cameras see it (all C of them under
``"empty"``) and at most ``max_disagreeing_views`` of those vote outside. A view marked
*absent* in a frame (its silhouette missing, or left out by ``screen_views``) does not
vote there at all, exactly as if that camera were not in the rig.

Silhouettes are read by an integer gather at the rounded pixel; no ``grid_sample``.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from kornia.geometry.calibration import distort_points

from .cameras import Cameras
from .errors import (
    ConfigError,
    SceneError,
    ShapeError,
    TorchsegWarning,
    check_choice,
    check_flag,
    check_number,
    check_shape,
)
from .grid import VoxelGrid, dilate
from .scene import Scene

#: Valid values of ``HullConfig.outside_image``.
OUTSIDE_IMAGE = ("abstain", "empty")
#: Valid values of ``HullConfig.missing_silhouettes``.
MISSING_SILHOUETTES = ("abstain", "error")

#: Floats held per voxel and camera while projecting: the (C, n) intermediates of
#: kornia's distortion polynomial (measured peak ~38) plus the gather index.
_PROJECTION_FLOATS = 40
#: Cell corners closer to a camera's focal plane than this fraction of the scene's
#: coordinate scale are treated as of unknown side, so float rounding of the depth of a
#: voxel centre can never contradict a cell's verdict.
_DEPTH_TOLERANCE = 1e-5
#: working_bounds searches again inside the box it found, at most this many times,
#: until a round keeps more than this fraction of the volume.
_BOUNDS_ROUNDS = 4
_BOUNDS_SETTLED = 0.8
#: Bytes per voxel and frame the working grid holds at most (``framestore.FrameStore``): the hull bit-packed,
#: its inside fraction as one byte (a count of supersample^3 <= 255 sub-voxels), else float32.
_HULL_BYTES, _FRACTION_BYTES, _FRACTION_FLOAT_BYTES = 1 / 8, 1, 4
#: Lens curvature margin = this times the summed second differences of the projected
#: cell corners: the interpolation bound L^2 |g''| / 8 with a safety factor of 2.
_CURVATURE_SAFETY = 0.25
#: ``carve``'s top level has at most this many cells along the grid's longest axis; each finer level halves the
#: cell edge, down to ``coarse_factor``.
_TOP_CELLS = 16
#: The 8 corners of a box: whether each takes the last (True) or the first voxel along x, y, z.
_CORNERS = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=torch.bool)


@dataclass(frozen=True)
class HullConfig:
    """Visual hull carving."""

    voxel_size: float = 0.01
    """Voxel edge in metres for grids built from the scene's bounds (``scene_grid``)."""
    max_disagreeing_views: int = 0
    """k-of-C tolerance: a voxel stays occupied while at most this many of the cameras that see it say outside."""
    outside_image: str = "abstain"
    """A camera that does not see a voxel (off its image, or behind it): "abstain" does not vote, "empty" carves."""
    min_views: int = 2
    """Fewest cameras that must see a voxel for it to be occupied."""
    coarse_factor: int = 4
    """Coarse-to-fine cell edge in fine voxels (cells of factor^3 voxels); 1 carves densely."""
    coarse_margin_px: float = 0.5
    """Pixels added around a cell's projected footprint against float rounding (lens curvature is added per cell)."""
    chunk_bytes: int = 256 * 2**20
    """Memory budget of the largest intermediate, in bytes."""
    max_grid_bytes: int = 4 * 2**30
    """Memory budget of every frame's stored hull and inside fractions (bit-packed and cropped), in bytes: a voxel
    size whose hulls could need more is refused before anything is carved, with the voxel size that fits; fractions
    that would pass it are dropped with a warning (the motion searches then score against the binary hulls)."""
    supersample: int = 4
    """``occupancy_fractions``: sub-samples per voxel edge (s^3 per voxel); a voxel's fraction is their share inside."""
    fractions: bool = True
    """The pipeline also carves every voxel's inside fraction, and the motion searches score against it."""
    missing_silhouettes: str = "abstain"
    """A missing silhouette file: "abstain" (that view does not vote in that frame, with a warning) or "error"."""
    disagreement: float = 0.4
    """A view whose mask rejects this share of the hull the other views agree on is left out of that frame, with a
    warning (a mask the segmenter lost the object in); 1 turns the check off."""
    disagreement_ratio: float = 8.0
    """... and so is one whose mask misses by more than ``disagreement_margin_px`` at least this many times the share
    of its own median frame, and at least ``disagreement_floor`` (a cut mask that misses part of the object); 0: off"""
    disagreement_floor: float = 0.1
    """the least share of that hull a view's mask must miss by more than ``disagreement_margin_px`` to be left out
    by ``disagreement_ratio``"""
    disagreement_margin_px: int = 6
    """``disagreement_ratio`` counts the hull voxels a view's mask misses by more than this many pixels: a boundary
    a few pixels off misses none of them"""
    max_absent_views: int = 1
    """Most views a frame may carve without (missing or left out); more raise an error naming cameras and frames."""

    def __post_init__(self):
        check_number("hull.voxel_size", self.voxel_size, above=0)
        check_flag("hull.fractions", self.fractions)
        for name, low in (("max_disagreeing_views", 0), ("min_views", 1), ("coarse_factor", 1), ("supersample", 1),
                          ("chunk_bytes", 2**16), ("max_grid_bytes", 2**10)):
            check_number(f"hull.{name}", getattr(self, name), integer=True, minimum=low)
        check_choice("hull.outside_image", self.outside_image, OUTSIDE_IMAGE)
        check_number("hull.coarse_margin_px", self.coarse_margin_px, minimum=0)
        check_choice("hull.missing_silhouettes", self.missing_silhouettes, MISSING_SILHOUETTES)
        check_number("hull.disagreement", self.disagreement, above=0, maximum=1)
        check_number("hull.disagreement_ratio", self.disagreement_ratio, minimum=0)
        check_number("hull.disagreement_floor", self.disagreement_floor, minimum=0, maximum=1)
        check_number("hull.disagreement_margin_px", self.disagreement_margin_px, integer=True, minimum=0)
        check_number("hull.max_absent_views", self.max_absent_views, integer=True, minimum=0)


@dataclass(frozen=True)
class Views:
    """Every frame's silhouettes with their cameras, to carve a hull finer than the grid where a search needs it.

    cameras: C cameras; silhouettes (F, C, H, W) bool; config: the carving rule (``HullConfig``);
    absent (F, C) bool or None: the views that abstain in each frame (``Scene.absent``).
    """

    cameras: Cameras
    silhouettes: torch.Tensor
    config: HullConfig = HullConfig()
    absent: torch.Tensor | None = None

    def __post_init__(self):
        if not isinstance(self.silhouettes, torch.Tensor) or self.silhouettes.dim() != 4:
            got = tuple(self.silhouettes.shape) if isinstance(self.silhouettes, torch.Tensor) else type(
                self.silhouettes).__name__
            raise ShapeError(f"silhouettes: expected shape (F, C, H, W), got {got}")
        _check_silhouettes(self.cameras, self.silhouettes)
        if not isinstance(self.config, HullConfig):
            raise ConfigError(f"config: expected a HullConfig, got {type(self.config).__name__}")
        if self.absent is not None:
            _active(self.absent, self.silhouettes)

    @property
    def frames(self) -> int:
        return int(self.silhouettes.shape[0])

    def carve_box(self, frame: int, grid: VoxelGrid, lo, hi, factor: int) -> tuple[VoxelGrid, torch.Tensor]:
        """The hull of ``frame`` on ``grid.subdivide(factor)`` over the grid voxels [lo, hi) (3 ints each, clamped
        to the grid): the box's fine grid and its occupancy (X', Y', Z') bool, equal to ``carve`` on the whole
        subdivided grid cropped to the box."""
        if not 0 <= frame < self.frames:
            raise ShapeError(f"frame: expected 0 <= frame < {self.frames}, got {frame}")
        if not isinstance(factor, int) or isinstance(factor, bool) or factor < 1:
            raise ConfigError(f"factor: expected an integer >= 1, got {factor!r}")
        lo = [min(max(int(a), 0), n - 1) for a, n in zip(lo, grid.shape)]
        hi = [min(max(int(b), a + 1), n) for a, b, n in zip(lo, hi, grid.shape)]
        fine = grid.subdivide(factor)
        box = VoxelGrid(tuple(o + fine.voxel_size * a * factor for o, a in zip(fine.origin, lo)), fine.voxel_size,
                        tuple((b - a) * factor for a, b in zip(lo, hi)))
        absent = None if self.absent is None else self.absent[frame]
        return box, carve(self.cameras, self.silhouettes[frame], box, self.config, absent)


# public API ----------------------------------------------------------------------------


def carve_dense(cameras: Cameras, silhouettes: torch.Tensor, grid: VoxelGrid,
                config: HullConfig = HullConfig(), absent: torch.Tensor | None = None) -> torch.Tensor:
    """Visual hull by testing every voxel centre: silhouettes (C, H, W) or (F, C, H, W) bool.

    Returns occupancy (X, Y, Z) or (F, X, Y, Z) bool on the silhouettes' device; (H, W) is
    ``cameras.image_size``. Voxels are chunked to ``config.chunk_bytes``; each chunk is
    projected once and gathered for all F frames. absent (C,) or (F, C) bool, optional: views
    that abstain in a frame (their silhouette is missing or left out), as if they saw nothing.
    """
    rig, sil, single = _prepare(cameras, silhouettes, grid, config)
    active = _active(absent, sil)
    F = sil.shape[0]
    out = torch.zeros(F, grid.numel, dtype=torch.bool, device=sil.device)
    if F:
        flat_sil = sil.reshape(F, -1)  # (F, C*H*W)
        step = _voxels_per_chunk(config, len(cameras), F, rig.dtype)
        for start in range(0, grid.numel, step):
            stop = min(start + step, grid.numel)
            index = torch.arange(start, stop, device=sil.device)
            out[:, start:stop] = _voxel_occupancy(rig, flat_sil, grid, _unravel(index, grid.shape), active)
    out = out.reshape(F, *grid.shape)
    return out[0] if single else out


def carve(cameras: Cameras, silhouettes: torch.Tensor, grid: VoxelGrid,
          config: HullConfig = HullConfig(), absent: torch.Tensor | None = None) -> torch.Tensor:
    """Visual hull coarse to fine, equal voxel for voxel to ``carve_dense``.

    Silhouettes (C, H, W) or (F, C, H, W) bool -> occupancy (X, Y, Z) or (F, X, Y, Z) bool.
    Cells of ``coarse_factor``^3 voxels (partial at the far faces) are tested per camera
    with a pixel box that holds every pixel a voxel centre of the cell can round to (its
    projected corners, widened by the rounding range, ``coarse_margin_px`` and a lens
    curvature term). Summed-area tables count the object pixels in each box, which bounds
    every voxel's number of seeing and of outside-voting cameras; cells whose bounds
    settle the rule are filled or emptied whole, the rest are carved voxel by voxel, so
    the cost grows with the hull's surface rather than its volume. absent as in ``carve_dense``.
    """
    occupancy, _ = _carve_coarse_to_fine(cameras, silhouettes, grid, config, absent)
    return occupancy


def occupancy_fractions(cameras: Cameras, silhouettes: torch.Tensor, grid: VoxelGrid,
                        config: HullConfig = HullConfig(), supersample: int | None = None,
                        hulls: torch.Tensor | None = None, absent: torch.Tensor | None = None) -> torch.Tensor:
    """Anti-aliased visual hull: the fraction of each voxel inside it, in [0, 1].

    Silhouettes (C, H, W) or (F, C, H, W) bool -> fractions (X, Y, Z) or (F, X, Y, Z)
    float32 on the silhouettes' device. Each voxel is split into s^3 sub-voxels, s =
    ``supersample`` (default ``config.supersample``), judged by the occupancy rule at their
    centres (the voxels of ``grid.subdivide(s)``): the fraction is the share occupied, equal
    to ``carve_dense`` on the subdivided grid average-pooled by s. Voxels are the cells of
    ``carve``'s cell test, so only those it cannot settle (the surface band) are carved sub-voxel
    by sub-voxel, and the subdivided grid is never held in memory. ``supersample=1`` gives
    ``carve`` as 0.0 / 1.0.

    hulls (X, Y, Z) or (F, X, Y, Z) bool, optional: the binary hulls of the same silhouettes
    (``carve``). Then only the voxels within one voxel of their surface are subdivided, the
    others keep their binary value, which skips the per-voxel cell test (most of the cost
    on a large grid) at the price of missing a part thinner than two voxels. absent as in ``carve_dense``.
    """
    s = config.supersample if supersample is None else supersample
    if not isinstance(s, int) or isinstance(s, bool) or s < 1:
        raise ConfigError(f"supersample: expected an integer >= 1, got {s!r}")
    if not isinstance(grid, VoxelGrid):
        raise ShapeError(f"grid: expected a torchseg.VoxelGrid, got {type(grid).__name__}")
    fine = grid.subdivide(s)
    rig, sil, single = _prepare(cameras, silhouettes, fine, config)
    active = _active(absent, sil)
    dev = sil.device
    F = sil.shape[0]
    out = torch.zeros(F, grid.numel, dtype=torch.float32, device=dev)
    offsets = _unravel(torch.arange(s**3, device=dev), (s, s, s))  # (s^3, 3) sub-voxels of a voxel
    if hulls is not None:
        check_shape("hulls", hulls, tuple(sil.shape[:1] if not single else ()) + tuple(grid.shape))
        hulls = hulls.reshape(F, *grid.shape).to(dev)
    # near given hulls, one frame at a time: each frame's own surface band is subdivided
    batches = [slice(f, f + 1) for f in range(F)] if hulls is not None else _frame_batches(sil, config)
    for frames in batches:
        Fb = frames.stop - frames.start
        if hulls is not None:
            h = hulls[frames].float()
            inner = ~dilate(h <= 0, 1)  # every voxel within one voxel occupied
            outer = dilate(h > 0, 1)
            out[frames] = h.reshape(Fb, -1)
            undecided = (outer & ~inner).any(0).reshape(-1)
        else:
            sat = _summed_area(sil[frames])
            undecided = torch.zeros(grid.numel, dtype=torch.bool, device=dev)
            for cells_x in _slabs(rig, fine, s, frames, config):
                index, occupied, empty, _, _ = _classify_cells(rig, sat, fine, s, cells_x, config, active[frames])
                out[frames, index] = occupied.to(torch.float32)
                undecided[index] = ~(occupied | empty).all(0)
        flat_sil = sil[frames].reshape(Fb, -1)
        todo = undecided.nonzero()[:, 0]  # (M,) flat voxel indices
        todo_ijk = _unravel(todo, grid.shape)
        if hulls is not None:  # one frame: each band voxel is a cell of s^3 sub-voxels, settled camera by camera
            out[frames, todo] = _band_fractions(rig, sil[frames], fine, todo_ijk * s, s, config, active[frames])
            continue
        step = max(1, _voxels_per_chunk(config, rig.C, Fb, rig.dtype) // s**3)
        for start in range(0, len(todo), step):
            ijk = (todo_ijk[start:start + step, None, :] * s + offsets).reshape(-1, 3)  # (m s^3, 3) sub-voxels
            inside = _voxel_occupancy(rig, flat_sil, fine, ijk, active[frames]).view(Fb, -1, s**3)
            out[frames, todo[start:start + step]] = inside.sum(-1, dtype=torch.int32).to(torch.float32) / s**3
    out = out.reshape(F, *grid.shape)
    return out[0] if single else out


def _band_fractions(rig: _Rig, sil: torch.Tensor, fine: VoxelGrid, start: torch.Tensor, s: int, config: HullConfig,
                    active: torch.Tensor) -> torch.Tensor:
    """The share (m,) float32 of occupied sub-voxels in the cells of edge s from fine voxels start (m, 3), in the
    one frame of silhouettes (1, C, H, W): ``_carve_cells`` after the box test, whose lens margin comes from the
    lattice of the fine grid's top cells as in ``carve``."""
    top = s
    while -(-max(fine.shape) // top) > _TOP_CELLS:
        top *= 2
    sat = _summed_area(sil)
    curvature = torch.cat([_classify_cells(rig, sat, fine, top, cells_x, config, active)[4]
                           for cells_x in _slabs(rig, fine, top, slice(0, 1), config)], 1)  # (C, top cells)
    tshape = tuple(-(-n // top) for n in fine.shape)
    t = start // top
    root = (t[:, 0] * tshape[1] + t[:, 1]) * tshape[2] + t[:, 2]
    margin = config.coarse_margin_px + curvature[:, root] * (s / top) ** 2  # (C, m)
    frame = torch.zeros(len(start), dtype=torch.long, device=start.device)
    need = rig.needed(active)[:, 0]
    occupied, empty, votes = _classify_boxes(rig, sat, fine, start, s, frame, margin, active, need)
    share = occupied.to(torch.float32)
    todo = ~(occupied | empty)
    inside = _carve_cells(rig, sil, fine, start[todo], s, frame[todo], tuple(v[:, todo] for v in votes), need, config)
    share[todo] = inside.sum(1, dtype=torch.int32).to(torch.float32) / s**3
    return share


def visual_hull_fractions(scene: Scene, grid: VoxelGrid, config: HullConfig = HullConfig(),
                          hulls: torch.Tensor | None = None) -> torch.Tensor:
    """``occupancy_fractions`` of every frame of ``scene`` on ``grid``: (F, X, Y, Z) float32 in [0, 1]
    (hulls (F, X, Y, Z) bool, optional: the binary hulls, to subdivide only near their surface);
    the views ``scene.absent`` marks abstain."""
    if not isinstance(scene, Scene):
        raise ShapeError(f"scene: expected a torchseg.Scene, got {type(scene).__name__}")
    return occupancy_fractions(scene.cameras, scene.silhouettes, grid, config, hulls=hulls, absent=scene.absent)


def visual_hulls(scene: Scene, grid: VoxelGrid, config: HullConfig = HullConfig()) -> torch.Tensor:
    """Visual hull of every frame of ``scene`` on ``grid``: (F, X, Y, Z) bool on the scene's device.

    The views ``scene.absent`` marks abstain (``screen_views`` sets them). A frame whose hull is
    empty raises ``SceneError`` naming the silhouettes: nothing downstream can work without it.
    """
    if not isinstance(scene, Scene):
        raise ShapeError(f"scene: expected a torchseg.Scene, got {type(scene).__name__}")
    hulls = carve(scene.cameras, scene.silhouettes, grid, config, scene.absent)
    empty = (~hulls.flatten(1).any(1)).nonzero()[:, 0].tolist()
    if empty:
        blank = [scene.cameras.names[c] for c in range(len(scene.cameras))
                 if not bool(scene.silhouettes[empty[0], c].any())]
        why = (f"{'all' if len(blank) == len(scene.cameras) else len(blank)} of the {len(scene.cameras)} silhouettes "
               f"of frame {empty[0]} hold no object pixel ({', '.join(blank[:8])})" if blank else
               f"the silhouettes of frame {empty[0]} share no point inside the working volume {grid.shape} "
               f"at {grid.voxel_size:g} m (a wrong calibration or bounds?)")
        raise SceneError(_folder(scene, "silhouettes"), "silhouettes",
                         f"the visual hull is empty in {len(empty)} of {scene.frames} frames ({_frames(empty)}): "
                         + why)
    return hulls


def screen_views(scene: Scene, grid: VoxelGrid, config: HullConfig = HullConfig()) -> Scene:
    """The scene with every view that disagrees with the others in a frame marked absent there, with a warning.

    A view disagrees when its mask rejects at least ``config.disagreement`` of the voxels the other
    views agree on (the hull carved with one more disagreeing view allowed, ``k + 1`` of C) that it
    sees, or when the share of them its mask misses by more than ``config.disagreement_margin_px``
    pixels is at least ``config.disagreement_floor`` and ``config.disagreement_ratio`` times that
    share in the view's own median frame: a mask the segmenter lost the object in, or cut, while
    the other views see the whole object. A boundary a few pixels off misses the hull by less
    than the margin, in every view; a view that alone carves much of the object misses it by more,
    but in every frame. At most ``config.max_absent_views``
    views are left out of a frame, counting those absent already (missing silhouette files),
    the worst first; more missing files than that in one frame raise ``SceneError`` naming
    the cameras and frames, and so does any missing file under ``missing_silhouettes =
    "error"`` (FORMAT.md's strict reading).
    """
    if not isinstance(scene, Scene):
        raise ShapeError(f"scene: expected a torchseg.Scene, got {type(scene).__name__}")
    F, C = scene.frames, len(scene.cameras)
    absent = (torch.zeros(F, C, dtype=torch.bool, device=scene.device) if scene.absent is None
              else scene.absent.clone())
    if bool(absent.any()) and config.missing_silhouettes == "error":
        f, c = absent.nonzero()[0].tolist()
        raise SceneError(_folder(scene, "silhouettes") / scene.cameras.names[c] / f"{f:06d}.png", "silhouettes",
                         f"missing image ({int(absent.sum())} in all; hull.missing_silhouettes = \"abstain\" "
                         "lets a missing view abstain)")
    over = (absent.sum(1) > config.max_absent_views).nonzero()[:, 0].tolist()
    if over:
        cams = sorted({scene.cameras.names[c] for f in over for c in absent[f].nonzero()[:, 0].tolist()})
        raise SceneError(_folder(scene, "silhouettes"), "silhouettes",
                         f"{int(absent[over[0]].sum())} silhouettes missing in frame {over[0]} ({len(over)} such "
                         f"frames: {_frames(over)}; cameras {', '.join(cams)}), over hull.max_absent_views = "
                         f"{config.max_absent_views}")
    for f, c in absent.nonzero().tolist():
        warnings.warn(f"hull: silhouette of camera {scene.cameras.names[c]!r} missing in frame {f}: that view "
                      "abstains", TorchsegWarning, stacklevel=2)
    room = config.max_absent_views - absent.sum(1)  # (F,) views each frame may still leave out
    if config.disagreement < 1 and C > 2 and bool((room > 0).any()):
        loose = replace(config, max_disagreeing_views=config.max_disagreeing_views + 1)
        step = max(1, config.chunk_bytes // grid.numel)  # frames whose hulls are held at once
        share, deep = (torch.cat(t) for t in zip(*(
            _rejected_share(scene, grid, carve(scene.cameras, scene.silhouettes[s:s + step], grid, loose,
                                               absent[s:s + step]), absent[s:s + step], loose, s)
            for s in range(0, F, step))))  # (F, C) each, 0 where absent
        usual = torch.where(absent, torch.nan, deep).nanmedian(0).values.nan_to_num(0)  # (C,) each view's
        # masks 2 px off reject up to a third of the hull (a thin part eroded), but where a view misses 8x its
        # median frame's share by more than 6 px, that share is at most 6.6 % (40 procedural seeds at 1 cm); a
        # camera that alone carves much of the object (seed 36: 7.5-13.9 % by more than 6 px) does so in every frame;
        # one alone carving a region in a few frames misses up to 5.3 %; a lost or cut mask 15-100 %
        ratio = config.disagreement_ratio
        outlier = (ratio > 0) & (deep >= config.disagreement_floor) & (deep >= ratio * usual)
        candidate = (share >= config.disagreement) | outlier
        rank = deep.masked_fill(~candidate, -1.0).argsort(1, descending=True).argsort(1)  # (F, C) 0: the worst
        dropped = candidate & (rank < room[:, None])
        for f, c in dropped.nonzero().tolist():
            warnings.warn(f"hull: camera {scene.cameras.names[c]!r} left out of frame {f}: its silhouette rejects "
                          f"{100 * float(share[f, c]):.0f}% of the hull the other views agree on, "
                          f"{100 * float(deep[f, c]):.0f}% by more than {config.disagreement_margin_px} px (in its "
                          f"median frame {100 * float(usual[c]):.1f}%)", TorchsegWarning, stacklevel=2)
        absent |= dropped
    return replace(scene, absent=absent if bool(absent.any()) else None)


def _rejected_share(scene: Scene, grid: VoxelGrid, agreed: torch.Tensor, absent: torch.Tensor,
                    config: HullConfig, first: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """(F', C) twice: per frame and view, the share of the ``agreed`` hull voxels (F', X, Y, Z) of the scene's
    frames first, first + 1, ... that it sees and its mask rejects, and the share its mask misses by more than
    ``config.disagreement_margin_px`` pixels (outside the mask dilated by that many, a square); absent (F', C)."""
    rig = _Rig(scene.cameras.to(scene.device), grid, config)
    F, C = absent.shape
    share = torch.zeros(2, F, C, dtype=torch.float64, device=scene.device)
    m = config.disagreement_margin_px
    step = _voxels_per_chunk(config, C, 1, rig.dtype)
    last = torch.stack([rig.last_u, rig.last_v], 1).long()  # (C, 2, 1) each camera's last pixel column and row
    for f in range(F):
        flat = scene.silhouettes[first + f].reshape(C, -1)
        sat = _summed_area(scene.silhouettes[first + f][None])  # (1, ...): object pixels in a box around each
        ijk_all = agreed[f].nonzero()
        rejected = torch.zeros(2, C, dtype=torch.long, device=scene.device)
        seeing = torch.zeros(C, dtype=torch.long, device=scene.device)
        for start in range(0, len(ijk_all), step):
            ijk = ijk_all[start:start + step]
            centres = grid.origin_tensor(ijk.device, rig.dtype) + grid.voxel_size * ijk.to(rig.dtype)
            u, v, z = rig.project(centres)
            u, v = torch.round(u), torch.round(v)
            seen = (z > 0) & (u >= 0) & (u <= rig.last_u) & (v >= 0) & (v <= rig.last_v)  # (C, n)
            zero = torch.zeros_like(u)
            uv = torch.stack([torch.where(seen, u, zero), torch.where(seen, v, zero)], 1).long()  # (C, 2, n)
            inside = torch.gather(flat, 1, uv[:, 1] * rig.W + uv[:, 0]) & seen
            count, _ = _box_counts(sat, rig, (uv - m).clamp_min(0), torch.minimum(uv + m, last))  # (1, C, n)
            near = count[0] > 0  # an object pixel within m of the voxel's
            rejected += torch.stack([seen & ~inside, seen & ~near]).sum(2)
            seeing += seen.sum(1)
        share[:, f] = rejected / seeing.clamp_min(1)
    share = share.masked_fill(absent, 0.0)
    return share[0], share[1]


def _folder(scene: Scene, name: str) -> Path:
    return Path(scene.path or scene.name) / name


def _frames(frames: list[int]) -> str:
    return ", ".join(map(str, frames[:10])) + (", ..." if len(frames) > 10 else "")


def scene_grid(scene: Scene, config: HullConfig = HullConfig()) -> VoxelGrid:
    """The working grid at ``config.voxel_size``: over ``scene.bounds``, else over ``working_bounds``."""
    if not isinstance(scene, Scene):
        raise ShapeError(f"scene: expected a torchseg.Scene, got {type(scene).__name__}")
    bounds = scene.bounds
    if bounds is None:
        bounds = working_bounds(scene.cameras, scene.silhouettes, scene.points3d, config=config, absent=scene.absent)
    grid = VoxelGrid.from_bounds(bounds[0], bounds[1], config.voxel_size)
    _check_grid_budget(grid, bounds, scene.frames, config)
    return grid


def _check_grid_budget(grid: VoxelGrid, bounds, frames: int, config: HullConfig) -> None:
    """Refuse, before anything is allocated, a grid whose hulls (and fractions) exceed ``max_grid_bytes``."""
    fraction = _FRACTION_BYTES if config.supersample**3 <= 255 else _FRACTION_FLOAT_BYTES
    per_voxel = frames * (_HULL_BYTES + (fraction if config.fractions else 0))
    if grid.numel * per_voxel <= config.max_grid_bytes:
        return
    fits = config.voxel_size * (grid.numel * per_voxel / config.max_grid_bytes) ** (1 / 3)
    while VoxelGrid.from_bounds(bounds[0], bounds[1], fits).numel * per_voxel > config.max_grid_bytes:
        fits *= 1.01
    step = 10.0 ** (math.floor(math.log10(fits)) - 1)  # two significant digits, rounded up
    fits = round(math.ceil(fits / step) * step, 12)
    raise ConfigError(
        f"hull.voxel_size: a grid of {' x '.join(map(str, grid.shape))} voxels over {frames} frames needs "
        f"{grid.numel * per_voxel / 2**30:.1f} GiB for its hulls, over hull.max_grid_bytes = "
        f"{config.max_grid_bytes / 2**30:.1f} GiB; a voxel_size of {fits:g} m or more fits, got {config.voxel_size:g}")


def working_bounds(cameras: Cameras, silhouettes: torch.Tensor, points: torch.Tensor | None = None,
                   margin: float = 0.05, cells: int = 32, min_view_fraction: float = 0.5,
                   config: HullConfig = HullConfig(), absent: torch.Tensor | None = None,
                   ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """World box ((x0, y0, z0), (x1, y1, z1)) that holds the object, for scenes without bounds.

    Silhouettes (C, H, W) or (F, C, H, W) bool; points (N, 3) or (F, N, 3), NaN where missing;
    absent (C,) or (F, C) bool, optional: views that abstain (``carve_dense``).

    The point the cameras look at is where their optical axes pass closest to each other
    (least squares). A search box spans the camera centres and that point widened on
    every axis by the median camera distance to it. The box is cut into ``cells`` voxels
    along its longest side, and a cell is dropped where the coarse cell test of ``carve``
    proves that no point in it can be in the hull in any frame, or where it is not wholly
    in front of every camera; so the box of the cells left holds the hull at any voxel
    size, thin parts included, as long as the object is in front of all cameras. The
    search is repeated inside that box, with smaller cells, until it stops shrinking. The
    uses the hull's rule with ``min_views`` raised to ``min_view_fraction`` of the
    cameras: the object is in view of most cameras, while near the rig, where only a few
    views overlap, "abstain" keeps their cones running off away from the object. Finite
    3-D points are added and the box is grown by ``margin`` metres on every side.
    """
    if not isinstance(cells, int) or isinstance(cells, bool) or cells < 1:
        raise ConfigError(f"cells: expected an integer >= 1, got {cells!r}")
    if not (isinstance(margin, (int, float)) and margin >= 0 and math.isfinite(margin)):
        raise ConfigError(f"margin: expected a finite number >= 0, got {margin!r}")
    if not (isinstance(min_view_fraction, (int, float)) and 0 <= min_view_fraction <= 1):
        raise ConfigError(f"min_view_fraction: expected a number in [0, 1], got {min_view_fraction!r}")
    sil = _check_silhouettes(cameras, silhouettes)
    active = _active(absent, sil)
    if points is not None:
        check_shape("points", points, ("*", "N", 3))
    cams = cameras.to(sil.device)
    centres = cams.centres().double()  # (C, 3)
    axes = cams.R[:, 2, :].double()  # (C, 3) optical axes in world coordinates
    normal = torch.eye(3, dtype=torch.float64, device=sil.device) - axes[:, :, None] * axes[:, None, :]  # (C, 3, 3)
    A = normal.sum(0)
    if float(torch.linalg.eigvalsh(A)[0]) < 1e-3 * len(cams):
        raise SceneError("scene.json", "bounds", "the cameras' optical axes are (nearly) parallel, so the region "
                         "they look at is undefined; give the working volume as bounds")
    target = torch.linalg.solve(A, (normal @ centres[:, :, None]).sum(0))[:, 0]  # (3,)
    reach = (centres - target).norm(dim=-1).median()
    lo = torch.minimum(centres.min(0).values, target - reach)
    hi = torch.maximum(centres.max(0).values, target + reach)

    views = max(config.min_views, math.ceil(min_view_fraction * len(cams)))
    search_config = replace(config, min_views=views)
    box = (lo, hi)
    for _ in range(_BOUNDS_ROUNDS):
        found = _kept_box(cams, sil, box[0], box[1], cells, search_config, active)
        if found is None:  # no cell can hold the hull (in a later round: the earlier cells held none either)
            box = None
            break
        kept = float((found[1] - found[0]).prod() / (box[1] - box[0]).prod())
        box = (torch.maximum(found[0], box[0]), torch.minimum(found[1], box[1]))
        if kept > _BOUNDS_SETTLED:
            break
    if box is not None and (bool((box[0] <= lo).any()) or bool((box[1] >= hi).any())):
        warnings.warn("working_bounds: the hull reaches the edge of the search box around the cameras; "
                      "the object may extend beyond it", TorchsegWarning, stacklevel=2)
    box_lo, box_hi = ([], []) if box is None else ([box[0]], [box[1]])
    if points is not None:
        p = points.reshape(-1, 3).to(sil.device, torch.float64)
        p = p[torch.isfinite(p).all(-1)]
        if len(p):
            box_lo.append(p.min(0).values)
            box_hi.append(p.max(0).values)
    if not box_lo:
        warnings.warn("working_bounds: no camera sees the object and no 3-D point is given; "
                      "returning the search box around the cameras", TorchsegWarning, stacklevel=2)
        box_lo, box_hi = [lo], [hi]
    out_lo = torch.stack(box_lo).min(0).values - margin
    out_hi = torch.stack(box_hi).max(0).values + margin
    return tuple(float(v) for v in out_lo), tuple(float(v) for v in out_hi)


def _kept_box(cams, sil, lo, hi, cells, config, active):
    """The box (lo, hi) of the search cells over [lo, hi] (3,) each that may hold the hull; None if none may."""
    size = float((hi - lo).max()) / cells
    shape = tuple(max(1, math.ceil(float(e) / size - 1e-9)) for e in hi - lo)
    search = VoxelGrid(tuple(float(v) + size / 2 for v in lo), size, shape)
    rig = _Rig(cams, search, config)
    kept = torch.zeros(search.numel, dtype=torch.bool, device=sil.device)
    for frames in _frame_batches(sil, config):
        sat = _summed_area(sil[frames])
        for cells_x in _slabs(rig, search, 1, frames, config):
            index, _, empty, ahead, _ = _classify_cells(rig, sat, search, 1, cells_x, config, active[frames])
            kept[index] |= ~empty.all(0) & ahead
    if not bool(kept.any()):
        return None
    ijk = _unravel(kept.nonzero()[:, 0], search.shape).double()  # (V, 3)
    return search.index_to_world(ijk.min(0).values - 0.5), search.index_to_world(ijk.max(0).values + 0.5)


# the exact voxel test --------------------------------------------------------------------


class _Rig:
    """Cameras on the silhouettes' device, in the working dtype, with what projection needs."""

    def __init__(self, cameras: Cameras, grid: VoxelGrid, config: HullConfig):
        self.cameras = cameras
        self.dtype = cameras.dtype if cameras.dtype == torch.float64 else torch.float32
        dev = cameras.device
        self.R = cameras.R.to(self.dtype)
        self.t = cameras.t.to(self.dtype)
        self.K = cameras.K.to(self.dtype)
        self.dist = cameras.dist.to(self.dtype) if cameras.has_distortion else None
        self.H, self.W = cameras.image_size
        wh = torch.tensor(cameras.resolution, device=dev, dtype=self.dtype)  # (C, 2)
        self.last_u = (wh[:, 0] - 1)[:, None]  # (C, 1) last pixel column of each camera
        self.last_v = (wh[:, 1] - 1)[:, None]
        self.C = len(cameras)
        self.empty_mode = config.outside_image == "empty"
        self.min_views = config.min_views
        self.tolerance = max(config.max_disagreeing_views, 0)
        scale = max(max(abs(o) for o in grid.origin), max(abs(u) for u in grid.upper))
        self.depth_tol = _DEPTH_TOLERANCE * (1.0 + scale + float(self.t.abs().max()))

    def needed(self, active: torch.Tensor) -> torch.Tensor:
        """Fewest seeing cameras (Fb, 1) an occupied voxel needs, for the voting views active (Fb, C) bool:
        under "empty" every voting view must see it."""
        count = active.sum(1, keepdim=True)
        return count.clamp_min(self.min_views) if self.empty_mode else torch.full_like(count, self.min_views)

    def project(self, X: torch.Tensor, camera: int | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """World points X (n, 3) -> pixel columns u (C, n), rows v (C, n), depths (C, n); (1, n) each in
        ``camera`` alone.

        The arithmetic of ``Cameras.project``, with the rigid transform written out term by
        term instead of a matmul: BLAS rounds a row differently depending on the chunk it
        sits in, and ``carve`` must reproduce ``carve_dense`` bit for bit (one camera's rows
        are those of all cameras: every operation is elementwise).
        """
        one = slice(None) if camera is None else slice(camera, camera + 1)
        R, t, K = self.R[one], self.t[one], self.K[one]
        x, y, z = (X[:, 0] * R[:, i, 0, None] + X[:, 1] * R[:, i, 1, None] + X[:, 2] * R[:, i, 2, None]
                   + t[:, i, None] for i in range(3))  # (C, n) each
        zs = torch.where(z.abs() < 1e-12, torch.full_like(z, 1e-12), z)
        xn, yn = x / zs, y / zs
        u = xn * K[:, 0, 0, None] + K[:, 0, 2, None] + yn * K[:, 0, 1, None]  # skew acts on u only
        v = yn * K[:, 1, 1, None] + K[:, 1, 2, None]
        if self.dist is not None:
            uv = distort_points(torch.stack([u, v], -1), K, self.dist[one])  # (C, n, 2)
            u, v = uv[..., 0], uv[..., 1]
        return u, v, z


def _voxel_occupancy(rig: _Rig, flat_sil: torch.Tensor, grid: VoxelGrid, ijk: torch.Tensor,
                     active: torch.Tensor) -> torch.Tensor:
    """The exact rule at voxel centres ijk (n, 3) long, for flat silhouettes (F, C*H*W) of which the views
    active (F, C) bool vote: (F, n) bool."""
    centres = grid.origin_tensor(ijk.device, rig.dtype) + grid.voxel_size * ijk.to(rig.dtype)  # (n, 3)
    u, v, z = rig.project(centres)
    u, v = torch.round(u), torch.round(v)
    seen = (z > 0) & (u >= 0) & (u <= rig.last_u) & (v >= 0) & (v <= rig.last_v)  # (C, n); NaN is unseen
    camera = torch.arange(rig.C, device=ijk.device)[:, None] * (rig.H * rig.W)
    zero = torch.zeros_like(u)
    pixel = camera + torch.where(seen, v, zero).long() * rig.W + torch.where(seen, u, zero).long()  # (C, n)
    seen = seen[None] & active[:, :, None]  # (F, C, n)
    inside = flat_sil[:, pixel] & seen  # (F, C, n)
    n_seen = seen.sum(1)  # (F, n)
    n_out = n_seen - inside.sum(1)  # (F, n)
    return (n_seen >= rig.needed(active)) & (n_out <= rig.tolerance)


# the coarse cell test --------------------------------------------------------------------


def _carve_coarse_to_fine(cameras, silhouettes, grid, config, absent=None):
    """``carve``, also returning how many voxels were tested one by one.

    The top level settles every cell of edge ``top`` (at most ``_TOP_CELLS`` along the longest axis) in every
    frame at once; each (frame, cell) pair it cannot settle is split into its 8 children of half the edge, and
    so on down to ``coarse_factor``, whose unsettled cells are carved voxel by voxel in the cameras that could
    not settle them alone. Pairs rather than cells are refined so that the work follows each frame's own
    surface, not the union of a moving object's surfaces.
    """
    if not isinstance(config, HullConfig):
        raise ConfigError(f"config: expected a HullConfig, got {type(config).__name__}")
    if config.coarse_factor == 1:
        return carve_dense(cameras, silhouettes, grid, config, absent), grid.numel
    rig, sil, single = _prepare(cameras, silhouettes, grid, config)
    active = _active(absent, sil)
    f = config.coarse_factor
    top = f
    while -(-max(grid.shape) // top) > _TOP_CELLS:
        top *= 2
    dev = sil.device
    F = sil.shape[0]
    out = torch.zeros(F * grid.numel, dtype=torch.bool, device=dev)
    size = torch.tensor(grid.shape, device=dev)
    children = _unravel(torch.arange(8, device=dev), (2, 2, 2))  # (8, 3) a cell's children
    tshape = tuple(-(-s // top) for s in grid.shape)
    refined = 0
    for frames in _frame_batches(sil, config):
        sat = _summed_area(sil[frames])
        act = active[frames]
        need = rig.needed(act)[:, 0]  # (Fb,)
        settled = [_classify_cells(rig, sat, grid, top, cells_x, config, act)
                   for cells_x in _slabs(rig, grid, top, frames, config)]
        index = torch.cat([s[0] for s in settled])  # (n,) flat top cells
        occupied = torch.cat([s[1] for s in settled], 1)  # (Fb, n)
        undecided = ~(occupied | torch.cat([s[2] for s in settled], 1))
        curvature = torch.cat([s[4] for s in settled], 1)  # (C, n) lens margin of each top cell's box
        frame, cell = occupied.nonzero().unbind(1)
        _fill(out, grid, frames.start + frame, _unravel(index[cell], tshape) * top, top, config, rig)
        frame, root = undecided.nonzero().unbind(1)  # (m,) each: root = column of the pair's top cell
        start = _unravel(index[root], tshape) * top  # (m, 3) first voxel of each pair's cell
        edge = top
        while len(frame):
            if edge > f:
                edge //= 2
                start = (start[:, None] + children * edge).reshape(-1, 3)  # (8m, 3)
                frame, root = frame.repeat_interleave(8), root.repeat_interleave(8)
                keep = (start < size).all(1)
                start, frame, root = start[keep], frame[keep], root[keep]
            # the lens curvature bound of a box shrinks with the square of its edge
            margin = config.coarse_margin_px + curvature[:, root] * (edge / top) ** 2  # (C, m)
            occupied, empty, votes = _classify_boxes(rig, sat, grid, start, edge, frame, margin, act, need)
            _fill(out, grid, frames.start + frame[occupied], start[occupied], edge, config, rig)
            undecided = ~(occupied | empty)
            start, frame, root = start[undecided], frame[undecided], root[undecided]
            if edge == f:
                votes = tuple(v[:, undecided] for v in votes)
                occupancy = _carve_cells(rig, sil[frames], grid, start, edge, frame, votes, need, config)
                refined += _fill(out, grid, frames.start + frame, start, edge, config, rig, occupancy)
                break
    out = out.view(F, *grid.shape)
    return (out[0] if single else out), refined


def _fill(out: torch.Tensor, grid: VoxelGrid, frame: torch.Tensor, start: torch.Tensor, edge: int,
          config: HullConfig, rig: _Rig, occupancy: torch.Tensor | None = None) -> int:
    """Write the voxels of the cells of edge ``edge`` starting at start (n, 3), in frames frame (n,), into the flat
    occupancy out (F*X*Y*Z,) bool: True, or their occupancy (n, edge^3) bool; cells partial at the far faces are
    clipped. Returns how many voxels were written."""
    if not len(frame):
        return 0
    size = torch.tensor(grid.shape, device=out.device)
    offsets = _unravel(torch.arange(edge**3, device=out.device), (edge,) * 3)  # (edge^3, 3)
    step = max(1, _voxels_per_chunk(config, rig.C, 1, rig.dtype) // edge**3)
    partial = bool((start + edge > size).any())
    count = 0
    for s in range(0, len(frame), step):
        ijk = start[s:s + step, None] + offsets  # (m, edge^3, 3)
        flat = _flat(grid, frame[s:s + step, None], ijk)
        value = True if occupancy is None else occupancy[s:s + step]
        if partial:
            inside = (ijk < size).all(-1)
            flat, value = flat[inside], (value if occupancy is None else value[inside])
        out[flat.reshape(-1)] = value if occupancy is None else value.reshape(-1)
        count += flat.numel()
    return count


def _flat(grid: VoxelGrid, frame: torch.Tensor, ijk: torch.Tensor) -> torch.Tensor:
    """Index into a flat (F*X*Y*Z,) occupancy of voxels ijk (..., 3) in frames frame (...)."""
    _, Y, Z = grid.shape
    return frame * grid.numel + (ijk[..., 0] * Y + ijk[..., 1]) * Z + ijk[..., 2]


def _carve_cells(rig: _Rig, sil: torch.Tensor, grid: VoxelGrid, start: torch.Tensor, edge: int,
                 frame: torch.Tensor, votes: tuple[torch.Tensor, torch.Tensor, torch.Tensor], need: torch.Tensor,
                 config: HullConfig) -> torch.Tensor:
    """Carve voxel by voxel the cells of edge ``edge`` from voxels start (m, 3), each in its own frame (m,) of
    silhouettes (Fb, C, H, W): occupancy (m, edge^3) bool of each cell's voxels in C order (those past the grid's
    far faces are carved too, and must be dropped).

    votes: per camera and cell (C, m) bool, whether it surely sees every voxel, surely sees every voxel as
    background, and whether it is unsettled. A settled camera's votes are the same for every voxel of the cell,
    so only the unsettled ones project the cell's voxels: the exact rule of ``_voxel_occupancy``, vote by vote.
    """
    seen_lo, out_lo, unsettled = votes
    dev = start.device
    V = edge**3
    offsets_flat = torch.arange(V, device=dev)
    offsets = _unravel(offsets_flat, (edge,) * 3)  # (V, 3) voxels of a cell
    flat_sil = sil.reshape(-1)  # (Fb*C*H*W,)
    origin = grid.origin_tensor(dev, rig.dtype)
    result = torch.empty(len(frame), V, dtype=torch.bool, device=dev)
    step = max(1, _voxels_per_chunk(config, 1, 1, rig.dtype) // V)
    for s in range(0, len(frame), step):
        cells = slice(s, s + step)
        centres = origin + grid.voxel_size * (start[cells, None] + offsets).to(rig.dtype)  # (m, V, 3) as
        fr = frame[cells]  # _voxel_occupancy computes them
        unset = unsettled[:, cells]  # (C, m)
        n_seen = (seen_lo[:, cells] & ~unset).sum(0, dtype=torch.int32).repeat_interleave(V)  # (m V,) settled votes
        n_out = (out_lo[:, cells] & ~unset).sum(0, dtype=torch.int32).repeat_interleave(V)
        for c in range(rig.C):
            todo = unset[c].nonzero()[:, 0]  # (k,) cells camera c must carve voxel by voxel
            if not len(todo):
                continue
            u, v, z = (w[0] for w in rig.project(centres[todo].view(-1, 3), c))  # (k V,) each
            u, v = torch.round(u), torch.round(v)
            seen = (z > 0) & (u >= 0) & (u <= rig.last_u[c]) & (v >= 0) & (v <= rig.last_v[c])  # NaN is unseen
            zero = torch.zeros_like(u)
            view = ((fr[todo] * rig.C + c) * (rig.H * rig.W)).repeat_interleave(V)
            pixel = view + torch.where(seen, v, zero).long() * rig.W + torch.where(seen, u, zero).long()
            slot = (todo[:, None] * V + offsets_flat).view(-1)  # (k V,) distinct
            n_seen.index_add_(0, slot, seen.to(torch.int32))
            n_out.index_add_(0, slot, (seen & ~flat_sil[pixel]).to(torch.int32))
        occupied = (n_seen >= need[fr].repeat_interleave(V)) & (n_out <= rig.tolerance)  # (m V,)
        result[cells] = occupied.view(-1, V)
    return result


def _classify_boxes(rig: _Rig, sat: torch.Tensor, grid: VoxelGrid, start: torch.Tensor, edge: int,
                    frame: torch.Tensor, margin: torch.Tensor, active: torch.Tensor, need: torch.Tensor,
                    ) -> tuple[torch.Tensor, torch.Tensor, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """Settle the cells of edge ``edge`` from voxels start (n, 3), each in its own frame (n,) of the summed-area
    tables sat (Fb, C*(H+1)*(W+1)), with pixel margins (C, n): whether each is surely occupied, surely empty (n,),
    and the votes ``_carve_cells`` needs (``_settle``).

    A cell's box is that of its voxel centres (clipped to the grid), not of its corners: for a box wholly in
    front of a camera the pinhole image of every point inside lies in the convex hull of the corners' images,
    so only rounding and the lens curvature (``margin``) widen it.
    """
    size = torch.tensor(grid.shape, device=start.device)
    last = torch.minimum(start + edge, size) - 1  # (n, 3)
    corners = torch.where(_CORNERS.to(start.device)[None], last[:, None], start[:, None])  # (n, 8, 3)
    world = grid.origin_tensor(start.device, rig.dtype) + grid.voxel_size * corners.reshape(-1, 3).to(rig.dtype)
    u, v, z = (w.view(rig.C, -1, 8) for w in rig.project(world))  # (C, n, 8) each
    lo = torch.stack([u.amin(-1), v.amin(-1)], 1) - margin[:, None]  # (C, 2, n)
    hi = torch.stack([u.amax(-1), v.amax(-1)], 1) + margin[:, None]
    front = z.amin(-1) > rig.depth_tol  # (C, n)
    behind = z.amax(-1) < -rig.depth_tol
    lo, hi = torch.round(lo), torch.round(hi)
    front &= torch.isfinite(lo).all(1) & torch.isfinite(hi).all(1)
    return _settle(rig, sat, lo, hi, front, behind, active[frame].T, need[frame], frame)


def _classify_cells(rig: _Rig, sat: torch.Tensor, grid: VoxelGrid, f: int, cells_x: range, config: HullConfig,
                    active: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Settle the cells of the coarse x-slab ``cells_x`` where the footprint bounds allow.

    sat: summed-area tables (Fb, C*(H+1)*(W+1)) int32; active (Fb, C) bool: the views that vote.
    Returns the flat coarse indices (n,) of the slab's cells; per frame, whether each is surely occupied and surely
    empty (Fb, n) bool; whether each lies wholly in front of every camera (n,) bool; and the lens curvature
    margin of each cell's box (C, n) in pixels.
    """
    dev = sat.device
    cX, cY, cZ = (-(-s // f) for s in grid.shape)
    a0, nx = cells_x.start, len(cells_x)
    # Lattice of cell corners at fine coordinates f*c - 1/2, one extra layer on every side
    # for the second differences; the corner box of a cell holds all its voxel centres.
    axes = [torch.arange(s - 1, s + n + 2, device=dev, dtype=rig.dtype) * f - 0.5
            for s, n in ((a0, nx), (0, cY), (0, cZ))]
    lattice = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)  # (nx+3, cY+3, cZ+3, 3)
    world = grid.origin_tensor(dev, rig.dtype) + grid.voxel_size * lattice.reshape(-1, 3)
    u, v, z = rig.project(world)
    shape = (rig.C, nx + 3, cY + 3, cZ + 3)
    uv = torch.stack([u, v], 1).reshape(rig.C, 2, *shape[1:])  # (C, 2, nx+3, cY+3, cZ+3)
    z = z.reshape(shape)

    inner = uv[:, :, 1:-1, 1:-1, 1:-1]  # (C, 2, nx+1, cY+1, cZ+1) the cells' corners
    curvature = 0
    for axis in (2, 3, 4):
        second = (uv.narrow(axis, 2, uv.shape[axis] - 2) - 2 * uv.narrow(axis, 1, uv.shape[axis] - 2)
                  + uv.narrow(axis, 0, uv.shape[axis] - 2)).abs().amax(1)  # (C, ...) max over u, v
        second = _trim(second, axis - 1)  # keep the inner corners on the other two axes
        curvature = curvature + _pool(second, torch.maximum)
    margin = config.coarse_margin_px + _CURVATURE_SAFETY * curvature  # (C, nx, cY, cZ)
    lo = _pool(inner, torch.minimum) - margin[:, None]  # (C, 2, nx, cY, cZ)
    hi = _pool(inner, torch.maximum) + margin[:, None]
    zc = z[:, 1:-1, 1:-1, 1:-1]
    front = _pool(zc, torch.minimum) > rig.depth_tol  # (C, nx, cY, cZ)
    behind = _pool(zc, torch.maximum) < -rig.depth_tol
    lo, hi = torch.round(lo).flatten(2), torch.round(hi).flatten(2)  # (C, 2, n) pixel range of the cell
    front = front.flatten(1) & torch.isfinite(lo).all(1) & torch.isfinite(hi).all(1)

    occupied, empty, _ = _settle(rig, sat, lo, hi, front, behind.flatten(1), active[:, :, None], rig.needed(active))
    ci = torch.arange(a0, a0 + nx, device=dev)[:, None, None]
    cj = torch.arange(cY, device=dev)[None, :, None]
    ck = torch.arange(cZ, device=dev)[None, None, :]
    index = ((ci * cY + cj) * cZ + ck).reshape(-1)
    return index, occupied, empty, front.all(0), (_CURVATURE_SAFETY * curvature).flatten(1)


def _settle(rig: _Rig, sat: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, front: torch.Tensor,
            behind: torch.Tensor, active: torch.Tensor, need: torch.Tensor, frame: torch.Tensor | None = None,
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """Whether cells are surely occupied and surely empty, from their rounded pixel boxes lo, hi (C, 2, n) and
    whether each is wholly in front of, wholly behind each camera (C, n).

    Without ``frame``: every cell in every frame of sat (Fb, ...), active (Fb, C, 1), need (Fb, 1) -> (Fb, n).
    With frame (n,): each cell in its own frame, active (C, n), need (n,) -> (n,). Also returns per camera and cell
    whether it surely sees every voxel, surely sees every voxel as background, and whether its votes differ from
    voxel to voxel (C, n) each (with frame; (Fb, C, n) without).
    """
    last = torch.stack([rig.last_u, rig.last_v], 1)  # (C, 2, 1)
    inside = front & ((lo >= 0) & (hi <= last)).all(1)  # whole box on the image
    outside = front & ((hi < 0) | (lo > last)).any(1)  # box off the image
    zero = torch.zeros_like(lo)
    lo = torch.where(front[:, None], torch.minimum(torch.maximum(lo, zero), last), zero).long()
    hi = torch.where(front[:, None], torch.minimum(torch.maximum(hi, zero), last), zero).long()
    count, area = _box_counts(sat, rig, lo, hi, frame)  # (Fb, C, n) or (C, n), (C, n)
    empty_box = count == 0
    full_box = count == area

    # Bounds, over the cell's voxels, on each camera's seeing, outside and inside votes.
    on_image = front & ~outside  # (C, n) the reachable pixels are the clipped box
    seen_lo = inside & active  # (Fb, C, n) or (C, n)
    seen_hi = ~(behind | outside) & active
    out_lo = inside & empty_box & active
    out_hi = seen_hi & ~(on_image & full_box)
    in_hi = seen_hi & ~(on_image & empty_box)
    tol = rig.tolerance
    occupied = (seen_lo.sum(-2) >= need) & (out_hi.sum(-2) <= tol)  # (Fb, n) or (n,)
    # An occupied voxel has >= need seeing cameras, <= tol of them outside, so >= need - tol inside.
    empty = (seen_hi.sum(-2) < need) | (out_lo.sum(-2) > tol) | (in_hi.sum(-2) < need - tol)
    # A camera's vote is the same for every voxel when it surely does not see the cell, or surely sees it all
    # as object (no possible outside vote) or all as background (surely outside).
    unsettled = seen_hi & ~(seen_lo & (out_lo | ~out_hi))
    return occupied, empty, (seen_lo, out_lo, unsettled)


def _box_counts(sat: torch.Tensor, rig: _Rig, lo: torch.Tensor, hi: torch.Tensor, frame: torch.Tensor | None = None):
    """Object pixels (Fb, C, n) in the inclusive pixel boxes lo..hi (C, 2, n) long, and their areas (C, n);
    with frame (n,), each box's count in its own frame only: (C, n)."""
    W1 = rig.W + 1
    base = torch.arange(rig.C, device=lo.device)[:, None] * ((rig.H + 1) * W1)  # (C, 1)
    u0, v0, u1, v1 = lo[:, 0], lo[:, 1], hi[:, 0] + 1, hi[:, 1] + 1
    if frame is not None:
        base = base + frame * sat.shape[1]  # (C, n)
        sat = sat.view(1, -1)

    def at(uu, vv):
        return sat[:, base + vv * W1 + uu]  # (Fb, C, n), or (1, C, n) with frame

    count = at(u1, v1) - at(u0, v1) - at(u1, v0) + at(u0, v0)
    return (count if frame is None else count[0]), (u1 - u0) * (v1 - v0)


def _summed_area(sil: torch.Tensor) -> torch.Tensor:
    """Summed-area tables of silhouettes (Fb, C, H, W) bool, flat (Fb, C*(H+1)*(W+1)) int32.

    Entry [v, u] counts the object pixels in rows < v and columns < u.
    """
    Fb, C, H, W = sil.shape
    table = torch.zeros(Fb, C, H + 1, W + 1, dtype=torch.int32, device=sil.device)
    inner = table[:, :, 1:, 1:]
    torch.cumsum(sil, 2, dtype=torch.int32, out=inner)  # into the table: no (Fb, C, H, W) temporaries
    inner.cumsum_(3)
    return table.reshape(Fb, -1)


def _pool(t: torch.Tensor, op) -> torch.Tensor:
    """Reduce each 2x2x2 block of neighbouring lattice values: (..., a, b, c) -> (..., a-1, b-1, c-1)."""
    for axis in (-3, -2, -1):
        n = t.shape[axis] - 1
        t = op(t.narrow(axis, 0, n), t.narrow(axis, 1, n))
    return t


def _trim(t: torch.Tensor, keep: int) -> torch.Tensor:
    """Drop the outer layer of t (C, a, b, c) on the two lattice axes other than ``keep`` (1, 2 or 3)."""
    for axis in (1, 2, 3):
        if axis != keep:
            t = t.narrow(axis, 1, t.shape[axis] - 2)
    return t


# plumbing --------------------------------------------------------------------------------


def _check_silhouettes(cameras: Cameras, silhouettes: torch.Tensor) -> torch.Tensor:
    """Silhouettes (C, H, W) or (F, C, H, W) bool, checked, as (F, C, H, W)."""
    if not isinstance(cameras, Cameras):
        raise ShapeError(f"cameras: expected torchseg.Cameras, got {type(cameras).__name__}")
    C = len(cameras)
    H, W = cameras.image_size
    if not isinstance(silhouettes, torch.Tensor) or silhouettes.dim() not in (3, 4):
        got = tuple(silhouettes.shape) if isinstance(silhouettes, torch.Tensor) else type(silhouettes).__name__
        raise ShapeError(f"silhouettes: expected shape (C, H, W) or (F, C, H, W) = (?, {C}, {H}, {W}), got {got}")
    check_shape("silhouettes", silhouettes, (None,) * (silhouettes.dim() - 3) + (C, H, W))
    if silhouettes.dtype != torch.bool:
        raise ShapeError(f"silhouettes: expected dtype torch.bool, got {silhouettes.dtype}")
    return silhouettes if silhouettes.dim() == 4 else silhouettes[None]


def _active(absent: torch.Tensor | None, sil: torch.Tensor) -> torch.Tensor:
    """(F, C) bool: the views that vote in each frame of silhouettes (F, C, H, W), from absent (C,) or (F, C)."""
    F, C = sil.shape[:2]
    if absent is None:
        return torch.ones(F, C, dtype=torch.bool, device=sil.device)
    if not isinstance(absent, torch.Tensor) or absent.dtype != torch.bool:
        raise ShapeError(f"absent: expected a bool tensor of shape ({C},) or ({F}, {C}), got "
                         f"{absent.dtype if isinstance(absent, torch.Tensor) else type(absent).__name__}")
    check_shape("absent", absent, (C,) if absent.dim() == 1 else (F, C))
    return ~absent.to(sil.device).expand(F, C)


def _prepare(cameras, silhouettes, grid, config):
    if not isinstance(config, HullConfig):
        raise ConfigError(f"config: expected a HullConfig, got {type(config).__name__}")
    if not isinstance(grid, VoxelGrid):
        raise ShapeError(f"grid: expected a torchseg.VoxelGrid, got {type(grid).__name__}")
    single = isinstance(silhouettes, torch.Tensor) and silhouettes.dim() == 3
    sil = _check_silhouettes(cameras, silhouettes)
    return _Rig(cameras.to(sil.device), grid, config), sil, single


def _voxels_per_chunk(config: HullConfig, C: int, F: int, dtype: torch.dtype) -> int:
    """Voxels per chunk: projection floats and indices per camera, gathered bools and counts per frame."""
    itemsize = torch.finfo(dtype).bits // 8
    per_voxel = C * (_PROJECTION_FLOATS * itemsize + 8) + F * (2 * C + 9)
    return max(1, config.chunk_bytes // per_voxel)


def _frame_batches(sil: torch.Tensor, config: HullConfig) -> list[slice]:
    """Frame slices whose summed-area tables take at most half the memory budget."""
    F, C, H, W = sil.shape
    per_frame = 4 * C * (H + 1) * (W + 1)
    step = max(1, config.chunk_bytes // (2 * per_frame))
    return [slice(s, min(s + step, F)) for s in range(0, F, step)]


def _slabs(rig: _Rig, grid: VoxelGrid, f: int, frames: slice, config: HullConfig) -> list[range]:
    """Coarse x-ranges whose corner lattice and per-frame box counts fit the memory budget."""
    cX, cY, cZ = (-(-s // f) for s in grid.shape)
    itemsize = torch.finfo(rig.dtype).bits // 8
    per_point = rig.C * (_PROJECTION_FLOATS * itemsize + 16 + 24 * (frames.stop - frames.start))
    step = max(1, config.chunk_bytes // ((cY + 3) * (cZ + 3) * per_point) - 3)
    return [range(s, min(s + step, cX)) for s in range(0, cX, step)]


def _unravel(flat: torch.Tensor, shape: tuple[int, int, int]) -> torch.Tensor:
    """Flat indices (n,) into a C-ordered (X, Y, Z) array -> indices (n, 3) long."""
    _, Y, Z = shape
    return torch.stack([flat // (Y * Z), (flat // Z) % Y, flat % Z], -1)


def crop_to_occupied(grid: VoxelGrid, hulls: torch.Tensor, margin: int = 2) -> tuple[VoxelGrid, torch.Tensor]:
    """The sub-grid holding every occupied voxel of hulls (F, X, Y, Z) plus ``margin`` voxels, and the hulls on it.

    Every later stage costs less on the smaller grid and nothing changes: the voxels
    dropped are empty in every frame, and off-grid counts as empty everywhere.
    """
    check_shape("hulls", hulls, (None, *grid.shape))
    occupied = hulls.any(0)
    if not bool(occupied.any()):
        return grid, hulls
    index = occupied.nonzero()
    size = torch.tensor(grid.shape, device=index.device)
    lo = (index.min(0).values - margin).clamp_min(0)
    hi = torch.minimum(index.max(0).values + margin + 1, size)
    lo_l, hi_l = lo.tolist(), hi.tolist()
    origin = tuple(o + grid.voxel_size * i for o, i in zip(grid.origin, lo_l))
    sub = VoxelGrid(origin, grid.voxel_size, tuple(h - l for l, h in zip(lo_l, hi_l)))
    return sub, hulls[:, lo_l[0]:hi_l[0], lo_l[1]:hi_l[1], lo_l[2]:hi_l[2]].contiguous()
