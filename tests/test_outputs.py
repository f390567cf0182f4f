"""Tests of torchseg.outputs: segment meshes, render.png, animation.gif, overlays and report.html."""

import html.parser
import math
import re

import numpy as np
import pytest
import torch
from PIL import Image

from torchseg.errors import ShapeError
from torchseg.grid import VoxelGrid
from torchseg.motion import RigidMotion, rotation_angle
from torchseg.outputs import (
    AMBIGUOUS_COLOUR,
    PALETTE,
    AnimationConfig,
    RenderConfig,
    label_colours,
    project_labels,
    render_animation,
    render_overlays,
    render_segments,
    segment_colour,
    segment_meshes,
    write_report,
)
from torchseg.outputs.render import OverlayConfig, hex_to_rgb
from torchseg.outputs.report import svg_line_plot
from torchseg.synthetic import make_scene


@pytest.fixture(scope="module")
def arm():
    """The arm scene, its grid, truth labels (-1 outside) and a labelling with ambiguous and unassigned voxels."""
    syn = make_scene("arm", "small")
    grid = syn.grid()
    truth = syn.truth.labels(grid)
    resolved = torch.where(truth > 0, truth, torch.full_like(truth, -1))
    labels = resolved.clone()
    centres = grid.centres()
    elbow = torch.tensor(syn.truth.joints[0]["center"])
    labels[((centres - elbow).norm(dim=-1) < 0.05) & (resolved > 0)] = -2
    labels[(centres[..., 0] > 0.2) & (centres[..., 2] > 0.5) & (resolved == 2)] = 0
    ids = list(range(1, len(syn.truth.segment_names) + 1))
    names = dict(zip(ids, syn.truth.segment_names, strict=True))
    return {"syn": syn, "grid": grid, "resolved": resolved, "labels": labels, "ids": ids, "names": names}


@pytest.fixture(scope="module")
def meshes(arm):
    return segment_meshes(arm["resolved"], arm["grid"], arm["ids"])


# palette ---------------------------------------------------------------------------------

def test_palette_is_fixed_and_distinct():
    assert segment_colour(1) == PALETTE[0] and segment_colour(len(PALETTE) + 1) == PALETTE[0]
    assert segment_colour(-2) == AMBIGUOUS_COLOUR
    assert len(set(PALETTE)) == len(PALETTE) and AMBIGUOUS_COLOUR not in PALETTE
    rgb = label_colours(torch.tensor([[1, 2], [-2, 0]]))
    assert rgb.shape == (2, 2, 3) and rgb.dtype == torch.uint8
    assert tuple(rgb[0, 1].tolist()) == hex_to_rgb(PALETTE[1])
    with pytest.raises(ShapeError):
        segment_colour(-3)


# meshes ----------------------------------------------------------------------------------

def test_segment_meshes_volume_bounds_watertight(arm, meshes):
    grid, resolved = arm["grid"], arm["resolved"]
    assert list(meshes) == arm["ids"]
    for sid, mesh in meshes.items():
        mask = resolved == sid
        voxel_volume = int(mask.sum()) * grid.voxel_size**3
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert abs(mesh.volume - voxel_volume) / voxel_volume < 0.15
        ijk = mask.nonzero().double()
        lo = grid.index_to_world(ijk.min(0).values) - grid.voxel_size / 2
        hi = grid.index_to_world(ijk.max(0).values) + grid.voxel_size / 2
        assert np.abs(mesh.bounds - np.stack([lo.numpy(), hi.numpy()])).max() < grid.voxel_size


