"""Importers: synthetic scenes written in each calibration format (and with masks as PNG and
mp4) come back as the native scene and segment the same; each format's conventions are
checked against its own tools where they are installed (pycolmap, OpenCV)."""

import json
import math

import numpy as np
import pytest
import torch
from PIL import Image
from scipy.spatial.transform import Rotation

from torchseg import pipeline
from torchseg.cameras import Cameras
from torchseg.config import load
from torchseg.convert import convert, main
from torchseg.errors import SceneError
from torchseg.importers import read_calibration
from torchseg.scene import read_scene
from torchseg.synthetic import make_scene

FRAMES = 4
DISTORTION = (-0.05, 0.01, 0.001, -0.0015, 0.0)  # OpenCV k1 k2 p1 p2 k3: every format can hold it


@pytest.fixture(scope="module")
def native(tmp_path_factory):
    """The arm preset (4 frames, distorted cameras), its scene folder and its segmentation."""
    syn = make_scene("arm", "small", frames=FRAMES, distortion=DISTORTION)
    root = tmp_path_factory.mktemp("native")
    syn.write(root / "scene")
    scene = read_scene(root / "scene")
    result = pipeline.run(scene, load(None, [f"hull.voxel_size={syn.voxel_size}"]))
    return syn, root, scene, result


def cameras64(scene):
    c = scene.cameras.to(dtype=torch.float64)
    return [(n, c.K[i].numpy(), c.R[i].numpy(), c.t[i].numpy(), c.dist[i].numpy(), c.resolution[i])
            for i, n in enumerate(c.names)]


# writers of each format, from a scene -------------------------------------------------------


def write_panoptic(scene, folder):
    cams = [{"name": n, "type": "hd", "resolution": list(res), "K": K.tolist(), "distCoef": d.tolist(),
             "R": R.tolist(), "t": (t[:, None] * 100).tolist()}  # Panoptic's world is in cm
            for n, K, R, t, d, res in cameras64(scene)]
    folder.mkdir(parents=True)
    (folder / "calibration_synthetic.json").write_text(json.dumps({"calibDataSource": "test", "cameras": cams}))
    return folder / "calibration_synthetic.json"


def write_easymocap(scene, folder, matrices=True, rotations=None):
    """intri.yml / extri.yml with both R_ (Rodrigues) and, if ``matrices``, Rot_; ``rotations``
    {name: (3, 3)} replaces Rot_ of some cameras."""
    import cv2

    folder.mkdir(parents=True)
    intri = cv2.FileStorage(str(folder / "intri.yml"), cv2.FILE_STORAGE_WRITE)
    extri = cv2.FileStorage(str(folder / "extri.yml"), cv2.FILE_STORAGE_WRITE)
    for fs in (intri, extri):
        fs.startWriteStruct("names", cv2.FileNode_SEQ)
        for n in scene.cameras.names:
            fs.write("", n)
        fs.endWriteStruct()
    for n, K, R, t, d, _ in cameras64(scene):
        intri.write(f"K_{n}", K)
        intri.write(f"dist_{n}", d[None])
        extri.write(f"R_{n}", cv2.Rodrigues(R)[0])
        if matrices:
            extri.write(f"Rot_{n}", (rotations or {}).get(n, R))
        extri.write(f"T_{n}", t[:, None])
    intri.release()
    extri.release()
    return folder


def write_colmap_text(scene, folder):
    """cameras.txt (OPENCV, principal point in COLMAP's corner convention) and images.txt."""
    folder.mkdir(parents=True)
    cams = ["# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    images = ["# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME"]
    for i, (n, K, R, t, d, (w, h)) in enumerate(cameras64(scene), start=1):
        params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, *d[:4]]
        cams.append(f"{i} OPENCV {w} {h} " + " ".join(repr(float(v)) for v in params))
        x, y, z, qw = Rotation.from_matrix(R).as_quat()  # scipy: scalar last
        images.append(" ".join(map(repr, [i, float(qw), float(x), float(y), float(z), *map(float, t)])) +
                      f" {i} {n}/000000.png")
        images.append("")  # no 2-D points
    (folder / "cameras.txt").write_text("\n".join(cams) + "\n")
    (folder / "images.txt").write_text("\n".join(images) + "\n")
    (folder / "points3D.txt").write_text("# 3D point list\n")
    return folder


