"""Scene folders: FORMAT.md and AMA-style reading, atomic writing, and every malformed input."""

from __future__ import annotations

import json
import math
import shutil
import uuid
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from torchseg.cameras import Cameras, look_at
from torchseg.errors import SceneError, ShapeError
from torchseg.grid import VoxelGrid
from torchseg.scene import Scene, read_scene, write_scene

RESOLUTION = ((16, 12), (16, 12), (12, 10))  # (width, height); the third camera is smaller
NAMES = ("cam00", "cam01", "cam02")


# scenes built by hand ---------------------------------------------------------------

def make_cameras(dist_length: int = 0, dtype=torch.float32) -> Cameras:
    eyes = torch.tensor([[2.0, 0.3, 1.0], [-0.4, 2.0, 1.2], [0.2, -2.0, 0.8]], dtype=torch.float64)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    R, t = look_at(eyes, torch.zeros(3, 3, dtype=torch.float64), up)
    K = torch.tensor([[[18.0, 0.0, 7.5], [0.0, 19.0, 5.5], [0.0, 0.0, 1.0]],
                      [[17.0, 0.1, 7.0], [0.0, 17.5, 6.0], [0.0, 0.0, 1.0]],
                      [[14.0, 0.0, 5.5], [0.0, 14.0, 4.5], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    dist = torch.zeros(3, max(dist_length, 5), dtype=torch.float64)
    if dist_length:
        dist = torch.linspace(-0.05, 0.04, 3 * dist_length, dtype=torch.float64).reshape(3, dist_length)
    return Cameras(NAMES, K, R, t, dist, RESOLUTION).to(dtype=dtype)


def make_scene(frames: int = 3, n_points: int = 11, seed: int = 0, points3d: bool = False,
               bounds=None, dist_length: int = 0, names=NAMES, dtype=torch.float32) -> Scene:
    """Random silhouettes (False beyond each camera's image) and a random visibility pattern."""
    g = torch.Generator().manual_seed(seed)
    cameras = make_cameras(dist_length, dtype)
    cameras = Cameras(names, cameras.K, cameras.R, cameras.t, cameras.dist, cameras.resolution)
    C = len(names)
    sil = torch.rand(frames, C, 12, 16, generator=g) > 0.5
    for c, (w, h) in enumerate(RESOLUTION):
        sil[:, c, h:] = False
        sil[:, c, :, w:] = False
    visible = torch.rand(frames, C, n_points, generator=g) > 0.4
    visible[0, 0] = True  # every point seen somewhere, so that it has a row to be read back from
    uv = torch.rand(frames, C, n_points, 2, generator=g) * 12
    uv[~visible] = math.nan
    xyz = None
    if points3d:
        xyz = torch.rand(frames, n_points, 3, generator=g) - 0.5
        xyz[torch.rand(frames, n_points, generator=g) > 0.7] = math.nan
    ids = tuple(f"p{i}" for i in range(n_points))  # p0..p10: natural order differs from string order
    return Scene("tiny", frames, 1, cameras, sil, ids, uv, visible, xyz, bounds)


class Raw:
    """A FORMAT.md folder written field by field (independently of ``write_scene``) so a test
    can break one thing at a time."""

    def __init__(self, scene: Scene):
        c = scene.cameras.to(dtype=torch.float64)
        self.scene_json = {"name": scene.name, "frames": scene.frames,
                           "reference_frame": scene.reference_frame}
        self.cameras = [
            {"name": n, "resolution": list(r), "K": K, "distCoef": d, "R": R, "t": [[v] for v in t]}
            for n, r, K, d, R, t in zip(c.names, c.resolution, c.K.tolist(), c.dist.tolist(), c.R.tolist(),
                                        c.t.tolist(), strict=True)
        ]
        self.images = {}  # relative path -> PIL image
        for f in range(scene.frames):
            for ci, (name, (w, h)) in enumerate(zip(c.names, c.resolution, strict=True)):
                mask = scene.silhouettes[f, ci, :h, :w].numpy().astype(np.uint8) * 255
                self.images[f"silhouettes/{name}/{f:06d}.png"] = Image.fromarray(mask, mode="L")
        lines = ["frame,camera,point,u,v"]
        for f in range(scene.frames):
            for ci, name in enumerate(c.names):
                for n, pid in enumerate(scene.point_ids):
                    if scene.visible[f, ci, n]:
                        u, v = scene.uv[f, ci, n].double().tolist()
                        lines.append(f"{f},{name},{pid},{u!r},{v!r}")
        self.files = {"observations.csv": "\n".join(lines) + "\n"}  # relative path -> text or bytes

    def write(self, root: Path) -> Path:
        root.mkdir(parents=True)
        if self.scene_json is not None:
            (root / "scene.json").write_text(json.dumps(self.scene_json))
        if self.cameras is not None:
            (root / "calibration.json").write_text(json.dumps({"cameras": self.cameras}))
        for rel, image in self.images.items():
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            image.save(root / rel)
        for rel, content in self.files.items():
            if content is not None:
                (root / rel).parent.mkdir(parents=True, exist_ok=True)
                data = content.encode() if isinstance(content, str) else content
                (root / rel).write_bytes(data)
        return root


def tiny_raw() -> Raw:
    return Raw(make_scene(frames=2, n_points=4))


def assert_scenes_equal(a: Scene, b: Scene, atol: float = 1e-6, names: bool = True) -> None:
    assert (a.name, a.frames, a.reference_frame, a.bounds) == (b.name, b.frames, b.reference_frame, b.bounds)
    if names:
        assert a.cameras.names == b.cameras.names
    assert a.cameras.resolution == b.cameras.resolution
    for key in ("K", "R", "t", "dist"):
        x, y = getattr(a.cameras, key).cpu(), getattr(b.cameras, key).cpu()
        assert x.shape == y.shape, key
        torch.testing.assert_close(x, y, atol=atol, rtol=0, msg=key)
    assert torch.equal(a.silhouettes.cpu(), b.silhouettes.cpu())
    assert a.point_ids == b.point_ids
    assert torch.equal(a.visible.cpu(), b.visible.cpu())
    torch.testing.assert_close(a.uv.cpu(), b.uv.cpu(), atol=0, rtol=0, equal_nan=True)
    assert (a.points3d is None) == (b.points3d is None)
    if a.points3d is not None:
        torch.testing.assert_close(a.points3d.cpu(), b.points3d.cpu(), atol=0, rtol=0, equal_nan=True)


def snapshot(root: Path) -> dict:
    return {p.relative_to(root): (p.is_dir(), p.stat().st_size, p.stat().st_mtime_ns)
            for p in root.rglob("*")}


# round trips ------------------------------------------------------------------------

def test_write_read_round_trip(tmp_path, device):
    scene = make_scene()
    write_scene(scene, tmp_path / "s")
    back = read_scene(tmp_path / "s", device=device)
    assert back.device.type == device.type and back.cameras.device.type == device.type
    assert back.path == tmp_path / "s"
    assert_scenes_equal(scene, back)
    assert back.uv.dtype == torch.float32 and back.silhouettes.dtype == torch.bool


def test_round_trip_with_points3d_bounds_and_distortion(tmp_path):
    scene = make_scene(points3d=True, bounds=((-0.5, -0.4, 0.0), (0.5, 0.4, 1.25)), dist_length=8)
    write_scene(scene, tmp_path / "s")
    back = read_scene(tmp_path / "s")
    assert_scenes_equal(scene, back)
    assert back.cameras.dist.shape == (3, 8) and back.cameras.has_distortion


def test_round_trip_float64(tmp_path):
    scene = make_scene(dist_length=5)
    cams = scene.cameras.to(dtype=torch.float64)
    K = cams.K.clone()
    K[:, :2, 2] += 1 / 3  # values float32 cannot hold
    cams = Cameras(cams.names, K, cams.R, cams.t + 1e-12, cams.dist, cams.resolution)
    scene = Scene(scene.name, scene.frames, 0, cams, scene.silhouettes, scene.point_ids,
                  scene.uv.double() + 1e-12, scene.visible)
    write_scene(scene, tmp_path / "s")
    back = read_scene(tmp_path / "s", dtype=torch.float64)
    assert_scenes_equal(scene, back, atol=0)


def test_hand_written_folder_reads_as_the_scene(tmp_path):
    scene = make_scene(frames=2)
    back = read_scene(Raw(scene).write(tmp_path / "s"))
    assert_scenes_equal(scene, back)


def test_observation_pattern_and_natural_sort(tmp_path):
    raw = tiny_raw()
    raw.files["observations.csv"] = ("frame,camera,point,u,v\n"
                                     "1,cam01,p10,1.5,2.5\n"
                                     "0,cam00,p2,3.0,4.0\n"
                                     "\n"
                                     "0,cam02,p1,5.25,6.75\n")
    raw.files["points3d.csv"] = "frame,point,x,y,z\n1,p3,0.1,0.2,0.3\n0,p2,-1,0,1e-3\n"
    s = read_scene(raw.write(tmp_path / "s"))
    assert s.point_ids == ("p1", "p2", "p3", "p10")
    expected = torch.full((2, 3, 4, 2), math.nan)
    expected[1, 1, 3] = torch.tensor([1.5, 2.5])
    expected[0, 0, 1] = torch.tensor([3.0, 4.0])
    expected[0, 2, 0] = torch.tensor([5.25, 6.75])
    torch.testing.assert_close(s.uv, expected, equal_nan=True, atol=0, rtol=0)
    assert torch.equal(s.visible, ~expected.isnan().any(-1))
    assert int(s.visible.sum()) == 3
    p3 = torch.full((2, 4, 3), math.nan)
    p3[1, 2] = torch.tensor([0.1, 0.2, 0.3])
    p3[0, 1] = torch.tensor([-1.0, 0.0, 1e-3])
    torch.testing.assert_close(s.points3d, p3, equal_nan=True, atol=0, rtol=0)


def test_header_only_observations_give_no_points(tmp_path):
    raw = tiny_raw()
    raw.files["observations.csv"] = "frame,camera,point,u,v\n"
    s = read_scene(raw.write(tmp_path / "s"))
    assert s.point_ids == ()
    assert s.uv.shape == (2, 3, 0, 2) and s.visible.shape == (2, 3, 0) and s.points3d is None


def test_points3d_only(tmp_path):
    raw = tiny_raw()
    raw.files["observations.csv"] = None
    raw.files["points3d.csv"] = "frame,point,x,y,z\n0,a,1,2,3\n"
    s = read_scene(raw.write(tmp_path / "s"))
    assert s.point_ids == ("a",)
    assert not s.visible.any() and s.uv.isnan().all()
    assert s.points3d[0, 0].tolist() == [1.0, 2.0, 3.0] and s.points3d[1].isnan().all()


def test_columns_in_any_order_and_extra_columns(tmp_path):
    raw = tiny_raw()
    raw.files["observations.csv"] = "point,v,u,camera,frame,note\n p0 ,2.0,1.0,cam01,1,x\n"
    s = read_scene(raw.write(tmp_path / "s"))
    assert s.uv[1, 1, 0].tolist() == [1.0, 2.0] and int(s.visible.sum()) == 1


def test_scene_json_defaults(tmp_path):
    raw = tiny_raw()
    raw.scene_json = {"frames": 2}
    s = read_scene(raw.write(tmp_path / "myscene"))
    assert (s.name, s.reference_frame, s.bounds) == ("myscene", 0, None)


# cameras ----------------------------------------------------------------------------

def test_projection_only_camera_decomposes_to_the_original(tmp_path):
    scene = make_scene(frames=2, dtype=torch.float64)
    raw = Raw(scene)
    c = scene.cameras
    P = c.projection_matrices()
    raw.cameras[1] = {"name": "cam01", "resolution": [16, 12], "P": (P[1] * -2.5).tolist()}  # any scale
    raw.cameras[2] = {"name": "cam02", "resolution": [12, 10], "P": (P[2] * 1e-3).tolist(),
                      "distCoef": [0.01, -0.02, 0.0, 0.0, 0.003]}
    s = read_scene(raw.write(tmp_path / "s"), dtype=torch.float64)
    torch.testing.assert_close(s.cameras.K, c.K, atol=1e-9, rtol=0)
    torch.testing.assert_close(s.cameras.R, c.R, atol=1e-9, rtol=0)
    torch.testing.assert_close(s.cameras.t, c.t, atol=1e-9, rtol=0)
    assert s.cameras.dist[2].tolist() == [0.01, -0.02, 0.0, 0.0, 0.003]
    assert s.cameras.dist[:2].abs().max() == 0


def test_distortion_lengths_pad_to_the_longest(tmp_path):
    raw = tiny_raw()
    raw.cameras[0]["distCoef"] = [0.1, -0.2, 0.003, 0.004]
    raw.cameras[1]["distCoef"] = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8]
    del raw.cameras[2]["distCoef"]
    s = read_scene(raw.write(tmp_path / "s"), dtype=torch.float64)
    expected = torch.tensor([[0.1, -0.2, 0.003, 0.004, 0, 0, 0, 0], [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8],
                             [0.0] * 8], dtype=torch.float64)
    assert torch.equal(s.cameras.dist, expected)
    write_scene(s, tmp_path / "again")
    assert torch.equal(read_scene(tmp_path / "again", dtype=torch.float64).cameras.dist, expected)


def test_flat_translation_and_row_distortion(tmp_path):
    raw = tiny_raw()
    t = [v[0] for v in raw.cameras[0]["t"]]
    raw.cameras[0]["t"] = t
    raw.cameras[0]["distCoef"] = [[0.1, 0.0, 0.0, 0.0, 0.0]]
    s = read_scene(raw.write(tmp_path / "s"), dtype=torch.float64)
    assert s.cameras.t[0].tolist() == t and s.cameras.dist[0, 0] == 0.1


# silhouettes ------------------------------------------------------------------------

def test_smaller_camera_is_padded_with_false(tmp_path):
    raw = tiny_raw()
    raw.images["silhouettes/cam02/000001.png"] = Image.new("L", (12, 10), 255)  # all object
    s = read_scene(raw.write(tmp_path / "s"))
    assert s.silhouettes.shape == (2, 3, 12, 16)
    assert s.silhouettes[1, 2, :10, :12].all()
    assert not s.silhouettes[1, 2, 10:].any() and not s.silhouettes[1, 2, :, 12:].any()


def test_rgb_png_is_converted_to_grey(tmp_path):
    raw = tiny_raw()
    rgb = np.zeros((12, 16, 3), np.uint8)
    rgb[:, :4] = (255, 255, 0)  # grey 226: object
    rgb[:, 4:8] = (200, 100, 50)  # grey 124: background although red alone is >= 128
    rgb[:, 8:12] = (0, 0, 255)  # grey 29: background
    rgb[:, 12:] = (130, 130, 130)  # grey 130: object
    raw.images["silhouettes/cam00/000000.png"] = Image.fromarray(rgb, mode="RGB")
    s = read_scene(raw.write(tmp_path / "s"))
    expected = torch.zeros(12, 16, dtype=torch.bool)
    expected[:, :4] = True
    expected[:, 12:] = True
    assert torch.equal(s.silhouettes[0, 0], expected)


@pytest.mark.parametrize("mode", ["RGBA", "LA"])
def test_alpha_channel_is_the_mask(tmp_path, mode):
    raw = tiny_raw()
    alpha = np.zeros((12, 16), np.uint8)
    alpha[2:9, 3:11] = 200
    alpha[0, 0] = 128  # the threshold itself is object
    alpha[0, 1] = 127
    colour = np.full((12, 16, len(mode) - 1), 0, np.uint8)  # black everywhere: grey would say background
    image = Image.fromarray(np.dstack([colour, alpha]).squeeze(), mode=mode)
    raw.images["silhouettes/cam01/000001.png"] = image
    s = read_scene(raw.write(tmp_path / "s"))
    assert torch.equal(s.silhouettes[1, 1], torch.from_numpy(alpha >= 128))


def test_one_bit_and_palette_pngs(tmp_path):
    raw = tiny_raw()
    mask = np.zeros((12, 16), bool)
    mask[3:7, 2:14] = True
    raw.images["silhouettes/cam00/000001.png"] = Image.fromarray(mask)  # mode "1"
    raw.images["silhouettes/cam01/000000.png"] = Image.fromarray(mask.astype(np.uint8) * 255).convert("P")
    s = read_scene(raw.write(tmp_path / "s"))
    assert torch.equal(s.silhouettes[1, 0], torch.from_numpy(mask))
    assert torch.equal(s.silhouettes[0, 1], torch.from_numpy(mask))


# AMA-style layout -------------------------------------------------------------------

def write_ama(scene: Scene, root: Path, first: int = 1, scene_json: dict | None = None) -> Path:
    """The scene as AMA files: Camera{c}.Pmat.cal from 1, Silhouette{c}_{f:04d}.png from ``first``."""
    (root / "calibration").mkdir(parents=True)
    (root / "silhouettes").mkdir()
    P = scene.cameras.to(dtype=torch.float64).projection_matrices()
    for ci in range(len(scene.cameras)):
        text = "\n".join(" ".join(f"{v!r}" for v in row) for row in (P[ci] * 0.37).tolist())
        (root / "calibration" / f"Camera{ci + 1}.Pmat.cal").write_text(text + "\n")
        w, h = scene.cameras.resolution[ci]
        for f in range(scene.frames):
            mask = scene.silhouettes[f, ci, :h, :w].numpy().astype(np.uint8) * 255
            Image.fromarray(mask).save(root / "silhouettes" / f"Silhouette{ci + 1}_{f + first:04d}.png")
    lines = ["frame,camera,point,u,v"]
    for f, ci, n in scene.visible.nonzero().tolist():
        u, v = scene.uv[f, ci, n].double().tolist()
        lines.append(f"{f},Camera{ci + 1},{scene.point_ids[n]},{u!r},{v!r}")
    (root / "observations.csv").write_text("\n".join(lines) + "\n")
    if scene_json is not None:
        (root / "scene.json").write_text(json.dumps(scene_json))
    return root


def ama_scene(**kw) -> Scene:
    s = make_scene(names=("Camera1", "Camera2", "Camera3"), **kw)
    return Scene("ama", s.frames, 0, s.cameras, s.silhouettes, s.point_ids, s.uv,
                 s.visible)


def test_ama_layout_equals_the_same_scene_in_format_layout(tmp_path):
    scene = ama_scene()
    write_scene(scene, tmp_path / "ama")  # FORMAT.md copy, folder named like the AMA one for the name
    fmt = read_scene(tmp_path / "ama")
    ama = read_scene(write_ama(scene, tmp_path / "x" / "ama", first=1))
    assert ama.cameras.names == ("Camera1", "Camera2", "Camera3")
    assert ama.frames == 3 and ama.cameras.resolution == RESOLUTION
    assert_scenes_equal(fmt, ama, atol=2e-5)


def test_ama_zero_based_numbering_and_scene_json(tmp_path):
    scene = ama_scene(frames=2)
    s = read_scene(write_ama(scene, tmp_path / "a", first=0, scene_json={"reference_frame": 1, "name": "z"}))
    assert (s.frames, s.reference_frame, s.name) == (2, 1, "z")
    assert torch.equal(s.silhouettes, scene.silhouettes)
    torch.testing.assert_close(s.uv, scene.uv, equal_nan=True, atol=0, rtol=0)


def test_ama_without_observations(tmp_path):
    root = write_ama(ama_scene(frames=2), tmp_path / "a")
    (root / "observations.csv").unlink()
    s = read_scene(root)
    assert s.point_ids == () and s.uv.shape == (2, 3, 0, 2)


def test_ama_frames_beyond_scene_json(tmp_path):
    root = write_ama(ama_scene(frames=3), tmp_path / "a", scene_json={"frames": 2})
    with pytest.raises(SceneError) as e:
        read_scene(root)
    assert_names(e, "scene.json", "frames", "Silhouette1_0003.png")


def test_ama_missing_image(tmp_path):
    root = write_ama(ama_scene(frames=3), tmp_path / "a")
    (root / "silhouettes" / "Silhouette2_0002.png").unlink()
    s = read_scene(root)  # that view abstains in that frame (hull.missing_silhouettes)
    assert s.absent.nonzero().tolist() == [[1, 1]] and not bool(s.silhouettes[1, 1].any())


def test_ama_wrong_image_size(tmp_path):
    root = write_ama(ama_scene(frames=2), tmp_path / "a")
    Image.new("L", (15, 12)).save(root / "silhouettes" / "Silhouette1_0002.png")
    with pytest.raises(SceneError) as e:
        read_scene(root)
    assert_names(e, "Silhouette1_0002.png", "size", "16x12", "15x12")


@pytest.mark.parametrize("text, words", [
    ("1 0 0\n0 1 0\n0 0 1\n", "3x3 matrix"),
    ("1 0 0 0\n0 1 0 0\n0 0 1 nan\n", "finite"),
    ("1 0 0 0\n0 1 0 0\n0 0 x 0\n", "numbers"),
    ("1 0 0 0\n2 0 0 0\n0 0 1 0\n", "singular"),
])
def test_ama_bad_projection_file(tmp_path, text, words):
    root = write_ama(ama_scene(frames=2), tmp_path / "a")
    (root / "calibration" / "Camera2.Pmat.cal").write_text(text)
    with pytest.raises(SceneError) as e:
        read_scene(root)
    assert_names(e, "Camera2.Pmat.cal", "P", words)


# malformed FORMAT.md scenes ---------------------------------------------------------

def assert_names(excinfo, file: str, field: str | None, *words: str) -> None:
    err = excinfo.value
    text = str(err)
    assert file in text, text
    assert err.field == field, text
    if field is not None:
        assert f"[{field}]" in text, text
    for w in words:
        assert w in text, text


def set_scene(key, value):
    def edit(raw):
        raw.scene_json[key] = value
    return edit


def drop_scene(key):
    def edit(raw):
        del raw.scene_json[key]
    return edit


def set_camera(i, key, value):
    def edit(raw):
        raw.cameras[i][key] = value
    return edit


def drop_camera(i, key):
    def edit(raw):
        del raw.cameras[i][key]
    return edit


def set_file(rel, content):
    def edit(raw):
        raw.files[rel] = content
    return edit


def obs(*rows):
    return set_file("observations.csv", "frame,camera,point,u,v\n" + "".join(r + "\n" for r in rows))


def p3d(*rows, header="frame,point,x,y,z"):
    return set_file("points3d.csv", header + "\n" + "".join(r + "\n" for r in rows))


def reflection(raw):
    R = np.array(raw.cameras[1]["R"])
    raw.cameras[1]["R"] = (R * np.array([[1], [1], [-1]])).tolist()


def scaled_rotation(raw):
    raw.cameras[1]["R"] = (np.array(raw.cameras[1]["R"]) * 1.001).tolist()


def P_instead(shape, at=None, value=None):
    def edit(raw):
        for key in ("K", "R", "t"):
            del raw.cameras[1][key]
        P = np.eye(*shape)
        if at is not None:
            P[at] = value
        raw.cameras[1]["P"] = P.tolist()
    return edit


MALFORMED = {
    # scene.json
    "frames missing": (drop_scene("frames"), "scene.json", "frames", "missing"),
    "frames string": (set_scene("frames", "2"), "scene.json", "frames", "integer"),
    "frames float": (set_scene("frames", 2.0), "scene.json", "frames", "integer"),
    "frames bool": (set_scene("frames", True), "scene.json", "frames", "integer"),
    "frames negative": (set_scene("frames", -2), "scene.json", "frames", ">= 1"),
    "frames zero": (set_scene("frames", 0), "scene.json", "frames", ">= 1"),
    "reference too big": (set_scene("reference_frame", 2), "scene.json", "reference_frame", "< frames = 2"),
    "reference negative": (set_scene("reference_frame", -1), "scene.json", "reference_frame", ">= 0"),
    "reference float": (set_scene("reference_frame", 0.5), "scene.json", "reference_frame", "integer"),
    "name not a string": (set_scene("name", 3), "scene.json", "name", "string"),
    "bounds ragged": (set_scene("bounds", [[0, 0, 0], [1, 1]]), "scene.json", "bounds",
                      "[[0, 0, 0], [1, 1]]"),
    "bounds 2x2": (set_scene("bounds", [[0, 0], [1, 1]]), "scene.json", "bounds", "shape (2, 2)"),
    "bounds flat": (set_scene("bounds", [0, 0, 0, 1, 1, 1]), "scene.json", "bounds", "(2, 3)"),
    "bounds inverted": (set_scene("bounds", [[0, 0, 0], [1, -1, 1]]), "scene.json", "bounds", "min < max"),
    "bounds nan": (set_scene("bounds", [[0, 0, math.nan], [1, 1, 1]]), "scene.json", "bounds", "finite"),
    "bounds text": (set_scene("bounds", "big"), "scene.json", "bounds", "got"),
    # calibration.json
    "no cameras": (lambda raw: setattr(raw, "cameras", []), "calibration.json", "cameras", "non-empty"),
    "camera name missing": (drop_camera(1, "name"), "calibration.json", "cameras[1].name", "missing"),
    "camera name empty": (set_camera(1, "name", ""), "calibration.json", "cameras[1].name", "non-empty"),
    "camera name path": (set_camera(1, "name", "a/b"), "calibration.json", "cameras[1].name", "folder"),
    "duplicate camera": (set_camera(2, "name", "cam00"), "calibration.json", "cameras[2].name", "duplicate"),
    "resolution missing": (drop_camera(1, "resolution"), "calibration.json", "cameras[1].resolution",
                           "missing"),
    "resolution short": (set_camera(1, "resolution", [16]), "calibration.json", "cameras[1].resolution",
                         "[16]"),
    "resolution zero": (set_camera(1, "resolution", [16, 0]), "calibration.json", "cameras[1].resolution",
                        "positive"),
    "resolution float": (set_camera(1, "resolution", [16.0, 12]), "calibration.json", "cameras[1].resolution",
                         "integers"),
    "K missing": (drop_camera(1, "K"), "calibration.json", "cameras[1].K", "missing"),
    "R missing": (drop_camera(1, "R"), "calibration.json", "cameras[1].R", "missing"),
    "t missing": (drop_camera(1, "t"), "calibration.json", "cameras[1].t", "missing"),
    "K 2x3": (set_camera(0, "K", [[18, 0, 7.5], [0, 19, 5.5]]), "calibration.json", "cameras[0].K", "(2, 3)"),
    "K zero focal": (set_camera(0, "K", [[0, 0, 7.5], [0, 19, 5.5], [0, 0, 1]]), "calibration.json",
                     "cameras[0].K", "fx = 0"),
    "K last row": (set_camera(0, "K", [[18, 0, 7.5], [0, 19, 5.5], [0, 0, 2]]), "calibration.json",
                   "cameras[0].K", "last row"),
    "K nan": (set_camera(0, "K", [[18, 0, math.nan], [0, 19, 5.5], [0, 0, 1]]), "calibration.json",
              "cameras[0].K", "finite"),
    "R scaled": (scaled_rotation, "calibration.json", "cameras[1].R", "rotation"),
    "R reflection": (reflection, "calibration.json", "cameras[1].R", "det -1"),
    "R 3x2": (set_camera(1, "R", [[1, 0], [0, 1], [0, 0]]), "calibration.json", "cameras[1].R", "(3, 2)"),
    "t inf": (set_camera(2, "t", [0, math.inf, 1]), "calibration.json", "cameras[2].t", "finite"),
    "t length 2": (set_camera(2, "t", [0, 1]), "calibration.json", "cameras[2].t", "(2,)"),
    "P 3x3": (P_instead((3, 3)), "calibration.json", "cameras[1].P", "(3, 3)"),
    "P nan": (P_instead((3, 4), (0, 3), math.nan), "calibration.json", "cameras[1].P", "finite"),
    "P singular": (P_instead((3, 4), (2, 2), 0.0), "calibration.json", "cameras[1].P", "singular"),
    "distCoef length 3": (set_camera(0, "distCoef", [0.1, 0.0, 0.0]), "calibration.json",
                          "cameras[0].distCoef", "(3,)"),
    "distCoef length 6": (set_camera(0, "distCoef", [0.0] * 6), "calibration.json", "cameras[0].distCoef",
                          "4/5/8/12/14"),
    "distCoef nan": (set_camera(0, "distCoef", [0.0, math.nan, 0.0, 0.0, 0.0]), "calibration.json",
                     "cameras[0].distCoef", "finite"),
    # observations.csv
    "obs no u column": (set_file("observations.csv", "frame,camera,point,v\n0,cam00,p0,1\n"),
                        "observations.csv", "u", "missing column"),
    "obs unknown camera": (obs("0,cam00,p0,1,2", "1,cam09,p0,1,2"), "observations.csv", "camera",
                           "line 3", "cam09"),
    "obs frame too big": (obs("2,cam00,p0,1,2"), "observations.csv", "frame", "line 2", "0..1"),
    "obs frame negative": (obs("-1,cam00,p0,1,2"), "observations.csv", "frame", "0..1"),
    "obs frame float": (obs("0.5,cam00,p0,1,2"), "observations.csv", "frame", "integer"),
    "obs frame dashes": (obs("0,cam00,p0,1,2", "--1,cam00,p1,1,2"), "observations.csv", "frame", "line 3"),
    "obs frame overflow": (obs("99999999999999999999999,cam00,p0,1,2"), "observations.csv", "frame",
                           "integer"),
    "obs u text": (obs("0,cam00,p0,1,2", "0,cam00,p1,abc,2"), "observations.csv", "u", "line 3", "abc"),
    "obs v nan": (obs("0,cam00,p0,1,nan"), "observations.csv", "v", "finite"),
    "obs u inf": (obs("0,cam00,p0,inf,1"), "observations.csv", "u", "finite"),
    "obs v empty": (obs("0,cam00,p0,1,"), "observations.csv", "v", "number"),
    "obs duplicate": (obs("0,cam00,p0,1,2", "0,cam01,p0,1,2", "0,cam00,p0,3,4"), "observations.csv",
                      "(frame, camera, point)", "line 4", "line 2"),
    "obs empty point": (obs("0,cam00,p0,1,2", "0,cam00, ,1,2"), "observations.csv", "point", "line 3"),
    "obs short row": (obs("0,cam00,p0,1"), "observations.csv", "row", "line 2"),
    "obs empty file": (set_file("observations.csv", ""), "observations.csv", None, "header"),
    "no point files": (set_file("observations.csv", None), "observations.csv", None, "points3d.csv"),
    # points3d.csv
    "p3 no z column": (p3d("0,p0,1,2", header="frame,point,x,y"), "points3d.csv", "z", "missing column"),
    "p3 frame too big": (p3d("0,p0,1,2,3", "5,p0,1,2,3"), "points3d.csv", "frame", "line 3"),
    "p3 frame text": (p3d("zero,p0,1,2,3"), "points3d.csv", "frame", "integer"),
    "p3 empty point": (p3d("0,,1,2,3"), "points3d.csv", "point", "non-empty"),
    "p3 x text": (p3d("0,p0,one,2,3"), "points3d.csv", "x", "number"),
    "p3 y nan": (p3d("0,p0,1,NaN,3"), "points3d.csv", "y", "finite"),
    "p3 duplicate": (p3d("0,p0,1,2,3", "1,p0,1,2,3", "1,p0,1,2,3"), "points3d.csv", "(frame, point)",
                     "line 4"),
}


@pytest.mark.parametrize("case", list(MALFORMED), ids=list(MALFORMED))
def test_malformed_input_names_file_and_field(tmp_path, case):
    edit, file, field, *words = MALFORMED[case]
    raw = tiny_raw()
    edit(raw)
    root = raw.write(tmp_path / "s")
    before = snapshot(root)
    with pytest.raises(SceneError) as e:
        read_scene(root)
    assert_names(e, file, field, *words)
    assert snapshot(root) == before


def test_missing_scene_json(tmp_path):
    raw = tiny_raw()
    raw.scene_json = None
    with pytest.raises(SceneError) as e:
        read_scene(raw.write(tmp_path / "s"))
    assert_names(e, "scene.json", None, "missing")


def test_missing_calibration_json(tmp_path):
    raw = tiny_raw()
    raw.cameras = None
    with pytest.raises(SceneError) as e:
        read_scene(raw.write(tmp_path / "s"))
    assert_names(e, "calibration.json", None, "missing")


def test_invalid_json(tmp_path):
    raw = tiny_raw()
    raw.scene_json = None
    raw.files["scene.json"] = '{"frames": 2,'
    with pytest.raises(SceneError) as e:
        read_scene(raw.write(tmp_path / "s"))
    assert_names(e, "scene.json", None, "JSON")


def test_missing_folder(tmp_path):
    with pytest.raises(SceneError) as e:
        read_scene(tmp_path / "nothing")
    assert_names(e, "nothing", None, "no such directory")


def test_missing_image_names_the_file(tmp_path):
    raw = tiny_raw()
    del raw.images["silhouettes/cam01/000001.png"]
    s = read_scene(raw.write(tmp_path / "s"))
    assert s.absent.nonzero().tolist() == [[1, 1]] and not bool(s.silhouettes[1, 1].any())
    from torchseg.hull import HullConfig, screen_views

    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, (2, 2, 2))
    with pytest.raises(SceneError) as e:  # FORMAT.md's strict reading, on demand
        screen_views(s, grid, HullConfig(missing_silhouettes="error"))
    assert_names(e, str(Path("cam01") / "000001.png"), "silhouettes", "missing image")
    back = read_scene(write_scene(s, tmp_path / "back"))  # the gap is written as a gap
    assert torch.equal(back.absent, s.absent)


def test_missing_camera_folder(tmp_path):
    raw = tiny_raw()
    for f in range(2):
        del raw.images[f"silhouettes/cam02/{f:06d}.png"]
    with pytest.raises(SceneError) as e:
        read_scene(raw.write(tmp_path / "s"))
    assert_names(e, str(Path("cam02") / "000000.png"), "silhouettes", "does not exist", "1 more")


def test_wrong_image_size_names_file_expected_and_got(tmp_path):
    raw = tiny_raw()
    raw.images["silhouettes/cam02/000001.png"] = Image.new("L", (16, 12))
    with pytest.raises(SceneError) as e:
        read_scene(raw.write(tmp_path / "s"))
    assert_names(e, "000001.png", "size", "cam02", "expected 12x10", "got 16x12")


def test_more_silhouette_frames_than_scene_json(tmp_path):
    raw = tiny_raw()
    raw.images["silhouettes/cam01/000002.png"] = Image.new("L", (16, 12))
    with pytest.raises(SceneError) as e:
        read_scene(raw.write(tmp_path / "s"))
    assert_names(e, "scene.json", "frames", "cam01", "000002.png", "frames = 2")


@pytest.mark.parametrize("content, words", [
    (b"not a png at all", "readable PNG"),
    (None, "readable PNG"),  # a truncated PNG
    ("jpeg", "JPEG"),
    ("16bit", "8-bit"),
])
def test_unreadable_png(tmp_path, content, words):
    raw = tiny_raw()
    root = raw.write(tmp_path / "s")
    file = root / "silhouettes" / "cam00" / "000001.png"
    if content is None:
        file.write_bytes(file.read_bytes()[:60])
    elif content == "jpeg":
        Image.new("L", (16, 12)).save(file, format="JPEG")
    elif content == "16bit":
        Image.fromarray(np.full((12, 16), 40000, np.uint16)).save(file)
    else:
        file.write_bytes(content)
    with pytest.raises(SceneError) as e:
        read_scene(root)
    assert_names(e, "000001.png", "png", words)


# reading and writing leave the file system clean ------------------------------------

def test_reading_writes_nothing(tmp_path):
    root = tmp_path / "s"
    write_scene(make_scene(points3d=True), root)
    ama = write_ama(ama_scene(frames=2), tmp_path / "a")
    before, before_ama, before_tmp = snapshot(root), snapshot(ama), sorted(tmp_path.iterdir())
    read_scene(root)
    read_scene(ama)
    assert snapshot(root) == before and snapshot(ama) == before_ama
    assert sorted(tmp_path.iterdir()) == before_tmp


def test_failed_write_leaves_no_folder(tmp_path):
    def broken(folder: Path):
        (folder / "ground_truth").mkdir()
        raise RuntimeError("generator failed")

    with pytest.raises(RuntimeError, match="generator failed"):
        write_scene(make_scene(), tmp_path / "s", extra=broken)
    assert list(tmp_path.iterdir()) == []


def test_unwritable_scene_is_refused_before_writing(tmp_path):
    s = make_scene()
    uv = s.uv.clone()
    uv[0, 0, 3] = math.nan  # visible but without a pixel
    bad = Scene(s.name, s.frames, 0, s.cameras, s.silhouettes, s.point_ids, uv, s.visible)
    with pytest.raises(ShapeError, match="visible"):
        write_scene(bad, tmp_path / "s")
    assert list(tmp_path.iterdir()) == []


def test_existing_folder_is_refused_unless_overwrite(tmp_path):
    root = tmp_path / "s"
    root.mkdir()
    (root / "keep.txt").write_text("old")
    with pytest.raises(FileExistsError, match="overwrite"):
        write_scene(make_scene(), root)
    assert [p.name for p in root.iterdir()] == ["keep.txt"]
    (tmp_path / "file").write_text("x")
    with pytest.raises(FileExistsError, match="not a folder"):
        write_scene(make_scene(), tmp_path / "file", overwrite=True)

    scene = make_scene(seed=3)
    write_scene(scene, root, overwrite=True)
    assert not (root / "keep.txt").exists()
    assert_scenes_equal(scene, read_scene(root))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "s"]