def test_segment_meshes_unsmoothed_sit_on_the_voxel_lattice(arm):
    grid, resolved = arm["grid"], arm["resolved"]
    raw = segment_meshes(resolved, grid, arm["ids"], smooth=False)
    for sid, mesh in raw.items():
        ijk = (resolved == sid).nonzero().double()
        lo = grid.index_to_world(ijk.min(0).values) - grid.voxel_size / 2
        hi = grid.index_to_world(ijk.max(0).values) + grid.voxel_size / 2
        # level 0.5 of a 0/1 mask: flat faces exactly half a voxel from the outermost centres
        np.testing.assert_allclose(mesh.bounds, np.stack([lo.numpy(), hi.numpy()]), atol=1e-9)
        # every vertex halfway along a lattice edge: two integer voxel coordinates and one half-integer
        index = (mesh.vertices - np.asarray(grid.origin)) / grid.voxel_size
        frac = np.abs(index - np.round(index))
        assert np.all((np.isclose(frac, 0, atol=1e-6)).sum(1) == 2)
        assert np.all((np.isclose(frac, 0.5, atol=1e-6)).sum(1) == 1)
        assert mesh.is_watertight


def test_segment_meshes_single_voxel_is_an_octahedron(device):
    grid = VoxelGrid((1.0, -2.0, 0.5), 0.1, (3, 4, 5))
    labels = torch.full(grid.shape, -1, dtype=torch.int16, device=device)
    labels[1, 2, 3] = 7
    out = segment_meshes(labels, grid, [7, 3], smooth=False)
    mesh = out[7]
    assert len(mesh.vertices) == 6 and len(mesh.faces) == 8 and mesh.is_watertight
    assert mesh.volume == pytest.approx(0.1**3 / 6, rel=1e-6)  # vertices half a voxel out along each axis
    np.testing.assert_allclose(mesh.centroid, [1.1, -1.8, 0.8], atol=1e-9)
    assert len(out[3].vertices) == 0 and len(out[3].faces) == 0  # a segment without voxels


def test_segment_meshes_bad_inputs(arm):
    grid, resolved = arm["grid"], arm["resolved"]
    with pytest.raises(ShapeError, match="resolved"):
        segment_meshes(resolved[:-1], grid, [1])
    with pytest.raises(ShapeError, match="integer"):
        segment_meshes(resolved.float(), grid, [1])
    with pytest.raises(ShapeError, match="distinct"):
        segment_meshes(resolved, grid, [1, 1])
    with pytest.raises(ShapeError, match="distinct"):
        segment_meshes(resolved, grid, [0])


# render.png ------------------------------------------------------------------------------

def _colour_share(picture: np.ndarray, colour: str, threshold: float = 0.995) -> int:
    """Pixels whose colour has the direction of ``colour`` (shading scales brightness only), not white."""
    rgb = picture.reshape(-1, 3).astype(np.float64)
    ref = np.asarray(hex_to_rgb(colour), dtype=np.float64)
    cos = rgb @ ref / (np.linalg.norm(rgb, axis=1) * np.linalg.norm(ref) + 1e-9)
    return int(((cos > threshold) & (rgb.min(1) < 235) & (rgb.max(1) > 40)).sum())


def test_render_segments_shows_every_label(arm, tmp_path):
    config = RenderConfig(edge_min_px=math.inf)  # voxel outlines would pass for ambiguous grey
    path = render_segments(tmp_path / "render.png", arm["labels"], arm["grid"], names=arm["names"], config=config)
    picture = np.asarray(Image.open(path).convert("RGB"))
    assert picture.shape == (config.window_size[1], config.window_size[0], 3)
    view = picture[60:, : config.window_size[0] - 260]  # below the title, left of the colour key
    counts = {c: _colour_share(view, c) for c in (segment_colour(1), segment_colour(2), AMBIGUOUS_COLOUR)}
    assert all(n > 2000 for n in counts.values()), counts
    assert len(np.unique(view.reshape(-1, 3), axis=0)) > 50  # shaded, not flat or blank


def test_render_segments_empty_volume(tmp_path):
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.05, (4, 4, 4))
    config = RenderConfig(window_size=(320, 240))
    path = render_segments(tmp_path / "empty.png", torch.full(grid.shape, -1), grid, config=config)
    assert Image.open(path).size == (320, 240)
    with pytest.raises(ShapeError, match="labels"):
        render_segments(tmp_path / "bad.png", torch.full((4, 4, 3), -1), grid)
    with pytest.raises(ShapeError, match="-2, -1, 0"):
        render_segments(tmp_path / "bad.png", torch.full(grid.shape, -5), grid)