def write_colmap_binary(scene, folder):
    """The text model, read by pycolmap and written by it in COLMAP's binary format."""
    import pycolmap

    text = write_colmap_text(scene, folder.with_name(folder.name + "_text"))
    folder.mkdir(parents=True)
    pycolmap.Reconstruction(str(text)).write_binary(str(folder))
    assert (folder / "cameras.bin").is_file() and (folder / "images.bin").is_file()
    return folder


def write_nerfstudio(scene, folder):
    """transforms.json: camera-to-world in OpenGL axes, shared distortion, per-frame intrinsics."""
    frames = []
    for n, K, R, t, _, (w, h) in cameras64(scene):
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = R.T, -R.T @ t
        gl = c2w @ np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV camera axes -> OpenGL (y up, looking down -z)
        frames.append({"file_path": f"images/{n}.png", "transform_matrix": gl.tolist(), "fl_x": K[0, 0],
                       "fl_y": K[1, 1], "cx": K[0, 2] + 0.5, "cy": K[1, 2] + 0.5, "w": w, "h": h})
    k1, k2, p1, p2, k3 = DISTORTION
    data = {"camera_model": "OPENCV", "k1": k1, "k2": k2, "k3": k3, "k4": 0.0, "p1": p1, "p2": p2, "frames": frames}
    folder.mkdir(parents=True)
    (folder / "transforms.json").write_text(json.dumps(data))
    return folder / "transforms.json"


WRITERS = {"panoptic": write_panoptic, "easymocap": write_easymocap, "colmap": write_colmap_text,
           "colmap_bin": write_colmap_binary, "nerfstudio": write_nerfstudio}


def write_png_masks(scene, folder, soft=True):
    """<camera>/<frame + 1, 4 digits>.png; soft: object 210, background 40 (thresholded at 128)."""
    masks = scene.silhouettes.numpy()
    for c, name in enumerate(scene.cameras.names):
        (folder / name).mkdir(parents=True)
        for f in range(scene.frames):
            value = np.where(masks[f, c], 210, 40) if soft else masks[f, c] * 255
            Image.fromarray(value.astype(np.uint8), mode="L").save(folder / name / f"{f + 1:04d}.png")
    return folder


def write_mp4_masks(scene, folder):
    """videos/<camera>.mp4, H.264 (lossy, yuv420p) of the 0/255 masks."""
    import av

    folder.mkdir(parents=True)
    masks = scene.silhouettes.numpy()
    for c, name in enumerate(scene.cameras.names):
        with av.open(str(folder / f"{name}.mp4"), "w") as container:
            stream = container.add_stream("libx264", rate=30, options={"crf": "23"})
            w, h = scene.cameras.resolution[c]
            stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
            for f in range(scene.frames):
                grey = (masks[f, c, :h, :w] * 255).astype(np.uint8)
                frame = av.VideoFrame.from_ndarray(np.repeat(grey[..., None], 3, -1), format="rgb24")
                for packet in stream.encode(frame):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)
    return str(folder / "{camera}.mp4")


def calibration_of(kind):
    return "colmap" if kind == "colmap_bin" else kind


# the round trips -----------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["panoptic", "easymocap", "colmap", "colmap_bin", "nerfstudio"])
def test_calibration_round_trip(native, kind, tmp_path):
    _, _, scene, _ = native
    path = WRITERS[kind](scene, tmp_path / kind)
    got = {c.name: c for c in read_calibration(calibration_of(kind), path)}
    assert sorted(got) == sorted(scene.cameras.names)
    for n, K, R, t, d, res in cameras64(scene):
        c = got[n]
        assert np.allclose(c.K, K, atol=1e-9) and np.allclose(c.R, R, atol=1e-12) and np.allclose(c.t, t, atol=1e-12)
        assert np.allclose(np.pad(c.dist, (0, 5 - len(c.dist))), d, atol=1e-12)
        assert c.resolution == (None if kind == "easymocap" else res)


