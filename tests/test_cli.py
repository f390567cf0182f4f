"""The command line: outputs in FORMAT.md's layout, bad input refused in one line, atomic writes."""

import csv
import json
import shutil

import numpy as np
import pytest
from PIL import Image

from torchseg import run as cli
from torchseg.errors import TorchsegWarning
from torchseg.synthetic import make_scene

QUICK = ["--quiet", "--set", "hull.voxel_size=0.02"]
NO_PICTURES = ["--set", "output.animation=false", "--set", "output.overlays=false", "--set", "output.render=false"]


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    return make_scene("arm", "small").write(tmp_path_factory.mktemp("scenes") / "arm")


@pytest.fixture(scope="module")
def run_dir(scene_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "arm"
    assert cli.main(["--scene", str(scene_dir), "--out", str(out), *QUICK]) == 0
    return out


def test_run_folder_follows_the_format(run_dir):
    for name in ("segmentation.npz", "segments.json", "history.csv", "joints.json", "model.bvh", "model.urdf",
                 "model.glb", "render.png", "report.html", "animation.gif"):
        assert (run_dir / name).is_file(), name
    npz = np.load(run_dir / "segmentation.npz")
    labels = npz["labels"]
    assert labels.dtype == np.int16 and labels.ndim == 3
    assert npz["origin"].dtype == np.float64 and npz["origin"].shape == (3,)
    assert npz["voxel_size"].dtype == np.float64 and npz["voxel_size"].shape == ()
    assert npz["resolved"].dtype == np.int16 and npz["confidence"].dtype == np.float32
    seg = json.loads((run_dir / "segments.json").read_text())
    ids = [s["id"] for s in seg["segments"]]
    assert ids == [1, 2] and npz["membership"].shape == (2, *labels.shape)
    assert set(np.unique(labels)) <= {-2, -1, 0, 1, 2}
    assert seg["ambiguous_voxels"] == int((labels == -2).sum())
    assert seg["unassigned_voxels"] == int((labels == 0).sum())
    for s in seg["segments"]:
        assert s["voxels"] == int((labels == s["id"]).sum())
        assert [m["frame"] for m in s["motion"]] == seg["frames"] == list(range(11))
        assert np.allclose(np.asarray(s["motion"][0]["R"]), np.eye(3), atol=1e-6)
        assert len(s["points"]) == 4
    for s in seg["segments"]:
        assert (run_dir / "segments" / f"{s['id']}.ply").is_file()
    rows = list(csv.DictReader(open(run_dir / "history.csv")))
    assert list(rows[0]) == ["frame", "ambiguous_voxels", "unassigned_voxels", "segments", "seconds"]
    assert [int(r["frame"]) for r in rows] == list(range(1, 11))
    joints = json.loads((run_dir / "joints.json").read_text())
    assert joints["root"] in ids and len(joints["joints"]) == 1
    assert not list(run_dir.parent.glob(".*tmp*"))


def test_existing_run_folder_is_refused_without_overwrite(scene_dir, run_dir, capsys):
    before = (run_dir / "segments.json").stat().st_mtime_ns
    assert cli.main(["--scene", str(scene_dir), "--out", str(run_dir), *QUICK]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--overwrite" in err[0]
    assert (run_dir / "segments.json").stat().st_mtime_ns == before


def test_interrupted_run_leaves_nothing(scene_dir, tmp_path, monkeypatch):
    from torchseg.outputs import report

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(report, "write_report", interrupt)
    out = tmp_path / "run"
    assert cli.main(["--scene", str(scene_dir), "--out", str(out), *QUICK, *NO_PICTURES]) == 130
    assert list(tmp_path.iterdir()) == []


def test_interrupted_overwrite_keeps_the_old_run(scene_dir, run_dir, tmp_path, monkeypatch, capsys):
    from torchseg.outputs import report

    monkeypatch.setattr(report, "write_report", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("disk full")))
    copy = tmp_path / "old"
    shutil.copytree(run_dir, copy)
    assert cli.main(["--scene", str(scene_dir), "--out", str(copy), "--overwrite", *QUICK, *NO_PICTURES]) == 1
    err = capsys.readouterr().err.strip().splitlines()  # one line, no traceback
    assert len(err) == 1 and "internal error" in err[0] and "RuntimeError: disk full" in err[0], err
    monkeypatch.setenv("TORCHSEG_TRACEBACK", "1")  # where it came from, on demand
    with pytest.raises(RuntimeError, match="disk full"):
        cli.main(["--scene", str(scene_dir), "--out", str(copy), "--overwrite", *QUICK, *NO_PICTURES])
    assert (copy / "segments.json").read_text() == (run_dir / "segments.json").read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old"]


@pytest.mark.parametrize("breakage, expected, args", [
    ("two_missing_images", "cam02, cam05", []),  # two of 8 views gone in one frame: over hull.max_absent_views
    ("missing_image", "000003.png", ["--set", "hull.missing_silhouettes=error"]),  # FORMAT.md's strict reading
    ("empty_silhouettes", "hold no object pixel", []),
    ("no_points", "no body segment", []),
    ("bad_rotation", "calibration.json", []),
    ("unknown_camera", "observations.csv", []),
    ("no_scene", "scene.json", []),
    ("none", "a voxel_size of 0.0", ["--set", "hull.voxel_size=0.0002"]),  # refused before carving 2000 GiB
    ("none", "device: expected str, got 5", ["--set", "device=5"]),
])
def test_bad_scenes_get_one_line(scene_dir, tmp_path, capsys, breakage, expected, args):
    bad = tmp_path / "scene"
    shutil.copytree(scene_dir, bad)
    if breakage in ("missing_image", "two_missing_images"):
        for cam in ("cam02", "cam05") if breakage == "two_missing_images" else ("cam02",):
            (bad / "silhouettes" / cam / "000003.png").unlink()
    elif breakage == "empty_silhouettes":
        for png in (bad / "silhouettes").rglob("*.png"):
            Image.new("L", Image.open(png).size).save(png)
    elif breakage == "no_points":
        (bad / "observations.csv").write_text("frame,camera,point,u,v\n")
        shutil.rmtree(bad / "ground_truth")
    elif breakage == "bad_rotation":
        cal = json.loads((bad / "calibration.json").read_text())
        cal["cameras"][1]["R"][0][0] = 2.0
        (bad / "calibration.json").write_text(json.dumps(cal))
    elif breakage == "unknown_camera":
        with open(bad / "observations.csv", "a") as fh:
            fh.write("0,cam99,p0,1.0,2.0\n")
    elif breakage == "no_scene":
        (bad / "scene.json").unlink()
    out = tmp_path / "run"
    assert cli.main(["--scene", str(bad), "--out", str(out), *QUICK, *NO_PICTURES, *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0], err
    assert not out.exists()


def test_a_missing_silhouette_abstains_with_a_warning(scene_dir, tmp_path):
    """One view's file gone in one frame: the run goes on without that view there, and says so."""
    bad = tmp_path / "scene"
    shutil.copytree(scene_dir, bad)
    (bad / "silhouettes" / "cam02" / "000003.png").unlink()
    out = tmp_path / "run"
    with pytest.warns(TorchsegWarning, match="'cam02' missing in frame 3"):
        assert cli.main(["--scene", str(bad), "--out", str(out), *QUICK, *NO_PICTURES]) == 0
    seg = json.loads((out / "segments.json").read_text())
    assert any("'cam02' missing in frame 3" in w for w in seg["warnings"])
    assert "cam02" in (out / "report.html").read_text()


def test_bad_options_get_one_line(scene_dir, tmp_path, capsys):
    assert cli.main(["--scene", str(scene_dir), "--out", str(tmp_path / "r"), "--set", "hull.voxels=3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown key 'voxels'" in err[0]
    assert cli.main(["--scene", str(tmp_path / "nowhere"), "--out", str(tmp_path / "r")]) == 2