# animation.gif ---------------------------------------------------------------------------

def test_render_animation_moves_the_forearm(arm, meshes, tmp_path):
    syn = arm["syn"]
    F = syn.scene.frames
    joints = {"root": 1, "joints": [{"parent": j["parent"] + 1, "child": j["child"] + 1, "type": j["type"],
                                     "center": list(j["center"]), "axis": j["axis"]} for j in syn.truth.joints]}
    config = AnimationConfig()
    path = render_animation(tmp_path / "animation.gif", meshes, syn.truth.motions, joints, names=arm["names"],
                            config=config)
    assert path.stat().st_size < 2 * 2**20
    gif = Image.open(path)
    assert gif.n_frames == F and gif.size == config.window_size
    frames = []
    for f in range(F):
        gif.seek(f)
        frames.append(np.asarray(gif.convert("RGB"))[40:, :330])  # the 3-D view, without texts and key
    ys, xs = np.mgrid[: frames[0].shape[0], : frames[0].shape[1]]

    def centroid(picture, colour):
        rgb = picture.reshape(-1, 3).astype(float)
        ref = np.asarray(hex_to_rgb(colour), dtype=float)
        cos = rgb @ ref / (np.linalg.norm(rgb, axis=1) * np.linalg.norm(ref) + 1e-9)
        m = ((cos > 0.99) & (rgb.min(1) < 235)).reshape(picture.shape[:2])
        assert m.sum() > 200
        return np.array([xs[m].mean(), ys[m].mean()])

    upper = [centroid(frames[f], segment_colour(1)) for f in (0, F - 1)]
    fore = [centroid(frames[f], segment_colour(2)) for f in (0, F - 1)]
    # the elbow bends 95 degrees: the forearm swings far, the upper arm drifts a little
    assert np.linalg.norm(fore[1] - fore[0]) > 30
    assert np.linalg.norm(upper[1] - upper[0]) < np.linalg.norm(fore[1] - fore[0]) / 2
    joint_pixels = [((f.max(-1) < 70) & (f.astype(int).max(-1) - f.min(-1) < 12)).sum() for f in frames]
    assert min(joint_pixels) > 100  # the joint is drawn over the meshes in every frame


def test_render_animation_bad_inputs(arm, meshes, tmp_path):
    motions = arm["syn"].truth.motions
    with pytest.raises(ShapeError, match="motions"):
        render_animation(tmp_path / "a.gif", meshes, motions[:1])
    with pytest.raises(ShapeError, match="child"):
        render_animation(tmp_path / "a.gif", meshes, motions, [{"child": 9, "center": [0, 0, 0]}])
    empty = {k: type(m)() for k, m in meshes.items()}
    with pytest.raises(ShapeError, match="non-empty"):
        render_animation(tmp_path / "a.gif", empty, motions)


# overlays --------------------------------------------------------------------------------