def imported(native, kind, masks, tmp_path):
    syn, root, scene, _ = native
    path = WRITERS[kind](scene, tmp_path / kind)
    out = convert(calibration_of(kind), path, masks, tmp_path / "scene", root / "scene" / "observations.csv",
                  bounds=scene.bounds)
    return read_scene(out)


def resolved_iou(a, b):
    """Mean over the segments of the IoU of their resolved voxels (the same grid)."""
    la, lb = a.segmentation.resolved, b.segmentation.resolved
    ious = [((la == s) & (lb == s)).sum().item() / ((la == s) | (lb == s)).sum().item()
            for s in a.segmentation.segment_ids]
    return float(np.mean(ious))


@pytest.mark.parametrize("kind", ["panoptic", "easymocap", "colmap", "colmap_bin", "nerfstudio"])
def test_import_with_png_masks_segments_as_the_native_scene(native, kind, tmp_path):
    syn, _, scene, result = native
    masks = write_png_masks(scene, tmp_path / "masks")
    got = imported(native, kind, masks, tmp_path)
    assert got.frames == FRAMES and got.cameras.names == scene.cameras.names
    assert torch.equal(got.silhouettes, scene.silhouettes)
    assert torch.allclose(got.cameras.K, scene.cameras.K) and torch.allclose(got.cameras.R, scene.cameras.R)
    assert torch.allclose(got.cameras.t, scene.cameras.t, atol=1e-6)
    assert torch.equal(got.visible, scene.visible) and torch.allclose(got.uv[got.visible], scene.uv[scene.visible])
    again = pipeline.run(got, load(None, [f"hull.voxel_size={syn.voxel_size}"]))
    assert again.segmentation.segment_ids == result.segmentation.segment_ids
    assert resolved_iou(result, again) == 1.0


@pytest.mark.parametrize("kind", ["panoptic", "colmap", "nerfstudio", "easymocap"])
def test_import_with_mp4_masks_segments_as_the_native_scene(native, kind, tmp_path):
    syn, _, scene, result = native
    masks = write_mp4_masks(scene, tmp_path / "videos")
    got = imported(native, kind, masks, tmp_path)
    a, b = got.silhouettes, scene.silhouettes
    assert got.frames == FRAMES
    assert (a & b).sum() / (a | b).sum() > 0.99  # lossy video, thresholded
    again = pipeline.run(got, load(None, [f"hull.voxel_size={syn.voxel_size}"]))
    assert resolved_iou(result, again) >= 0.99


# each format's conventions against its own tools ---------------------------------------------


@pytest.mark.parametrize("model, params", [
    ("SIMPLE_PINHOLE", [300.0, 160.2, 119.7]),
    ("PINHOLE", [300.0, 310.0, 160.2, 119.7]),
    ("SIMPLE_RADIAL", [300.0, 160.2, 119.7, -0.08]),
    ("RADIAL", [300.0, 160.2, 119.7, -0.08, 0.02]),
    ("OPENCV", [300.0, 310.0, 160.2, 119.7, -0.08, 0.02, 0.002, -0.001]),
    ("FULL_OPENCV", [300.0, 310.0, 160.2, 119.7, -0.08, 0.02, 0.002, -0.001, 0.003, 0.01, -0.004, 0.002]),
])
def test_colmap_models_project_as_pycolmap(model, params, tmp_path):
    # pycolmap projects in COLMAP's pixel convention (origin at the image corner), torchseg in
    # FORMAT.md's (origin at the centre of the top-left pixel): the same points, 0.5 px apart
    import pycolmap

    (tmp_path / "cameras.txt").write_text(f"1 {model} 320 240 " + " ".join(map(str, params)) + "\n")
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 0 1 cam00.png\n\n")
    (cam,) = read_calibration("colmap", tmp_path)
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-0.3, 0.3, (50, 2)), rng.uniform(0.8, 1.5, 50)]
    reference = pycolmap.Camera(model=model, width=320, height=240, params=params).img_from_cam(X)
    cams = Cameras((cam.name,), torch.from_numpy(cam.K[None]), torch.from_numpy(cam.R[None]),
                   torch.from_numpy(cam.t[None]), torch.from_numpy(np.pad(cam.dist, (0, 8 - len(cam.dist)))[None]),
                   (cam.resolution,))
    uv, _ = cams.project(torch.from_numpy(X))
    assert np.abs(uv[0].numpy() + 0.5 - reference).max() < 1e-6


