"""The batch command: run folders equal to torchseg.run's, on Ray and without it; resume; failures; Ctrl-C."""

import csv
import json
import shutil
import sys

import numpy as np
import pytest
import torch

from torchseg import batch
from torchseg import run as cli
from torchseg.config import load
from torchseg.synthetic import make_scene

QUICK = ["--quiet", "--set", "hull.voxel_size=0.02", "--set", "output.animation=false", "--set",
         "output.overlays=false", "--set", "output.exports=false", "--set", "output.meshes=false"]
GOOD = ("arm_a", "arm_b", "arm_c")
SCENES = (*GOOD, "broken")


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    # the Ray tasks run torch on one thread (--cpus-per-run 1); the references here too, so
    # that both sum in the same order
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def ray_runtime():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, logging_level="warning")
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("captures")
    for seed, name in enumerate(SCENES):
        make_scene("arm", "small", seed=seed, frames=4).write(root / name)
    # a calibration that is no JSON: refused by the reader (a missing image only abstains)
    (root / "broken" / "calibration.json").write_text("{not json")
    return root


@pytest.fixture(scope="module")
def references(scenes, tmp_path_factory):
    """Each good scene through ``python -m torchseg.run``."""
    out = tmp_path_factory.mktemp("single")
    for name in GOOD:
        assert cli.main(["--scene", str(scenes / name), "--out", str(out / name), *QUICK]) == 0
    return out


@pytest.fixture(scope="module")
def ray_runs(ray_runtime, scenes, tmp_path_factory):
    out = tmp_path_factory.mktemp("batch") / "runs"
    return out, batch.main([str(scenes), "--out", str(out), *QUICK])


def _summary(runs):
    with open(runs / "summary.csv") as fh:
        return {row["scene"]: row for row in csv.DictReader(fh)}


