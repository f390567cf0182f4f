"""Pictures of a run: the segmented volume, an animation of the motion model, per-camera overlays.

Every picture colours labels the same way (``segment_colour``): segment k takes
``PALETTE[(k - 1) % len(PALETTE)]`` (Tableau-like qualitative colours, no greys),
ambiguous voxels (-2) are ``AMBIGUOUS_COLOUR`` grey and unassigned voxels (0)
``UNASSIGNED_COLOUR`` near-white (translucent in 3-D). 3-D pictures are rendered off
screen by pyvista/VTK (EGL where no display exists); pyvista is imported only here,
inside the functions. Views are oblique: the camera looks at the object from
``azimuth_deg`` about the world ``up`` axis and ``elevation_deg`` above the horizon.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..cameras import Cameras
from ..errors import ShapeError, check_shape
from ..grid import VoxelGrid
from ..motion import RigidMotion

#: Colours of segments 1, 2, 3, ... (cycled past the end); greys are kept for the special labels.
PALETTE = (
    "#4e79a7", "#f28e2b", "#59a14f", "#e15759", "#b07aa1", "#edc948", "#76b7b2",
    "#ff9da7", "#9c755f", "#8cd17d", "#d37295", "#a0cbe8", "#ffbe7d", "#499894",
)
#: Voxels claimed by two or more segments (label -2).
AMBIGUOUS_COLOUR = "#8c8c8c"
#: Hull voxels claimed by no segment (label 0).
UNASSIGNED_COLOUR = "#f7f7f2"
#: Overlay pictures: background, silhouette fill and silhouette outline.
OVERLAY_BACKGROUND = "#ffffff"
SILHOUETTE_COLOUR = "#cfcfcf"
OUTLINE_COLOUR = "#404040"

AMBIGUOUS = -2
OUTSIDE = -1
UNASSIGNED = 0
#: Surface lighting of the 3-D pictures: a high ambient share keeps colours close to the palette.
LIGHTING = {"ambient": 0.35, "diffuse": 0.7}
#: Seam-closing passes of ``project_labels``: the second fills where two seams cross.
GAP_PASSES = 2
#: Bits of the z-buffer key of ``project_labels``: quantised depth above, label code below.
_DEPTH_BITS, _CODE_BITS = 40, 20
#: Bytes of temporaries per (voxel, footprint offset) pair while splatting, for chunking.
_SPLAT_BYTES = 48
#: Share of the picture's height (or width) that the framed object may fill.
VIEW_FILL = 0.8
#: Vertices per mesh followed through the frames to frame the animation.
SWEPT_VERTICES = 2000
#: Re-centring passes of the view fit.
VIEW_REFINEMENTS = 3
#: Animation floor: its gap below the lowest point (share of the scene's diagonal) and its radius
#: (times the farthest point's distance from the centre, seen from above).
FLOOR_GAP, FLOOR_REACH = 0.02, 1.15
#: Length of a drawn hinge axis, in joint-sphere radii.
HINGE_AXIS_RADII = 6


def hex_to_rgb(colour: str) -> tuple[int, int, int]:
    """``"#rrggbb"`` to (r, g, b) in 0..255."""
    c = colour.lstrip("#")
    return int(c[0:2], 16), int(c[2:4], 16), int(c[4:6], 16)


def segment_colour(segment_id: int) -> str:
    """The colour ``"#rrggbb"`` of a label in every picture: segment id >= 1, -2 ambiguous, 0 unassigned."""
    segment_id = int(segment_id)
    if segment_id == AMBIGUOUS:
        return AMBIGUOUS_COLOUR
    if segment_id == UNASSIGNED:
        return UNASSIGNED_COLOUR
    if segment_id < 1:
        raise ShapeError(f"segment_id: expected an id >= 1, -2 (ambiguous) or 0 (unassigned), got {segment_id}")
    return PALETTE[(segment_id - 1) % len(PALETTE)]


def label_colours(labels: torch.Tensor) -> torch.Tensor:
    """RGB uint8 (*, 3) of labels (*) (-2, 0 or k >= 1; -1 gets the overlay background), on labels' device."""
    top = max(int(labels.max()) if labels.numel() else 0, 0)
    table = [OVERLAY_BACKGROUND if v == OUTSIDE else segment_colour(v) for v in range(AMBIGUOUS, top + 1)]
    lut = torch.tensor([hex_to_rgb(c) for c in table], dtype=torch.uint8, device=labels.device)
    return lut[(labels.long() - AMBIGUOUS).clamp_min(0)]