def test_easymocap_rodrigues_and_matrix(tmp_path, native):
    import cv2

    _, _, scene, _ = native
    folder = write_easymocap(scene, tmp_path / "e", matrices=False)  # only the Rodrigues vectors
    got = read_calibration("easymocap", folder)
    assert np.allclose(got[0].R, scene.cameras.R[0].double().numpy(), atol=1e-12)
    name = scene.cameras.names[1]
    wrong = cv2.Rodrigues(np.array([[0.1], [0.2], [0.3]]))[0]
    folder = write_easymocap(scene, tmp_path / "bad", rotations={name: wrong})
    with pytest.raises(SceneError, match=rf"extri.yml \[Rot_{name}\]: camera '{name}': expected the rotation of the "
                                         rf"Rodrigues vector R_{name}"):
        read_calibration("easymocap", folder)
    (folder / "intri.yml").write_text("%YAML:1.0\n---\nnames: [ unclosed\n")
    with pytest.raises(SceneError, match=r"intri.yml: expected an OpenCV FileStorage file"):
        read_calibration("easymocap", folder)


# refusals ------------------------------------------------------------------------------------


def test_unknown_camera_models_are_refused_by_name(tmp_path):
    (tmp_path / "cameras.txt").write_text("1 OPENCV_FISHEYE 320 240 300 300 160 120 0.1 0 0 0\n")
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 0 1 cam00.png\n\n")
    with pytest.raises(SceneError, match=r"cameras.txt \[MODEL\]: camera 1: expected one of .*got OPENCV_FISHEYE"):
        read_calibration("colmap", tmp_path)
    frames = [{"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}]
    (tmp_path / "transforms.json").write_text(json.dumps({"camera_model": "OPENCV_FISHEYE", "w": 320, "h": 240,
                                                          "fl_x": 300, "frames": frames}))
    with pytest.raises(SceneError, match=r"transforms.json \[frames\[0\].camera_model\]: camera 'a': expected one of "
                                         r"\['OPENCV', 'PINHOLE'\], got 'OPENCV_FISHEYE'"):
        read_calibration("nerfstudio", tmp_path)
    with pytest.raises(SceneError, match="expected a format in"):
        read_calibration("blender", tmp_path)


def test_cameras_without_masks_and_masks_of_another_size_are_refused(native, tmp_path):
    _, root, scene, _ = native
    calibration = write_panoptic(scene, tmp_path / "calib")
    masks = write_png_masks(scene, tmp_path / "masks")
    missing = scene.cameras.names[3]
    for file in (masks / missing).iterdir():
        file.unlink()
    (masks / missing).rmdir()
    with pytest.raises(SceneError, match=rf"masks/{missing} \[masks\]: camera '{missing}': expected a folder of masks"):
        convert("panoptic", calibration, masks, tmp_path / "out")
    # selecting the other cameras works
    out = convert("panoptic", calibration, masks, tmp_path / "out", cameras=[n for n in scene.cameras.names
                                                                             if n != missing])
    assert missing not in read_scene(out).cameras.names
    # a mask of another size than the calibration's, named with its file
    write_png_masks(scene, tmp_path / "masks2")
    name = scene.cameras.names[2]
    Image.new("L", (100, 80)).save(tmp_path / "masks2" / name / "0003.png")
    with pytest.raises(SceneError, match=rf"{name}/0003.png \[size\]: camera '{name}': expected 320x240 .*got 100x80"):
        convert("panoptic", calibration, tmp_path / "masks2", tmp_path / "out2")
    assert not (tmp_path / "out2").exists()  # nothing left behind
    # a camera with fewer frames
    (tmp_path / "masks2" / name / "0004.png").unlink()
    with pytest.raises(SceneError, match=rf"camera '{name}': expected the frame numbers of camera"):
        convert("panoptic", calibration, tmp_path / "masks2", tmp_path / "out2")


def test_image_patterns_tracker_arrays_and_the_command_line(native, tmp_path, capsys):
    _, root, scene, _ = native
    calibration = write_colmap_text(scene, tmp_path / "colmap")
    # masks named by a pattern, with the alpha channel as the mask and an unpadded frame number
    for c, name in enumerate(scene.cameras.names):
        folder = tmp_path / "rgba" / f"{name}_masks"
        folder.mkdir(parents=True)
        for f in range(scene.frames):
            alpha = scene.silhouettes[f, c].numpy().astype(np.uint8) * 200
            rgba = np.dstack([np.full_like(alpha, 90)] * 3 + [alpha])
            Image.fromarray(rgba, mode="RGBA").save(folder / f"frame{f * 10}.png")
    # the observations as a tracker's arrays, one .npy per camera (F, N, 2), NaN where unseen
    tracks = tmp_path / "tracks"
    tracks.mkdir()
    uv = scene.uv.double().numpy()
    for c, name in enumerate(scene.cameras.names):
        if c == 5:  # a .csv instead: one row per frame, u0, v0, u1, v1, ... (empty where unseen)
            rows = [",".join("" if np.isnan(v) else repr(float(v)) for v in uv[f, c].reshape(-1))
                    for f in range(FRAMES)]
            (tracks / f"{name}.csv").write_text("\n".join(rows) + "\n")
        else:
            np.save(tracks / f"{name}.npy", uv[:, c])
    pattern = str(tmp_path / "rgba/{camera}_masks/frame{frame}.png")
    bounds = [str(v) for corner in scene.bounds for v in corner]
    code = main(["--calibration", "colmap", str(calibration), "--masks", pattern, "--points", str(tracks),
                 "--out", str(tmp_path / "out"), "--bounds", *bounds])
    assert code == 0 and "wrote" in capsys.readouterr().out
    got = read_scene(tmp_path / "out")
    assert torch.equal(got.silhouettes, scene.silhouettes)
    assert got.point_ids == tuple(f"p{k}" for k in range(len(scene.point_ids)))  # the generator's ids are p0...
    assert torch.equal(got.visible, scene.visible) and torch.allclose(got.uv[got.visible], scene.uv[scene.visible])
    # bad input: exit code 2 and one line naming the file and the field
    code = main(["--calibration", "colmap", str(tmp_path / "nowhere"), "--masks", "x", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and "nowhere [model]: expected a COLMAP model folder" in err and err.count("\n") == 1
    assert main(["--calibration", "colmap", str(calibration), "--masks", pattern, "--out", str(tmp_path / "out")]) == 2
    assert "pass overwrite" in capsys.readouterr().err


def test_instant_ngp_field_of_view_and_a_pose_in_opengl_axes(tmp_path):
    # a camera at (0, 0, 2) looking down -z in OpenGL axes (the identity rotation) looks at the
    # origin: in OpenCV axes it is turned half a turn about x, and the origin is straight ahead
    pose = np.eye(4)
    pose[2, 3] = 2.0
    data = {"camera_angle_x": 2 * math.atan(0.5), "w": 200, "h": 100, "frames": [
        {"file_path": "./images/r_0.png", "transform_matrix": pose.tolist()}]}
    (tmp_path / "transforms.json").write_text(json.dumps(data))
    (cam,) = read_calibration("nerfstudio", tmp_path)
    assert cam.name == "r_0" and cam.resolution == (200, 100)
    assert np.allclose(cam.K, [[200, 0, 99.5], [0, 200, 49.5], [0, 0, 1]])  # fx = w / 2 / tan(fov / 2)
    assert np.allclose(cam.R, np.diag([1.0, -1.0, -1.0])) and np.allclose(cam.t, [0, 0, 2])
    x = cam.R @ np.array([0.0, 0.1, 0.0]) + cam.t  # a point above the origin (+y up in that world)
    assert x[2] == pytest.approx(2.0) and x[1] < 0  # in front, and up in the image (v decreases)