def test_failed_overwrite_keeps_the_old_folder(tmp_path):
    root = tmp_path / "s"
    old = make_scene(seed=1)
    write_scene(old, root)

    def broken(folder):
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        write_scene(make_scene(seed=2), root, overwrite=True, extra=broken)
    assert_scenes_equal(old, read_scene(root))
    assert [p.name for p in tmp_path.iterdir()] == ["s"]


def test_extra_hook_writes_inside_the_scene(tmp_path):
    seen = []

    def ground_truth(folder: Path):
        seen.append((folder.parent, folder.name, (folder / "scene.json").is_file()))
        (folder / "ground_truth").mkdir()
        (folder / "ground_truth" / "labels.json").write_text("{}")

    root = write_scene(make_scene(), tmp_path / "s", extra=ground_truth)
    assert root == tmp_path / "s"
    assert seen[0][0] == tmp_path and seen[0][1] != "s" and seen[0][2]
    assert (root / "ground_truth" / "labels.json").read_text() == "{}"
    assert read_scene(root).frames == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]


def test_written_files_follow_format(tmp_path):
    scene = make_scene(frames=2, n_points=3, bounds=((0.0, 0.0, 0.0), (1.0, 2.0, 3.0)))
    root = write_scene(scene, tmp_path / "s")
    meta = json.loads((root / "scene.json").read_text())
    assert meta == {"name": "tiny", "frames": 2, "reference_frame": 1, "bounds": [[0, 0, 0], [1, 2, 3]]}
    cal = json.loads((root / "calibration.json").read_text())["cameras"]
    assert [c["name"] for c in cal] == list(NAMES) and cal[2]["resolution"] == [12, 10]
    assert np.array(cal[0]["t"]).shape == (3, 1) and len(cal[0]["distCoef"]) == 5
    rows = (root / "observations.csv").read_text().splitlines()
    assert rows[0] == "frame,camera,point,u,v" and len(rows) - 1 == int(scene.visible.sum())
    assert not (root / "points3d.csv").exists()
    with Image.open(root / "silhouettes" / "cam02" / "000001.png") as img:
        assert (img.mode, img.size) == ("L", (12, 10))
        assert set(np.unique(np.asarray(img)).tolist()) <= {0, 255}