# configs -----------------------------------------------------------------------------

@dataclass(frozen=True)
class RenderConfig:
    """The picture of the segmented volume (render.png)."""

    window_size: tuple[int, int] = (800, 600)
    """(width, height) in pixels"""
    azimuth_deg: float = -60.0
    """viewing direction about the up axis, from the world +x axis"""
    elevation_deg: float = 25.0
    """viewing direction above the horizontal plane"""
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """world up direction (the synthetic scenes and most capture rigs use +z)"""
    edge_min_px: float = 7.0
    """outline every voxel (to show the voxel size) when a voxel spans at least this many pixels"""
    edge_colour: str = "#505050"
    """colour of the voxel outlines"""
    unassigned_opacity: float = 0.3
    """opacity of unassigned voxels, drawn light and see-through so that segments show behind them"""
    background: str = "#ffffff"
    """background colour"""
    font_size: int = 15
    """text size of the title and the colour key, in pixels"""


@dataclass(frozen=True)
class AnimationConfig:
    """The animation of the segment meshes over the frames (animation.gif)."""

    window_size: tuple[int, int] = (480, 360)
    """(width, height) in pixels"""
    frame_ms: int = 250
    """display time of one frame"""
    azimuth_deg: float = -60.0
    """viewing direction about the up axis, from the world +x axis"""
    elevation_deg: float = 25.0
    """viewing direction above the horizontal plane"""
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """world up direction"""
    joint_radius: float = 0.02
    """radius of the joint spheres as a fraction of the diagonal of the space swept by the meshes"""
    joint_colour: str = "#202020"
    """colour of the joint spheres and hinge axes"""
    floor: bool = True
    """draw a light floor under the lowest point reached, for a sense of up and down"""
    floor_colour: str = "#eeeeee"
    """colour of the floor disc"""
    gif_colours: int = 200
    """GIF palette size (2..256), one palette for all frames so that colours do not flicker"""
    background: str = "#ffffff"
    """background colour"""
    font_size: int = 13
    """text size of the frame counter and the colour key, in pixels"""


@dataclass(frozen=True)
class OverlayConfig:
    """Segment labels projected onto each camera's reference silhouette (overlays/<camera>.png)."""

    footprint_scale: float = 0.8
    """splat side in projected voxel sizes (voxel_size * focal / depth); under 1 keeps the outline on the silhouette"""
    close_gaps: bool = True
    """fill the one-pixel seams that under-sized splats leave between neighbouring voxels"""
    max_footprint_px: int = 16
    """cap on the half side of a splat in pixels, bounding the memory of the splatting"""
    label_alpha: float = 0.85
    """opacity of the label colours over the grey silhouette"""
    legend: bool = True
    """draw the camera name and a colour key on the picture"""
    font_size: int = 11
    """text size of the camera name and the colour key, in pixels"""
    chunk_bytes: int = 256 * 2**20
    """memory budget of one chunk of splats"""


# render.png --------------------------------------------------------------------------