def test_overlays_agree_with_the_silhouettes(arm, tmp_path):
    syn = arm["syn"]
    cameras = syn.scene.cameras
    lo, hi = syn.scene.bounds
    # the preset's 2 cm voxels are a quarter of the arm's width: 1 cm keeps the voxel outline close
    fine = VoxelGrid.from_bounds(lo, hi, 0.01)
    truth = syn.truth.labels(fine)
    resolved = torch.where(truth > 0, truth, torch.full_like(truth, -1))
    sil = syn.scene.silhouettes[syn.scene.reference_frame]
    written = render_overlays(tmp_path, cameras, sil, resolved, fine)
    assert sorted(written) == sorted(cameras.names)
    for c, name in enumerate(cameras.names):
        assert written[name] == tmp_path / "overlays" / f"{name}.png"
        assert Image.open(written[name]).size == cameras.resolution[c]
    projected = project_labels(cameras, resolved, fine)
    labelled = projected != -1
    both = int((labelled & sil).sum())
    assert both / int(labelled.sum()) >= 0.95
    assert both / int(sil.sum()) >= 0.90
    assert set(torch.unique(projected).tolist()) == {-1, 1, 2}
    # the pictures show the labels: a pixel labelled 1 away from the key has segment 1's blend
    picture = np.asarray(Image.open(written[cameras.names[2]]).convert("RGB")).astype(int)
    inner = labelled[2] & (torch.nn.functional.avg_pool2d(sil[2][None, None].float(), 3, 1, 1)[0, 0] == 1)
    v, u = (inner & (projected[2] == 1)).nonzero()[0].tolist()
    alpha = OverlayConfig().label_alpha
    expected = alpha * np.array(hex_to_rgb(segment_colour(1))) + (1 - alpha) * np.array(hex_to_rgb("#cfcfcf"))
    assert np.abs(picture[v, u] - expected).max() <= 1


def _slow_project(cameras, labels, grid, config, px_tol=1e-3, depth_tol=1e-5):
    """Reference z-buffer: a Python loop over voxels and pixels of each camera, in float64.

    Also returns where the answer is a near-tie (C, H, W) bool, which the fast float32 path may
    settle either way: a footprint edge or a pixel rounding within ``px_tol`` pixels, or two
    labels in front within ``depth_tol`` relative depth (the fast key quantises depths); a seam
    filled from such a pixel is one too.
    """
    H, W = cameras.image_size
    out = np.full((len(cameras), H, W), -1)
    tie = np.zeros((len(cameras), H, W), dtype=bool)
    for c in range(len(cameras)):
        w, h = cameras.resolution[c]
        f = float(cameras.K[c, [0, 1], [0, 1]].abs().max())
        sure = {}  # pixel -> [(depth, code)] of the voxels that surely cover it
        maybe = {}  # pixel -> [(depth, code)] of those on the edge of covering it
        for i, j, k in labels.ne(-1).nonzero().tolist():
            near = [(i + d * (a == 0), j + d * (a == 1), k + d * (a == 2)) for a in range(3) for d in (-1, 1)]
            inside = all(0 <= p < n for q in near for p, n in zip(q, labels.shape, strict=True))
            if inside and all(labels[q] != -1 for q in near):
                continue  # enclosed: never in front
            X = grid.index_to_world(torch.tensor([[i, j, k]], dtype=torch.float64))
            uv, depth = cameras.to(dtype=torch.float64).select([c]).project(X)
            u, v, d = float(uv[0, 0, 0]), float(uv[0, 0, 1]), float(depth[0, 0])
            if d <= 0:
                continue
            half = min(0.5 * config.footprint_scale * grid.voxel_size * f / d, config.max_footprint_px)
            code = int(labels[i, j, k]) + 2
            rounding = min(abs(abs(u - math.floor(u)) - 0.5), abs(abs(v - math.floor(v)) - 0.5)) < px_tol
            for y in range(h):
                for x in range(w):
                    gap = max(abs(x - u), abs(y - v))
                    own = x == round(u) and y == round(v)
                    edge = abs(gap - half) < px_tol or (rounding and gap < 1.5)
                    if edge:
                        maybe.setdefault((y, x), []).append((d, code))
                    elif gap <= half or own:
                        sure.setdefault((y, x), []).append((d, code))
        best = np.full((h, w, 2), np.inf)
        for (y, x), cands in sure.items():
            best[y, x] = min(cands)
            rivals = [d for d, code in cands if code != best[y, x, 1]]
            tie[c, y, x] = any(d <= best[y, x, 0] * (1 + depth_tol) for d in rivals)
        for (y, x), cands in maybe.items():
            tie[c, y, x] |= any(d <= best[y, x, 0] * (1 + depth_tol) for d, _ in cands)
        for _ in range(2):  # seams: an empty pixel between two set ones takes the front-most of them
            old, old_tie = best.copy(), tie[c, :h, :w].copy()
            for y in range(h):
                for x in range(w):
                    if np.isfinite(old[y, x, 0]):
                        continue
                    pairs = [((y, x - 1), (y, x + 1)), ((y - 1, x), (y + 1, x))]
                    for a, b in pairs:
                        if all(0 <= p[0] < h and 0 <= p[1] < w for p in (a, b)):
                            tie[c, y, x] |= old_tie[a] or old_tie[b]
                            if all(np.isfinite(old[p][0]) for p in (a, b)):
                                best[y, x] = min(tuple(best[y, x]), tuple(old[a]), tuple(old[b]))
        set_ = np.isfinite(best[..., 0])
        out[c, :h, :w][set_] = best[set_][:, 1].astype(int) - 2
    return out, tie