# the synthetic generator's scenes ---------------------------------------------------

def test_synthetic_scene_round_trip(tmp_path):
    from torchseg.synthetic import make_scene as make_synthetic

    syn = make_synthetic("arm", size="small", seed=0)
    root = syn.write(tmp_path / "arm")
    back = read_scene(root)
    assert (root / "ground_truth").is_dir()
    assert_scenes_equal(syn.scene, back)
    assert back.silhouettes.any() and back.visible.any()


# fuzzing the reader ---------------------------------------------------------------------------

_JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-3, 12) | st.sampled_from([2**31, -(2**63), 10**12])
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=6),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner, max_size=3),
    max_leaves=8)
_DELETE = object()
_CAMERA_KEYS = ("name", "resolution", "K", "R", "t", "distCoef", "P")
_SCENE_KEYS = ("name", "frames", "reference_frame", "bounds")
_FILES = ("scene.json", "calibration.json", "observations.csv")
_DAMAGE = st.one_of(
    st.tuples(st.just("camera"), st.integers(0, 2), st.sampled_from(_CAMERA_KEYS), st.just(_DELETE) | _JSON),
    st.tuples(st.just("entry"), st.integers(0, 2), st.sampled_from(("K", "R", "t")), st.integers(0, 8),
              st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=3)),
    st.tuples(st.just("scene"), st.sampled_from(_SCENE_KEYS), st.just(_DELETE) | _JSON),
    st.tuples(st.just("cell"), st.integers(0, 40), st.integers(0, 6), st.text(max_size=6)),
    st.tuples(st.just("row"), st.integers(0, 40), st.sampled_from(("drop", "extra", "delete", "duplicate"))),
    st.tuples(st.just("png"), st.integers(0, 5), st.sampled_from(("truncate", "garbage", "size", "delete", "I;16",
                                                                   "jpeg"))),
    st.tuples(st.just("file"), st.sampled_from(_FILES), st.binary(max_size=24) | st.just(_DELETE)),
)