def render_segments(
    path: str | Path,
    labels: torch.Tensor,
    grid: VoxelGrid,
    *,
    names: Mapping[int, str] | None = None,
    title: str | None = None,
    config: RenderConfig | None = None,
) -> Path:
    """Render the labelled hull voxels (X, Y, Z) int (FORMAT.md labels) as coloured cubes into ``path`` (PNG).

    Every voxel with a label other than -1 is a cube; segments take ``segment_colour``,
    ambiguous voxels grey, unassigned ones near-white and see-through. A key beside the
    view gives each label's name (``names``: {id: name}) and voxel count; ``title`` (the
    scene's name, say) heads the text at the top left. Returns ``path``.
    """
    config = config or RenderConfig()
    _check_labels(labels, grid)
    pv = _pyvista()
    lab = labels.to(torch.int64).cpu().numpy()
    image = pv.ImageData(
        dimensions=tuple(s + 1 for s in grid.shape),
        spacing=(grid.voxel_size,) * 3,
        origin=tuple(o - grid.voxel_size / 2 for o in grid.origin),  # cells centred on the voxel centres
    )
    flat = lab.ravel(order="F")  # VTK cell order: x fastest
    image.cell_data["label"] = flat

    counts = {int(v): int(c) for v, c in zip(*np.unique(flat[flat != OUTSIDE], return_counts=True), strict=True)}
    hull = sum(counts.values())
    order = sorted(c for c in counts if c >= 1) + [c for c in (AMBIGUOUS, UNASSIGNED) if c in counts]
    key = [(f"{_label_name(v, names)}: {counts[v]:,} voxels", segment_colour(v)) for v in order]
    panel = _key_width(key, config.font_size)
    plotter = pv.Plotter(off_screen=True, window_size=list(config.window_size))
    plotter.set_background(config.background)
    layers = []
    for cells, opacity in ((np.flatnonzero((flat != OUTSIDE) & (flat != UNASSIGNED)), 1.0),
                           (np.flatnonzero(flat == UNASSIGNED), config.unassigned_opacity)):
        if len(cells):
            layers.append((_outer_surface(pv, image.extract_cells(cells)), opacity))
    voxel_px = 0.0
    if hull:
        shown = np.concatenate([np.asarray(surface.points, dtype=np.float64) for surface, _ in layers])
        voxel_px = _look(plotter, shown, config.azimuth_deg, config.elevation_deg, config.up,
                         reserve_px=panel) * grid.voxel_size
    for surface, opacity in layers:
        surface.cell_data["rgb"] = label_colours(torch.from_numpy(np.asarray(surface.cell_data["label"]))).numpy()
        plotter.add_mesh(
            surface, scalars="rgb", rgb=True, opacity=opacity, show_edges=voxel_px >= config.edge_min_px,
            edge_color=config.edge_colour, line_width=1, show_scalar_bar=False, reset_camera=False,
            ambient=LIGHTING["ambient"], diffuse=LIGHTING["diffuse"], specular=0.0,
        )
    plotter.render()
    view = np.asarray(plotter.screenshot(return_img=True))[..., :3]
    plotter.close()
    lines = [title] if title else []
    lines += ["Segmentation of the reference frame", f"{hull:,} hull voxels of {_length(grid.voxel_size)}"]
    picture = _annotate(view, lines, key, font_size=config.font_size)
    path = Path(path)
    _save_png(path, picture)
    return path


# animation.gif -----------------------------------------------------------------------