def test_project_labels_matches_a_slow_z_buffer(arm, device):
    cameras = arm["syn"].scene.cameras.select([0, 3])
    # a tiny picture and a few big voxels in front of the cameras, depths overlapping
    K = cameras.K.clone()
    K[:, :2] /= 10
    small = type(cameras)(cameras.names, K, cameras.R, cameras.t, cameras.dist, ((32, 24), (32, 24)))
    grid = VoxelGrid((-0.2, -0.2, 0.3), 0.1, (5, 5, 4))
    gen = torch.Generator().manual_seed(0)
    labels = torch.randint(1, 4, grid.shape, generator=gen)
    labels[torch.rand(grid.shape, generator=gen) < 0.15] = -2
    labels[torch.rand(grid.shape, generator=gen) < 0.1] = 0
    labels[torch.rand(grid.shape, generator=gen) < 0.1] = -1
    config = OverlayConfig()
    fast = project_labels(small, labels.to(device), grid, config).cpu().numpy()
    slow, tie = _slow_project(small, labels, grid, config)
    assert tie.mean() < 0.05 and (slow[~tie] != -1).mean() > 0.1  # most of the picture is compared
    np.testing.assert_array_equal(fast[~tie], slow[~tie])
    # chunking does not change the answer
    tiny = OverlayConfig(chunk_bytes=1)
    np.testing.assert_array_equal(project_labels(small, labels.to(device), grid, tiny).cpu().numpy(), fast)


def test_project_labels_empty_and_bad_inputs(arm, tmp_path):
    cameras = arm["syn"].scene.cameras
    grid = arm["grid"]
    empty = project_labels(cameras, torch.full(grid.shape, -1), grid)
    assert empty.shape == (len(cameras), *cameras.image_size) and bool((empty == -1).all())
    sil = arm["syn"].scene.silhouettes[0]
    with pytest.raises(ShapeError, match="silhouettes_ref"):
        render_overlays(tmp_path, cameras, sil[:2], arm["resolved"], grid)
    with pytest.raises(ShapeError, match="bool"):
        render_overlays(tmp_path, cameras, sil.float(), arm["resolved"], grid)


# report.html -----------------------------------------------------------------------------

class _Page(html.parser.HTMLParser):
    """Collects tags and checks that every non-void element is closed in order."""

    VOID = {"meta", "img", "br", "hr", "link", "input", "line", "circle", "polyline"}

    def __init__(self):
        super().__init__()
        self.stack, self.tags, self.errors = [], [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))
        if tag not in self.VOID:
            self.stack.append(tag)

    def handle_startendtag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))

    def handle_endtag(self, tag):
        if tag in self.VOID:
            return
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"</{tag}> closes {self.stack[-1:]}")
        else:
            self.stack.pop()