@pytest.fixture(scope="module")
def fuzz_base(tmp_path_factory):
    return tiny_raw().write(tmp_path_factory.mktemp("fuzz") / "base")


def _damage(root: Path, damage) -> None:
    kind = damage[0]
    if kind in ("camera", "entry"):
        cal = json.loads((root / "calibration.json").read_text())
        cam = cal["cameras"][damage[1] % len(cal["cameras"])]
        if kind == "camera":
            _, _, key, value = damage
            if value is _DELETE:
                cam.pop(key, None)
            else:
                cam[key] = value
        else:
            _, _, key, index, value = damage
            flat = np.asarray(cam[key], dtype=object).reshape(-1)
            flat[index % flat.size] = value
            cam[key] = flat.reshape(np.shape(cam[key])).tolist()
        (root / "calibration.json").write_text(json.dumps(cal))
    elif kind == "scene":
        _, key, value = damage
        data = json.loads((root / "scene.json").read_text())
        if value is _DELETE:
            data.pop(key, None)
        else:
            data[key] = value
        (root / "scene.json").write_text(json.dumps(data))
    elif kind in ("cell", "row"):
        lines = (root / "observations.csv").read_text().splitlines()
        r = 1 + damage[1] % (len(lines) - 1)
        cells = lines[r].split(",")
        if kind == "cell":
            cells[damage[2] % len(cells)] = damage[3].replace("\n", " ")
            lines[r] = ",".join(cells)
        elif damage[2] == "drop":
            lines[r] = ",".join(cells[:-1])
        elif damage[2] == "extra":
            lines[r] = lines[r] + ",1"
        elif damage[2] == "duplicate":
            lines.append(lines[r])
        else:
            del lines[r]
        (root / "observations.csv").write_text("\n".join(lines) + "\n")
    elif kind == "png":
        files = sorted((root / "silhouettes").rglob("*.png"))
        file = files[damage[1] % len(files)]
        how = damage[2]
        if how == "truncate":
            file.write_bytes(file.read_bytes()[:40])
        elif how == "garbage":
            file.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(64)))
        elif how == "size":
            Image.new("L", (5, 4)).save(file)
        elif how == "delete":
            file.unlink()
        elif how == "I;16":
            Image.new("I;16", Image.open(file).size).save(file)
        else:
            Image.open(file).convert("RGB").save(file, format="JPEG")
    else:
        _, name, content = damage
        if content is _DELETE:
            (root / name).unlink()
        else:
            (root / name).write_bytes(content)


@settings(max_examples=500, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(damage=_DAMAGE)
def test_damaged_scene_is_read_or_refused_naming_file_and_field(fuzz_base, damage):
    """Any one damage to a small scene folder: read_scene either reads it or raises the project's own
    SceneError, which names a file inside the folder (and a field, unless the whole file is bad);
    never another exception, and the folder is left as it was."""
    root = fuzz_base.parent / f"case-{uuid.uuid4().hex[:8]}"
    shutil.copytree(fuzz_base, root)
    try:
        _damage(root, damage)
        before = snapshot(root)
        try:
            read_scene(root)
        except SceneError as e:
            where = Path(e.path)
            assert where == root or root in where.parents, (damage, str(e))
            assert str(e).startswith(e.path) and "np." not in str(e), (damage, str(e))
            whole_file = where.name in (*_FILES, "points3d.csv") or where == root
            assert e.field is not None or whole_file, (damage, str(e))
        assert snapshot(root) == before, damage
    finally:
        shutil.rmtree(root)