def render_animation(
    path: str | Path,
    meshes: Mapping[int, object],
    motions: RigidMotion,
    joints: Mapping | Sequence[Mapping] | None = None,
    *,
    segment_ids: Sequence[int] | None = None,
    names: Mapping[int, str] | None = None,
    config: AnimationConfig | None = None,
) -> Path:
    """Animate the segment meshes through all F frames into ``path`` (GIF, one picture per frame).

    meshes: {segment id: trimesh.Trimesh} at the reference frame (world); motions:
    RigidMotion (S, F) frame_k_from_ref, row s for ``segment_ids[s]`` (default: the
    sorted mesh ids). joints: joints.json content ({"joints": [...]}) or its list, each
    with ``child`` a segment id and ``center`` (3,) in reference-frame world; a joint
    moves with its child, drawn as a sphere (and its axis, for a hinge) over the meshes.
    The camera is fixed and frames everything the meshes sweep. Returns ``path``.
    """
    config = config or AnimationConfig()
    if not 2 <= config.gif_colours <= 256:
        raise ShapeError(f"gif_colours: expected 2..256, got {config.gif_colours}")
    ids = sorted(int(k) for k in meshes) if segment_ids is None else [int(v) for v in segment_ids]
    check_shape("motions", motions.t, (len(ids), None, 3))
    missing = [v for v in ids if v not in meshes]
    if missing:
        raise ShapeError(f"meshes: expected a mesh for every segment id {ids}, got none for {missing}")
    joint_list = _joint_list(joints, ids)
    F = motions.t.shape[1]
    if F == 0:
        raise ShapeError("motions: expected (S, F) with at least one frame, got F = 0")
    pv = _pyvista()
    T = motions.to(device="cpu", dtype=torch.float64).matrix().numpy()  # (S, F, 4, 4)

    swept = _swept_points(meshes, ids, motions)  # (P, 3)
    if len(swept) == 0:
        raise ShapeError(f"meshes: expected at least one non-empty mesh, got none with vertices for ids {ids}")
    lo, hi = swept.min(0), swept.max(0)
    diagonal = max(float(np.linalg.norm(hi - lo)), 1e-6)
    key = [(_label_name(v, names), segment_colour(v)) for v in ids]
    if joint_list:
        key.append(("joint", config.joint_colour))
    panel = _key_width(key, config.font_size)
    plotter = pv.Plotter(off_screen=True, window_size=list(config.window_size))
    plotter.set_background(config.background)
    actors = []  # (actor, segment row, transform applied before the segment's motion)
    for s, sid in enumerate(ids):
        mesh = meshes[sid]
        if len(mesh.faces) == 0:
            continue
        faces = np.hstack([np.full((len(mesh.faces), 1), 3), np.asarray(mesh.faces)]).ravel()
        poly = pv.PolyData(np.asarray(mesh.vertices, dtype=np.float64), faces)
        actor = plotter.add_mesh(poly, color=segment_colour(sid), smooth_shading=True, specular=0.2,
                                 ambient=LIGHTING["ambient"], diffuse=LIGHTING["diffuse"])
        actors.append((actor, s, np.eye(4)))
    if joint_list:
        # joints sit inside the body: a second render layer draws them over the meshes, X-ray style
        front = pv.Renderer(plotter)
        front.SetLayer(1)
        front.SetActiveCamera(plotter.renderer.GetActiveCamera())
        plotter.ren_win.SetNumberOfLayers(2)
        plotter.ren_win.AddRenderer(front)
        radius = config.joint_radius * diagonal
        for joint in joint_list:
            s = ids.index(joint["child"])
            # built around the origin: the child's motion after a shift to the centre carries it along
            shapes = [pv.Sphere(radius=radius, center=(0, 0, 0))]
            if joint["axis"] is not None:
                axis = np.asarray(joint["axis"], dtype=np.float64)
                half = HINGE_AXIS_RADII / 2 * radius
                shapes.append(pv.Tube(pointa=tuple(-half * axis), pointb=tuple(half * axis), radius=radius / 3))
            for shape in shapes:
                actor = pv.Actor(mapper=pv.DataSetMapper(shape.compute_normals()))
                actor.prop.color = config.joint_colour
                actor.prop.interpolation = "phong"
                front.add_actor(actor)
                actors.append((actor, s, _translation(np.asarray(joint["center"], dtype=np.float64))))
    if config.floor:
        up = np.asarray(config.up, dtype=np.float64)
        up = up / np.linalg.norm(up)
        centre = (lo + hi) / 2
        low = float((swept @ up).min()) - FLOOR_GAP * diagonal
        flat = swept - centre - np.outer((swept - centre) @ up, up)  # the points seen from above
        reach = FLOOR_REACH * float(np.linalg.norm(flat, axis=1).max()) + FLOOR_GAP * diagonal
        plotter.add_mesh(pv.Disc(center=centre - (centre @ up - low) * up, inner=0, outer=reach,
                                 normal=up, c_res=96), color=config.floor_colour, lighting=False)
    _look(plotter, swept, config.azimuth_deg, config.elevation_deg, config.up, reserve_px=panel)

    frames = []
    for f in range(F):  # one rendered picture per frame
        for actor, s, before in actors:
            actor.user_matrix = T[s, f] @ before
        plotter.render()
        view = np.asarray(plotter.screenshot(return_img=True))[..., :3]
        frames.append(_annotate(view, [f"frame {f} of {F - 1}"], key, font_size=config.font_size))
    plotter.close()
    path = Path(path)
    _write_gif(path, frames, config)
    return path


def _write_gif(path: Path, frames: list[np.ndarray], config: AnimationConfig) -> None:
    from PIL import Image

    pictures = [Image.fromarray(f) for f in frames]
    # one palette from a strip of all frames, so that no frame's colours drift
    strip = Image.fromarray(np.concatenate([f[::4, ::4] for f in frames], axis=0))
    palette = strip.quantize(colors=config.gif_colours, method=Image.Quantize.MEDIANCUT)
    indexed = [p.quantize(palette=palette, dither=Image.Dither.NONE) for p in pictures]
    indexed[0].save(path, format="GIF", save_all=True, append_images=indexed[1:], duration=config.frame_ms,
                    loop=0, optimize=False)