def _assert_same_run(got, expected):
    a, b = np.load(got / "segmentation.npz"), np.load(expected / "segmentation.npz")
    assert sorted(a.files) == sorted(b.files)
    for key in ("labels", "membership", "resolved"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    for key in ("origin", "voxel_size", "confidence"):
        np.testing.assert_allclose(a[key], b[key], rtol=0, atol=1e-6, err_msg=key)
    sa, sb = json.loads((got / "segments.json").read_text()), json.loads((expected / "segments.json").read_text())
    motion = "motion"
    strip = [{k: v for k, v in s.items() if k != motion} for s in sa["segments"]]
    assert strip == [{k: v for k, v in s.items() if k != motion} for s in sb["segments"]]
    assert {k: v for k, v in sa.items() if k != "segments"} == {k: v for k, v in sb.items() if k != "segments"}
    for s, r in zip(sa["segments"], sb["segments"], strict=True):
        for m, n in zip(s["motion"], r["motion"], strict=True):
            assert m["frame"] == n["frame"]
            np.testing.assert_allclose(m["R"], n["R"], rtol=0, atol=1e-6)
            np.testing.assert_allclose(m["t"], n["t"], rtol=0, atol=1e-6)
            assert m["score"] == pytest.approx(n["score"], abs=1e-4)
    assert (got / "config.toml").read_text() == (expected / "config.toml").read_text()


def test_ray_batch_writes_what_torchseg_run_writes(ray_runs, references):
    runs, code = ray_runs
    assert code == 1  # one scene failed
    assert sorted(p.name for p in runs.iterdir()) == sorted([*GOOD, "index.html", "summary.csv"])
    for name in GOOD:
        _assert_same_run(runs / name, references / name)
        stamp = json.loads((runs / name / "batch.json").read_text())
        assert stamp["summary"]["status"] == "done" and len(stamp["fingerprint"]) == 64


def test_summary_and_index(ray_runs, scenes):
    runs, _ = ray_runs
    rows = _summary(runs)
    assert list(rows) == list(SCENES)
    assert list(next(iter(rows.values()))) == list(batch.SUMMARY_COLUMNS)
    broken = rows["broken"]
    assert broken["status"] == "failed" and "calibration.json" in broken["error"] and "\n" not in broken["error"]
    assert broken["segments"] == "" and broken["mean_iou"] == ""
    for name in GOOD:
        row = rows[name]
        seg = json.loads((runs / name / "segments.json").read_text())
        labels = np.load(runs / name / "segmentation.npz")["labels"]
        assert row["status"] == "done" and row["error"] == ""
        assert int(row["segments"]) == len(seg["segments"]) == 2
        assert int(row["joints"]) == len(json.loads((runs / name / "joints.json").read_text())["joints"]) == 1
        share = seg["ambiguous_voxels"] / int((labels != -1).sum())
        assert float(row["ambiguous_share"]) == pytest.approx(share, rel=1e-5)
        assert 0.9 < float(row["mean_iou"]) <= 1 and float(row["cluster_ari"]) == 1.0
        assert float(row["max_rotation_deg"]) < 1 and float(row["seconds"]) > 0
    page = (runs / "index.html").read_text()
    for name in GOOD:
        assert f'<a href="{name}/report.html"><img src="{name}/render.png"' in page
        assert (runs / name / "render.png").is_file() and (runs / name / "report.html").is_file()
    assert 'href="broken/report.html"' not in page and "calibration.json" in page


def test_second_batch_recomputes_nothing(ray_runs, scenes):
    runs, _ = ray_runs
    before = {p: p.stat().st_mtime_ns for p in runs.rglob("*") if p.parent != runs}
    assert batch.main([str(scenes), "--out", str(runs), *QUICK]) == 1
    assert {p: p.stat().st_mtime_ns for p in runs.rglob("*") if p.parent != runs} == before
    rows = _summary(runs)
    assert [rows[n]["status"] for n in SCENES] == ["skipped", "skipped", "skipped", "failed"]
    assert float(rows["arm_a"]["seconds"]) > 0 and int(rows["arm_a"]["segments"]) == 2  # from batch.json


def test_without_ray_the_same_outputs_one_after_another(scenes, references, ray_runs, tmp_path, monkeypatch,
                                                         capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    assert batch._import_ray() is None
    runs = tmp_path / "runs"
    assert batch.main([str(scenes / n) for n in SCENES] + ["--out", str(runs), *QUICK]) == 1
    for name in GOOD:
        _assert_same_run(runs / name, references / name)
    rows, ray_rows = _summary(runs), _summary(ray_runs[0])
    for name in SCENES:
        assert {k: v for k, v in rows[name].items() if k not in ("seconds", "status")} == \
            {k: v for k, v in ray_rows[name].items() if k not in ("seconds", "status")}
    assert [rows[n]["status"] for n in SCENES] == ["done", "done", "done", "failed"]
    assert batch.main([str(scenes), "--out", str(tmp_path / "other"), "--ray-address", "auto", *QUICK]) == 2
    assert "Ray is not installed" in capsys.readouterr().err and not (tmp_path / "other" / "summary.csv").exists()


def _interrupted_at_call(real, n: int):
    """``real``, except that its n-th call raises KeyboardInterrupt (Ctrl-C at that moment)."""
    calls = []

    def wrapped(*args, **kwargs):
        calls.append(1)
        if len(calls) == n:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    return wrapped


def test_interrupt_leaves_complete_run_folders_and_resumes(scenes, tmp_path, monkeypatch):
    from torchseg.outputs import report

    real = report.write_report
    monkeypatch.setattr(report, "write_report", _interrupted_at_call(real, 2))
    runs = tmp_path / "runs"
    args = [str(scenes / n) for n in SCENES] + ["--out", str(runs), "--no-ray", *QUICK]
    assert batch.main(args) == 130
    assert sorted(p.name for p in runs.iterdir()) == ["arm_a", "index.html", "summary.csv"]  # no hidden folder
    assert (runs / "arm_a" / "batch.json").is_file()
    assert [r["status"] for r in _summary(runs).values()] == ["done", "interrupted", "interrupted", "interrupted"]

    monkeypatch.setattr(report, "write_report", real)
    assert batch.main(args) == 1
    assert [r["status"] for r in _summary(runs).values()] == ["skipped", "done", "done", "failed"]


def test_another_config_is_neither_skipped_nor_overwritten_silently(scenes, tmp_path):
    runs = tmp_path / "runs"
    one = [str(scenes / "arm_a"), "--out", str(runs), "--no-ray", *QUICK]
    assert batch.main(one) == 0
    stamp = (runs / "arm_a" / "batch.json").read_text()
    assert batch.main([*one, "--set", "segmentation.tolerance_voxels=2"]) == 1
    row = _summary(runs)["arm_a"]
    assert row["status"] == "failed" and "--overwrite" in row["error"]
    assert (runs / "arm_a" / "batch.json").read_text() == stamp


def test_fingerprint_follows_config_and_scene_files(scenes, tmp_path):

    config = load(None, ["hull.voxel_size=0.02"])
    a = batch.fingerprint(scenes / "arm_a", config)
    assert batch.fingerprint(scenes / "arm_a", load(None, ["hull.voxel_size=0.02"])) == a
    assert batch.fingerprint(scenes / "arm_a", load(None, ["hull.voxel_size=0.03"]))["config"] != a["config"]
    copy = shutil.copytree(scenes / "arm_a", tmp_path / "arm_a")
    assert batch.fingerprint(copy, config) == a  # the contents count, not the place
    with open(copy / "observations.csv", "a") as fh:
        fh.write("0,cam00,p0,1.0,2.0\n")
    changed = batch.fingerprint(copy, config)
    assert changed["scene"] != a["scene"] and changed["config"] == a["config"]
    assert changed["fingerprint"] != a["fingerprint"]


def test_scene_discovery(scenes, tmp_path, capsys):
    assert [p.name for p in batch.find_scenes([scenes])] == list(SCENES)
    assert batch.find_scenes([scenes / "arm_b", scenes / "arm_a", scenes / "arm_b"]) == [scenes / "arm_b",
                                                                                        scenes / "arm_a"]
    nested = tmp_path / "captures" / "monday"
    nested.mkdir(parents=True)
    shutil.copytree(scenes / "arm_a", nested / "arm_a")
    assert batch.find_scenes([tmp_path / "captures"]) == [nested / "arm_a"]
    assert batch.main([str(scenes), str(tmp_path / "captures"), "--out", str(tmp_path / "r"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "same folder name" in err[0] and "arm_a" in err[0]
    assert batch.main([str(tmp_path / "nowhere"), "--out", str(tmp_path / "r"), "--quiet"]) == 2
    assert "no such directory" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert batch.main([str(tmp_path / "empty"), "--out", str(tmp_path / "r"), "--quiet"]) == 2
    assert "found none" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_interrupt_on_ray_cancels_the_running_scenes(ray_runtime, scenes, tmp_path, monkeypatch):
    # last in the module: the cancelled tasks may cost the runtime its warm workers
    # Ctrl-C just after the scenes were sent off
    monkeypatch.setattr(ray_runtime, "wait", _interrupted_at_call(ray_runtime.wait, 1))
    runs = tmp_path / "runs"
    assert batch.main([str(scenes / n) for n in SCENES] + ["--out", str(runs), *QUICK]) == 130
    rows = _summary(runs)
    assert sum(r["status"] == "interrupted" for r in rows.values()) >= 2
    for name, row in rows.items():
        if (runs / name).exists():  # a scene that finished before its cancel arrived: complete
            assert row["status"] == "done" and (runs / name / "batch.json").is_file()
    assert not [p for p in runs.iterdir() if p.name.startswith(".")]  # no half-written folder
