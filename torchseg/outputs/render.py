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
#: Share of the picture's height (or width) that the framed box's corners may fill.
VIEW_FILL = 0.8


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
    show_edges: bool = True
    """outline every voxel, so that the voxel size can be seen"""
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
    """palette size of the GIF (at most 256), one palette shared by all frames so colours do not flicker"""
    background: str = "#ffffff"
    """background colour"""
    font_size: int = 13
    """text size of the frame counter and the colour key, in pixels"""


@dataclass(frozen=True)
class OverlayConfig:
    """Segment labels projected onto each camera's reference silhouette (overlays/<camera>.png)."""

    footprint_scale: float = 1.0
    """side of the square splatted per voxel, in projected voxel sizes (voxel_size * focal / depth)"""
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
    ambiguous voxels grey, unassigned ones near-white and see-through. A legend gives
    each label's name (``names``: {id: name}) and voxel count. Returns ``path``.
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

    plotter = pv.Plotter(off_screen=True, window_size=list(config.window_size))
    plotter.set_background(config.background)
    solid = np.flatnonzero((flat != OUTSIDE) & (flat != UNASSIGNED))
    empty = np.flatnonzero(flat == UNASSIGNED)
    for cells, opacity in ((solid, 1.0), (empty, config.unassigned_opacity)):
        if len(cells) == 0:
            continue
        surface = _outer_surface(pv, image.extract_cells(cells))
        colours = label_colours(torch.from_numpy(np.asarray(surface.cell_data["label"])))
        surface.cell_data["rgb"] = colours.numpy()
        plotter.add_mesh(
            surface, scalars="rgb", rgb=True, opacity=opacity, show_edges=config.show_edges,
            edge_color=config.edge_colour, line_width=1, show_scalar_bar=False,
        )
    counts = {int(v): int(c) for v, c in zip(*np.unique(flat[flat != OUTSIDE], return_counts=True))}
    hull = sum(counts.values())
    if hull:
        ijk = np.argwhere(lab != OUTSIDE)
        lo = np.asarray(grid.origin) + grid.voxel_size * (ijk.min(0) - 0.5)
        hi = np.asarray(grid.origin) + grid.voxel_size * (ijk.max(0) + 0.5)
        _look(plotter, lo, hi, config.azimuth_deg, config.elevation_deg, config.up)
    plotter.render()
    picture = np.asarray(plotter.screenshot(return_img=True))[..., :3]
    plotter.close()
    order = sorted(c for c in counts if c >= 1) + [c for c in (AMBIGUOUS, UNASSIGNED) if c in counts]
    heading = title or "Segmentation of the reference frame"
    picture = _annotate(
        picture,
        [heading, f"{hull} hull voxels of {_length(grid.voxel_size)}"],
        [(f"{_label_name(v, names)}: {counts[v]} voxels", segment_colour(v)) for v in order],
        font_size=config.font_size,
    )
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
    moves with its child, drawn as a sphere (and its axis, for a hinge). The camera is
    fixed and frames everything the meshes sweep. Returns ``path``.
    """
    config = config or AnimationConfig()
    ids = sorted(int(k) for k in meshes) if segment_ids is None else [int(v) for v in segment_ids]
    check_shape("motions", motions.t, (len(ids), None, 3))
    missing = [v for v in ids if v not in meshes]
    if missing:
        raise ShapeError(f"meshes: expected a mesh for every segment id {ids}, got none for {missing}")
    joint_list = _joint_list(joints, ids)
    pv = _pyvista()
    F = motions.t.shape[1]
    T = motions.to(device="cpu", dtype=torch.float64).matrix().numpy()  # (S, F, 4, 4)

    lo, hi = _swept_bounds(meshes, ids, motions)
    if not np.isfinite(lo).all():
        raise ShapeError(f"meshes: expected at least one non-empty mesh, got none with vertices for ids {ids}")
    diagonal = max(float(np.linalg.norm(hi - lo)), 1e-6)
    plotter = pv.Plotter(off_screen=True, window_size=list(config.window_size))
    plotter.set_background(config.background)
    actors = []  # (actor, segment row, transform applied before the segment's motion)
    for s, sid in enumerate(ids):
        mesh = meshes[sid]
        if len(mesh.faces) == 0:
            continue
        faces = np.hstack([np.full((len(mesh.faces), 1), 3), np.asarray(mesh.faces)]).ravel()
        poly = pv.PolyData(np.asarray(mesh.vertices, dtype=np.float64), faces)
        actor = plotter.add_mesh(poly, color=segment_colour(sid), smooth_shading=True, specular=0.2)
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
                shapes.append(pv.Tube(pointa=tuple(-3 * radius * axis), pointb=tuple(3 * radius * axis),
                                      radius=radius / 3))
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
        corners = np.stack(np.meshgrid(*zip(lo, hi), indexing="ij"), -1).reshape(-1, 3)
        low = float((corners @ up).min()) - 0.02 * diagonal
        plotter.add_mesh(pv.Disc(center=centre - (centre @ up - low) * up, inner=0, outer=0.6 * diagonal,
                                 normal=up, c_res=96), color=config.floor_colour, lighting=False)
    _look(plotter, lo, hi, config.azimuth_deg, config.elevation_deg, config.up)

    key = [(_label_name(v, names), segment_colour(v)) for v in ids]
    if joint_list:
        key.append(("joint", config.joint_colour))
    frames = []
    for f in range(F):  # one rendered picture per frame
        for actor, s, before in actors:
            actor.user_matrix = T[s, f] @ before
        plotter.render()
        picture = np.asarray(plotter.screenshot(return_img=True))[..., :3]
        frames.append(_annotate(picture, [f"frame {f} of {F - 1}"], key, font_size=config.font_size))
    plotter.close()
    path = Path(path)
    _write_gif(path, frames, config)
    return path


def _write_gif(path: Path, frames: list[np.ndarray], config: AnimationConfig) -> None:
    from PIL import Image

    if not 2 <= config.gif_colours <= 256:
        raise ShapeError(f"gif_colours: expected 2..256, got {config.gif_colours}")
    pictures = [Image.fromarray(f) for f in frames]
    # one palette from a strip of all frames, so that no frame's colours drift
    strip = Image.fromarray(np.concatenate([f[::4, ::4] for f in frames], axis=0))
    palette = strip.quantize(colors=config.gif_colours, method=Image.Quantize.MEDIANCUT)
    indexed = [p.quantize(palette=palette, dither=Image.Dither.NONE) for p in pictures]
    indexed[0].save(path, format="GIF", save_all=True, append_images=indexed[1:], duration=config.frame_ms,
                    loop=0, optimize=False)


def _swept_bounds(meshes, ids, motions: RigidMotion) -> tuple[np.ndarray, np.ndarray]:
    """World box (3,), (3,) holding every mesh at every frame (inf, -inf when there is nothing)."""
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for s, sid in enumerate(ids):  # S segments; each moves all its vertices through all F frames at once
        v = np.asarray(meshes[sid].vertices, dtype=np.float64)
        if len(v) == 0:
            continue
        moved = motions[s].to(device="cpu", dtype=torch.float64).apply(torch.from_numpy(v)[None])  # (F, n, 3)
        lo = np.minimum(lo, moved.amin((0, 1)).numpy())
        hi = np.maximum(hi, moved.amax((0, 1)).numpy())
    return lo, hi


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

    labels: (X, Y, Z) int (FORMAT.md); every voxel with a label other than -1 is splatted
    as a square of side ``footprint_scale * voxel_size * fx / depth`` pixels around its
    projected centre; the front-most voxel wins each pixel. Pixels no voxel reaches get
    -1. (H, W) = ``cameras.image_size``; on the labels' device.
    """
    config = config or OverlayConfig()
    _check_labels(labels, grid)
    device = labels.device
    cameras = cameras.to(device=device)
    H, W = cameras.image_size
    C = len(cameras)
    occupied = labels != OUTSIDE
    ijk = occupied.nonzero()  # (V, 3)
    codes = labels[occupied].long() - AMBIGUOUS + 1  # > 0 for every label, so 0 can mean "none"
    centres = grid.index_to_world(ijk.to(torch.float32))  # (V, 3)
    out = torch.zeros(C, H * W, dtype=torch.long, device=device)
    if ijk.shape[0] == 0:
        return out.reshape(C, H, W) - 1
    res = cameras.resolution_tensor()
    for c in range(C):  # C cameras; every voxel of one camera is splatted at once, chunked
        uv, depth = cameras.select([c]).project(centres)  # (1, V, 2), (1, V)
        uv, depth = uv[0], depth[0]
        focal = cameras.K[c, [0, 1], [0, 1]].abs().max()
        half = (0.5 * config.footprint_scale * grid.voxel_size * focal / depth.clamp_min(1e-9))
        half = half.clamp(max=config.max_footprint_px)
        front = depth > 0
        reach = int(math.ceil(float(half[front].max()))) if bool(front.any()) else 0
        offsets = torch.arange(-reach, reach + 1, device=device)
        offsets = torch.stack(torch.meshgrid(offsets, offsets, indexing="ij"), -1).reshape(-1, 2)  # (O, 2)
        width, height = int(res[c, 0]), int(res[c, 1])
        step = max(1, config.chunk_bytes // (offsets.shape[0] * 40))  # ~40 bytes per splat across the temporaries
        zbuf = torch.full((H * W,), torch.inf, device=device, dtype=depth.dtype)
        for phase in ("depth", "label"):
            for start in range(0, uv.shape[0], step):
                sl = slice(start, start + step)
                pix, keep = _splat(uv[sl], half[sl], front[sl], offsets, width, height)
                flat = (pix[..., 1] * W + pix[..., 0])[keep]  # (M,)
                d = depth[sl, None].expand_as(keep)[keep]
                if phase == "depth":
                    zbuf.scatter_reduce_(0, flat, d, reduce="amin")
                else:
                    win = d <= zbuf[flat]
                    lab = codes[sl, None].expand_as(keep)[keep]
                    # max over exact depth ties keeps the picture deterministic
                    out[c].scatter_reduce_(0, flat[win], lab[win], reduce="amax")
    out = out.reshape(C, H, W)
    return torch.where(out > 0, out - 1 + AMBIGUOUS, torch.full_like(out, OUTSIDE))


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


def _annotate(picture: np.ndarray, lines: list[str], key: list[tuple[str, str]], *, font_size: int) -> np.ndarray:
    """Text ``lines`` at the top left and a colour key of (text, colour) at the top right of an RGB picture."""
    from PIL import Image, ImageDraw, ImageFont

    image = Image.fromarray(np.ascontiguousarray(picture))
    draw = ImageDraw.Draw(image)
    font = ImageFont.load_default(size=font_size)
    pad = max(3, font_size // 3)
    step = font_size + pad // 2 + 1
    for i, line in enumerate(lines):
        draw.text((pad, pad + i * step), line, fill=OUTLINE_COLOUR, font=font)
    if key:
        width = max(int(draw.textlength(text, font=font)) for text, _ in key)
        box = font_size - 2
        x0 = image.width - 2 * pad - box - pad - width
        draw.rounded_rectangle((x0 - pad, pad // 2, image.width - pad // 2, pad + len(key) * step + pad // 2),
                               radius=pad, fill="#ffffff", outline="#b0b0b0")
        for i, (text, colour) in enumerate(key):
            y = pad + i * step
            draw.rectangle((x0, y + 1, x0 + box, y + 1 + box), fill=colour, outline=OUTLINE_COLOUR)
            draw.text((x0 + box + pad, y), text, fill=OUTLINE_COLOUR, font=font)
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
    return f"segment {v}" + (f" ({name})" if name else "")


def _length(metres: float) -> str:
    return f"{metres * 100:g} cm" if metres >= 0.01 else f"{metres * 1000:g} mm"


def _look(plotter, lo, hi, azimuth_deg: float, elevation_deg: float, up, fill: float = VIEW_FILL) -> None:
    """Point the perspective camera at the box [lo, hi] from the oblique direction, the box's
    corners filling ``fill`` of the picture's height or width, whichever binds first."""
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
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    centre = (lo + hi) / 2
    corners = np.stack(np.meshgrid(*zip(lo, hi), indexing="ij"), -1).reshape(-1, 3) - centre  # (8, 3)
    camera = plotter.camera
    tan_v = math.tan(math.radians(camera.view_angle) / 2) * fill
    width, height = plotter.window_size
    tan_h = tan_v * width / height
    toward = corners @ back  # how far each corner stands out towards the eye
    distance = max(
        float((toward + np.abs(corners @ screen_up) / tan_v).max()),
        float((toward + np.abs(corners @ right) / tan_h).max()),
        1e-6,
    )
    plotter.camera_position = [tuple(centre + distance * back), tuple(centre), tuple(screen_up)]
    plotter.reset_camera_clipping_range()