def _swept_points(meshes, ids, motions: RigidMotion, per_mesh: int = SWEPT_VERTICES) -> np.ndarray:
    """World points (P, 3): up to ``per_mesh`` vertices of every mesh moved to every frame."""
    out = [np.zeros((0, 3))]
    for s, sid in enumerate(ids):  # S segments; each moves its vertices through all F frames at once
        v = np.asarray(meshes[sid].vertices, dtype=np.float64)
        if len(v) == 0:
            continue
        v = v[:: max(1, len(v) // per_mesh)]
        moved = motions[s].to(device="cpu", dtype=torch.float64).apply(torch.from_numpy(v)[None])  # (F, n, 3)
        out.append(moved.reshape(-1, 3).numpy())
    return np.concatenate(out)


def _joint_list(joints, ids: list[int]) -> list[dict]:
    if joints is None:
        return []
    items = joints.get("joints", []) if isinstance(joints, Mapping) else list(joints)
    out = []
    for j in items:
        if int(j["child"]) not in ids:
            raise ShapeError(f"joints: expected each child to be one of the segment ids {ids}, got {j['child']}")
        if len(j["center"]) != 3:
            raise ShapeError(f"joints: expected a center of 3 coordinates, got {j['center']}")
        out.append({"child": int(j["child"]), "center": list(j["center"]), "axis": j.get("axis")})
    return out


def _translation(centre: np.ndarray) -> np.ndarray:
    M = np.eye(4)
    M[:3, 3] = centre
    return M


# overlays/<camera>.png ---------------------------------------------------------------

def project_labels(
    cameras: Cameras,
    labels: torch.Tensor,
    grid: VoxelGrid,
    config: OverlayConfig | None = None,
) -> torch.Tensor:
    """Label images (C, H, W) long of the labelled voxels seen by every camera, z-buffered.

    labels: (X, Y, Z) int (FORMAT.md); every surface voxel (a label other than -1 with a
    face neighbour at -1 or off the grid: an enclosed voxel is never the front-most) is
    splatted as a square of side ``footprint_scale * voxel_size * focal / depth`` pixels
    around its projected centre; the front-most voxel wins each pixel. The default square
    is under a voxel because the outline of projected cubes is the extreme over a whole
    line of sight and so stands out of the silhouette by up to half a voxel; with
    ``close_gaps`` the one-pixel seams this leaves between splats are filled. Pixels no
    voxel reaches get -1. (H, W) = ``cameras.image_size``; on the labels' device.
    """
    config = config or OverlayConfig()
    _check_labels(labels, grid)
    device = labels.device
    cameras = cameras.to(device=device)
    H, W = cameras.image_size
    C = len(cameras)
    occupied = labels != OUTSIDE
    shown = occupied & ~_enclosed(occupied)
    ijk = shown.nonzero()  # (V, 3)
    codes = labels[shown].long() - AMBIGUOUS  # 0.. for -2, 0, 1, 2, ...
    if codes.numel() and int(codes.max()) >= 1 << _CODE_BITS:
        raise ShapeError(f"labels: expected segment ids below {(1 << _CODE_BITS) + AMBIGUOUS}, got {int(labels.max())}")
    centres = grid.index_to_world(ijk.to(torch.float32))  # (V, 3)
    empty = torch.iinfo(torch.long).max
    out = torch.full((C, H * W), empty, dtype=torch.long, device=device)
    res = cameras.resolution_tensor()
    for c in range(C if ijk.shape[0] else 0):  # C cameras; all voxels of one camera are splatted at once, chunked
        uv, depth = cameras.select([c]).project(centres)  # (1, V, 2), (1, V)
        uv, depth = uv[0], depth[0]
        front = depth > 0
        if not bool(front.any()):
            continue
        focal = cameras.K[c, [0, 1], [0, 1]].abs().max()
        half = (0.5 * config.footprint_scale * grid.voxel_size * focal / depth.clamp_min(1e-9))
        half = half.clamp(max=config.max_footprint_px)
        reach = int(math.ceil(float(half[front].max())))
        offsets = torch.arange(-reach, reach + 1, device=device)
        offsets = torch.stack(torch.meshgrid(offsets, offsets, indexing="ij"), -1).reshape(-1, 2)  # (O, 2)
        # one z-buffer pass: the key orders by depth (high bits), then by label code (low bits) so that
        # exact depth ties resolve the same way on every run and device
        far = depth[front].max().clamp_min(1e-9)
        quantised = (depth.clamp_min(0) / far * ((1 << _DEPTH_BITS) - 1)).long()
        key = (quantised << _CODE_BITS) | codes  # (V,)
        width, height = int(res[c, 0]), int(res[c, 1])
        step = max(1, config.chunk_bytes // (offsets.shape[0] * _SPLAT_BYTES))
        for start in range(0, uv.shape[0], step):
            sl = slice(start, start + step)
            pix, keep = _splat(uv[sl], half[sl], front[sl], offsets, width, height)
            flat = (pix[..., 1] * W + pix[..., 0])[keep]  # (M,)
            out[c].scatter_reduce_(0, flat, key[sl, None].expand_as(keep)[keep], reduce="amin")
    out = out.reshape(C, H, W)
    for _ in range(GAP_PASSES if config.close_gaps else 0):
        out = _close_gaps(out, empty)
    label = (out & ((1 << _CODE_BITS) - 1)) + AMBIGUOUS
    return torch.where(out == empty, torch.full_like(out, OUTSIDE), label)


def _close_gaps(keys: torch.Tensor, empty: int) -> torch.Tensor:
    """Fill each empty pixel of keys (C, H, W) whose left and right, or upper and lower, neighbours
    are both set, with the front-most (smallest) of those keys: the one-pixel seams that slightly
    shrunken splats leave between neighbouring voxels."""
    fill = torch.full_like(keys, empty)
    pairs = (
        (keys[:, :, :-2], keys[:, :, 2:], (slice(None), slice(None), slice(1, -1))),
        (keys[:, :-2, :], keys[:, 2:, :], (slice(None), slice(1, -1), slice(None))),
    )
    for a, b, inner in pairs:
        both = (a != empty) & (b != empty)
        fill[inner] = torch.minimum(fill[inner], torch.where(both, torch.minimum(a, b), torch.full_like(a, empty)))
    return torch.where(keys == empty, fill, keys)


def _enclosed(occupied: torch.Tensor) -> torch.Tensor:
    """(X, Y, Z) bool: occupied voxels whose six face neighbours are all occupied (off the grid is empty)."""
    padded = torch.nn.functional.pad(occupied, (1, 1, 1, 1, 1, 1))
    inner = padded[1:-1, 1:-1, 1:-1].clone()
    for axis in range(3):  # the six face neighbours, two shifts per axis
        for shift in (0, 2):
            index = [slice(1, -1)] * 3
            index[axis] = slice(shift, shift + occupied.shape[axis])
            inner &= padded[tuple(index)]
    return inner


def _splat(uv, half, front, offsets, width, height):
    """Pixels (V, O, 2) long covered by squares of half side ``half`` (V,) around uv (V, 2), and a mask (V, O)."""
    base = torch.round(uv).long()  # (V, 2)
    pix = base[:, None, :] + offsets[None]  # (V, O, 2)
    gap = (pix.to(uv.dtype) - uv[:, None, :]).abs().amax(-1)  # distance of each pixel centre to the voxel's
    keep = (gap <= half[:, None]) & front[:, None]
    keep |= (offsets.abs().amax(-1) == 0)[None] & front[:, None]  # a far voxel still marks its own pixel
    keep &= (pix[..., 0] >= 0) & (pix[..., 0] < width) & (pix[..., 1] >= 0) & (pix[..., 1] < height)
    return pix, keep


def render_overlays(
    folder: str | Path,
    cameras: Cameras,
    silhouettes_ref: torch.Tensor,
    resolved: torch.Tensor,
    grid: VoxelGrid,
    *,
    config: OverlayConfig | None = None,
) -> dict[str, Path]:
    """Write ``folder/overlays/<camera name>.png``: each camera's reference silhouette in grey with the
    labels (X, Y, Z) projected onto it (``project_labels``), outlined in dark grey.

    silhouettes_ref: (C, H, W) bool, (H, W) = ``cameras.image_size``; each picture has its
    camera's resolution. Returns {camera name: path}.
    """
    config = config or OverlayConfig()
    C = len(cameras)
    H, W = cameras.image_size
    check_shape("silhouettes_ref", silhouettes_ref, (C, H, W))
    if silhouettes_ref.dtype != torch.bool:
        raise ShapeError(f"silhouettes_ref: expected dtype torch.bool, got {silhouettes_ref.dtype}")
    if not 0 <= config.label_alpha <= 1:
        raise ShapeError(f"label_alpha: expected a value in [0, 1], got {config.label_alpha}")
    projected = project_labels(cameras, resolved, grid, config)  # (C, H, W)
    sil = silhouettes_ref.to(projected.device)
    pictures = _overlay_pictures(sil, projected, config.label_alpha).cpu().numpy()  # (C, H, W, 3)
    present = sorted(int(v) for v in torch.unique(projected).tolist() if v != OUTSIDE)
    order = [v for v in present if v >= 1] + [v for v in (AMBIGUOUS, UNASSIGNED) if v in present]
    key = [("silhouette", SILHOUETTE_COLOUR)] + [(_label_name(v, None), segment_colour(v)) for v in order]
    out_dir = Path(folder) / "overlays"
    out_dir.mkdir(parents=True, exist_ok=True)
    written = {}
    for c, name in enumerate(cameras.names):  # C pictures
        w, h = cameras.resolution[c]
        picture = pictures[c, :h, :w]
        if config.legend:
            picture = _annotate(picture, [name], key, font_size=config.font_size)
        target = out_dir / f"{name}.png"
        _save_png(target, picture)
        written[name] = target
    return written


def _overlay_pictures(sil: torch.Tensor, projected: torch.Tensor, alpha: float) -> torch.Tensor:
    """RGB uint8 (C, H, W, 3): background, grey silhouette, blended labels, silhouette outline."""
    device = sil.device
    background = torch.tensor(hex_to_rgb(OVERLAY_BACKGROUND), dtype=torch.float32, device=device)
    grey = torch.tensor(hex_to_rgb(SILHOUETTE_COLOUR), dtype=torch.float32, device=device)
    outline = torch.tensor(hex_to_rgb(OUTLINE_COLOUR), dtype=torch.float32, device=device)
    base = torch.where(sil[..., None], grey, background)  # (C, H, W, 3)
    colours = label_colours(projected).float()
    labelled = (projected != OUTSIDE)[..., None]
    picture = torch.where(labelled, alpha * colours + (1 - alpha) * base, base)
    s = sil.float()[:, None]
    # a silhouette pixel with a background 4-neighbour lies on the outline
    eroded = -torch.nn.functional.max_pool2d(-s, kernel_size=3, stride=1, padding=1)
    edge = (s > eroded)[:, 0, ..., None]
    picture = torch.where(edge, outline, picture)
    return picture.round().clamp(0, 255).to(torch.uint8)


def _font(size: int):
    from PIL import ImageFont

    return ImageFont.load_default(size=size)


def _key_width(key: list[tuple[str, str]], font_size: int) -> int:
    """Width in pixels of the side panel that holds the colour key (0 without a key)."""
    if not key:
        return 0
    font = _font(font_size)
    return int(max(font.getlength(text) for text, _ in key)) + font_size + 4 * _pad(font_size)


def _pad(font_size: int) -> int:
    return max(3, font_size // 3)


def _draw_key(draw, key, x0: int, font_size: int) -> None:
    """The colour key (text, colour) from x0, top down: a swatch and its text per row."""
    font = _font(font_size)
    pad = _pad(font_size)
    step = font_size + pad // 2 + 1
    box = font_size - 2
    for i, (text, colour) in enumerate(key):
        y = 2 * pad + i * step
        draw.rectangle((x0, y + 1, x0 + box, y + 1 + box), fill=colour, outline=OUTLINE_COLOUR)
        draw.text((x0 + box + pad, y), text, fill=OUTLINE_COLOUR, font=font)


def _draw_lines(draw, lines: list[str], font_size: int) -> None:
    font = _font(font_size)
    pad = _pad(font_size)
    for i, line in enumerate(lines):
        draw.text((pad, pad + i * (font_size + pad // 2 + 1)), line, fill=OUTLINE_COLOUR, font=font)


def _annotate(picture: np.ndarray, lines: list[str], key: list[tuple[str, str]], *, font_size: int) -> np.ndarray:
    """Text ``lines`` at the top left and the colour key on a white box at the top right of a picture
    (``_key_width`` wide)."""
    from PIL import Image, ImageDraw

    image = Image.fromarray(np.ascontiguousarray(picture))
    draw = ImageDraw.Draw(image)
    _draw_lines(draw, lines, font_size)
    if key:
        pad = _pad(font_size)
        x0 = image.width - _key_width(key, font_size) + pad
        bottom = 2 * pad + len(key) * (font_size + pad // 2 + 1) + pad // 2
        draw.rounded_rectangle((x0 - pad, pad // 2, image.width - pad // 2, bottom), radius=pad,
                               fill="#ffffff", outline="#b0b0b0")
        _draw_key(draw, key, x0, font_size)
    return np.asarray(image)


def _save_png(path: Path, picture: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(np.ascontiguousarray(picture)).save(path)


# shared helpers ----------------------------------------------------------------------

def _pyvista():
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    import pyvista as pv

    return pv


def _outer_surface(pv, cells):
    """The outer faces of a set of cells as PolyData, cell data kept (VTK's geometry filter)."""
    from vtkmodules.vtkFiltersGeometry import vtkGeometryFilter

    geometry = vtkGeometryFilter()
    geometry.SetInputData(cells)
    geometry.Update()
    return pv.wrap(geometry.GetOutput())


def _check_labels(labels: torch.Tensor, grid: VoxelGrid) -> None:
    check_shape("labels", labels, grid.shape)
    if labels.is_floating_point() or labels.dtype == torch.bool:
        raise ShapeError(f"labels: expected an integer label tensor, got dtype {labels.dtype}")
    if labels.numel() and int(labels.min()) < AMBIGUOUS:
        raise ShapeError(f"labels: expected values -2, -1, 0 or k >= 1, got a minimum of {int(labels.min())}")


def _label_name(v: int, names: Mapping[int, str] | None) -> str:
    if v == AMBIGUOUS:
        return "ambiguous"
    if v == UNASSIGNED:
        return "unassigned"
    name = (names or {}).get(v)
    return f"{v} {name}" if name else f"segment {v}"


def _length(metres: float) -> str:
    return f"{metres * 100:g} cm" if metres >= 0.01 else f"{metres * 1000:g} mm"


def _look(plotter, points: np.ndarray, azimuth_deg: float, elevation_deg: float, up,
          fill: float = VIEW_FILL, reserve_px: int = 0) -> float:
    """Point the perspective camera at world points (P, 3) from the oblique direction, so that they
    fill ``fill`` of the picture's height or width, whichever binds first, centred in the picture
    less a column of ``reserve_px`` on its right (kept for the colour key).

    Returns the picture's scale at the points' centre in pixels per metre."""
    up = np.asarray(up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    ref = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = ref - (ref @ up) * up
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    back = math.cos(el) * (math.cos(az) * e1 + math.sin(az) * e2) + math.sin(el) * up  # centre -> eye
    right = np.cross(-back, up)
    right /= np.linalg.norm(right)
    screen_up = np.cross(right, -back)
    tan_v = math.tan(math.radians(plotter.camera.view_angle) / 2) * fill
    width, height = plotter.window_size
    reserve_px = min(reserve_px, width // 2)
    tan_h = tan_v * (width - reserve_px) / height
    # the view axis lands at the centre of the free part: normalised x = -reserve / width
    plotter.camera.SetWindowCenter(reserve_px / width, 0.0)

    def fit(centre):
        """Eye distance from ``centre`` that fits every point, and the picture's centre offset (world)."""
        rel = points - centre
        toward = rel @ back  # how far each point stands out towards the eye
        x, y = rel @ right, rel @ screen_up
        distance = max(float((toward + np.abs(y) / tan_v).max()), float((toward + np.abs(x) / tan_h).max()), 1e-6)
        sx, sy = x / (distance - toward), y / (distance - toward)  # tangents of the picture positions
        return distance, distance * ((sx.max() + sx.min()) / 2 * right + (sy.max() + sy.min()) / 2 * screen_up)

    centre = (points.min(0) + points.max(0)) / 2
    for _ in range(VIEW_REFINEMENTS):  # perspective shifts the picture: re-centre on it
        centre = centre + fit(centre)[1]
    distance = fit(centre)[0]
    plotter.camera_position = [tuple(centre + distance * back), tuple(centre), tuple(screen_up)]
    plotter.reset_camera_clipping_range()
    return fill * height / 2 / (tan_v * distance)