def _report(arm, tmp_path, **overrides):
    syn = arm["syn"]
    history = [{"frame": f, "ambiguous_voxels": int(300 * 0.7**f + 20), "unassigned_voxels": 5 + f,
                "segments": 2, "seconds": 0.1 * f} for f in range(1, syn.scene.frames)]
    images = {"segmented volume": "render.png", "animation": "animation.gif",
              **{n: f"overlays/{n}.png" for n in syn.scene.cameras.names}}
    joints = {"root": 1, "joints": [{"parent": 1, "child": 2, "type": "hinge", "center": [0.01, -0.05, 0.5],
                                     "axis": [0.0, 0.0, 1.0], "residual_mm": 1.25}]}
    args = dict(summary={"frames": syn.scene.frames, "hull_voxels": 348, "voxel_size_m": 0.02},
                history=history, motions=syn.truth.motions, segment_ids=arm["ids"],
                timings={"visual_hull": 1.5, "motion": 4.0, "segmentation": 2.5}, images=images, joints=joints,
                accuracy={"segment_iou": {"1": 0.93, "2": 0.91}, "joint_error_mm": 3.5}, names=arm["names"])
    args.update(overrides)
    return write_report(tmp_path / "report.html", **args), args


def test_report_is_complete_self_contained_html(arm, tmp_path):
    path, args = _report(arm, tmp_path)
    text = path.read_text()
    page = _Page()
    page.feed(text)
    page.close()
    assert not page.errors and page.stack == []
    tags = [t for t, _ in page.tags]
    assert tags.count("svg") == 3  # ambiguous curve, rotation, translation
    srcs = [a["src"] for t, a in page.tags if t == "img"]
    assert srcs == list(args["images"].values())
    assert not re.search(r"(src|href)=\"(https?:)?//", text) and "http" not in text  # nothing fetched
    # the ambiguous curve: one vertex per history row, falling as the values fall (SVG y grows downwards)
    curve = next(a["points"] for t, a in page.tags if t == "polyline" and a.get("stroke") == AMBIGUOUS_COLOUR)
    ys = [float(p.split(",")[1]) for p in curve.split()]
    assert len(ys) == len(args["history"]) and all(b > a for a, b in zip(ys, ys[1:], strict=False))
    # the rotation plot carries each segment's angle in every frame
    angle = torch.rad2deg(rotation_angle(args["motions"].R[1, -1].double())).item()
    assert f"2 forearm: {angle:.4g} at {arm['syn'].scene.frames - 1}" in text
    for needle in ("visual hull", "4.000", "8.000", "hinge", "0.010, -0.050, 0.500", "1.25", "segment iou",
                   "joint error mm", "t1", "t10", "348"):
        assert needle in text, needle


def test_report_bad_inputs(arm, tmp_path):
    with pytest.raises(ShapeError, match="history"):
        _report(arm, tmp_path, history=[{"frame": 1, "ambiguous_voxels": 3}])
    with pytest.raises(ShapeError, match="motions"):
        _report(arm, tmp_path, segment_ids=[1])
    with pytest.raises(ShapeError, match="centroids"):
        _report(arm, tmp_path, centroids=torch.zeros(3, 3))


def test_report_without_optional_parts(arm, tmp_path):
    motions = RigidMotion.identity(1, 3)
    path, _ = _report(arm, tmp_path, history=[], motions=motions, segment_ids=[1], timings={}, images={},
                      joints=None, accuracy=None, centroids=torch.zeros(1, 3))
    page = _Page()
    page.feed(path.read_text())
    assert not page.errors and "No joint was found" in path.read_text()


def test_svg_line_plot_maps_values_linearly():
    svg = svg_line_plot([{"name": "a", "x": [0, 1, 2, 3], "y": [0.0, 10.0, math.nan, 30.0], "colour": "#123456"}],
                        title="t", x_label="x", y_label="y", width=300, height=200)
    runs = re.findall(r'<polyline points="([^"]+)" fill="none" stroke="#123456"', svg)
    assert len(runs) == 2  # the NaN breaks the line
    (x0, y0), (x1, y1) = [tuple(map(float, p.split(","))) for p in runs[0].split()]
    (x3, y3), = [tuple(map(float, p.split(","))) for p in runs[1].split()]
    assert x3 - x0 == pytest.approx(3 * (x1 - x0), abs=0.15)
    assert y0 - y3 == pytest.approx(3 * (y0 - y1), abs=0.15)
