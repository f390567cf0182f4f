"""Frame ranges (``--frames``, ``--reference``, ``scene.slice_frames``) and the thread count of a run."""

import json
import subprocess
import sys
import time

import pytest
import torch

from torchseg import run as cli
from torchseg import threads
from torchseg.config import load, to_toml
from torchseg.errors import ConfigError
from torchseg.scene import frame_range, slice_frames
from torchseg.synthetic import make_scene

QUICK = ["--quiet", "--set", "hull.voxel_size=0.02", "--set", "output.animation=false", "--set",
         "output.overlays=false", "--set", "output.render=false", "--set", "output.exports=false",
         "--set", "output.meshes=false", "--set", "output.report=false"]


@pytest.fixture(scope="module")
def syn():
    return make_scene("arm", "small")


@pytest.fixture(scope="module")
def scene_dir(syn, tmp_path_factory):
    return syn.write(tmp_path_factory.mktemp("scenes") / "arm")


def test_slice_keeps_the_chosen_frames(syn):
    scene = syn.scene
    part = slice_frames(scene, range(1, scene.frames, 2), reference=3)
    kept = list(range(1, scene.frames, 2))
    assert part.frames == len(kept) and part.frame_numbers == tuple(kept)
    assert part.reference_frame == kept.index(3)
    assert torch.equal(part.silhouettes, scene.silhouettes[kept])
    assert torch.equal(part.uv.isnan(), scene.uv[kept].isnan())
    assert torch.equal(part.uv.nan_to_num(), scene.uv[kept].nan_to_num())
    assert torch.equal(part.visible, scene.visible[kept])
    # uneven frames, and a slice of a slice keeps the scene's numbers
    again = slice_frames(part, [0, 1, 3])
    assert again.frame_numbers == (1, 3, 7)
    assert torch.equal(again.silhouettes, scene.silhouettes[[1, 3, 7]])
    # without a reference: the scene's (0) is not kept, the nearest kept frame is
    assert part.frames and slice_frames(scene, [2, 4, 6]).reference_frame == 0
    assert slice_frames(scene, range(scene.frames)).frame_numbers == tuple(range(scene.frames))


@pytest.mark.parametrize("frames, reference, message", [
    ([], None, "at least one"),
    ([0, 0, 1], None, "increasing"),
    ([3, 99], None, "frame 99"),
    ([-1, 2], None, "frame -1"),
    ([0, 2, 4], 3, "reference: frame 3"),
])
def test_slice_refuses_bad_frames(syn, frames, reference, message):
    with pytest.raises(ConfigError, match=message):
        slice_frames(syn.scene, frames, reference)


def test_frame_range_syntax():
    assert frame_range("0:300:2", 300) == range(0, 300, 2)
    assert frame_range("5:", 11) == range(5, 11)
    assert frame_range("::3", 11) == range(0, 11, 3)
    for text, message in [("0-3", "START:STOP"), ("a:b", "START:STOP"), ("1:2:3:4", "START:STOP"),
                          ("0:10:0", "STEP >= 1"), ("-2:5", ">= 0"), ("0:12", "11 frames"), ("7:7", "no frame")]:
        with pytest.raises(ConfigError, match=message) as error:
            frame_range(text, 11)
        assert str(error.value).startswith(f"--frames {text}")


@pytest.mark.parametrize("flags, message", [
    (["--frames", "0:50"], "--frames 0:50: the scene has"),
    (["--frames", "3:1"], "--frames 3:1: no frame"),
    (["--frames", "0:10:2", "--reference", "3"], "--reference 3: not one of the frames of --frames 0:10:2"),
    (["--reference", "40"], "--reference 40: not one of the scene's"),
])
def test_bad_ranges_are_refused_in_one_line(scene_dir, tmp_path, capsys, flags, message):
    assert cli.main(["--scene", str(scene_dir), "--out", str(tmp_path / "r"), *QUICK, *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("torchseg: error: ") and message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "r").exists()


def test_a_run_of_a_frame_range_keeps_the_scene_frame_numbers(scene_dir, tmp_path):
    out = tmp_path / "part"
    assert cli.main(["--scene", str(scene_dir), "--out", str(out), *QUICK, "--frames", "2:11:3",
                     "--reference", "5", "--set", "threads=1"]) == 0
    segments = json.loads((out / "segments.json").read_text())
    assert segments["frames"] == [2, 5, 8] and segments["reference_frame"] == 5
    assert len(segments["segments"]) == 2  # upper arm and forearm, as on the whole scene
    for seg in segments["segments"]:
        assert [m["frame"] for m in seg["motion"]] == [2, 5, 8]
        ref = next(m for m in seg["motion"] if m["frame"] == 5)
        assert ref["R"] == [[1, 0, 0], [0, 1, 0], [0, 0, 1]] and ref["t"] == [0, 0, 0]
        assert set(seg["skipped_frames"]) <= {2, 8}
    history = (out / "history.csv").read_text().splitlines()
    assert [row.split(",")[0] for row in history[1:]] == ["8", "2"]  # folded ref+1.., then ref-1..
    assert "threads = 1" in (out / "config.toml").read_text()


def test_threads_from_the_free_cores(monkeypatch):
    monkeypatch.setattr(threads, "usable_cores", lambda: 8)
    for busy, expected in [(0.0, 8), (2.4, 6), (2.6, 5), (7.6, 1), (30.0, 1)]:
        monkeypatch.setattr(threads, "busy_cores", lambda busy=busy: busy)
        assert threads.free_cores() == expected
    assert threads.choose_threads(3) == 3 and threads.choose_threads(0) == 1
    before = torch.get_num_threads()
    with threads.torch_threads(1) as n:
        assert n == 1 and torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    with pytest.raises(ConfigError, match="threads"):
        threads.choose_threads(-1)


def test_busy_cores_sample_the_cpu_time_now_or_count_what_runs(monkeypatch, tmp_path):
    """The busy cores are the other processes' CPU time over a short sample (not the lagging 1-minute
    load average, which still counts a run that ended), or the processes runnable now when more."""
    hz = threads.os.sysconf("SC_CLK_TCK")
    ticks = iter([1000, 1000 + int(1.5 * hz)])  # 1.5 s of busy cores over 1 s, 0.25 s of it this process's
    own = iter([2.0, 2.25])
    clock = iter([10.0, 11.0])
    monkeypatch.setattr(threads, "_busy_ticks", lambda: next(ticks))
    monkeypatch.setattr(threads, "_own_seconds", lambda: next(own))
    monkeypatch.setattr(threads.time, "monotonic", lambda: next(clock))
    monkeypatch.setattr(threads.time, "sleep", lambda seconds: None)
    monkeypatch.setattr(threads, "_own_running", lambda: 1)
    monkeypatch.setattr(threads.os, "getloadavg", lambda: (5.5, 0.0, 0.0))  # not used where /proc/stat is read
    fake = tmp_path / "loadavg"
    fake.write_text("5.50 0.40 0.30 1/321 12345\n")  # only this process runnable now
    real_path = threads.Path
    monkeypatch.setattr(threads, "Path", lambda p: fake if p == "/proc/loadavg" else real_path(p))
    assert threads.busy_cores() == pytest.approx(1.25)
    fake.write_text("0.50 0.40 0.30 4/321 12345\n")  # 4 runnable now, this process one of them
    monkeypatch.setattr(threads, "_sampled_busy", lambda seconds: 0.5)
    assert threads.busy_cores() == 3.0
    monkeypatch.setattr(threads, "_sampled_busy", lambda seconds: None)  # no /proc/stat: the load average
    assert threads.busy_cores() == 5.5


def test_busy_cores_see_a_process_that_spins():
    if threads._busy_ticks() is None:
        pytest.skip("no /proc/stat here")
    spin = subprocess.Popen([sys.executable, "-c", "import time\nend = time.time() + 3\nwhile time.time() < end: pass"])
    try:
        time.sleep(0.5)  # past its start-up
        assert threads._sampled_busy(0.5) >= 0.5
    finally:
        spin.kill()
        spin.wait()


def test_threads_setting():
    assert load(None, ["threads=2"]).threads == 2
    assert "threads = 0" in to_toml(load(None, []))
    for bad in ("threads=-1", "threads=1.5", "threads=true"):
        with pytest.raises(ConfigError, match="threads"):
            load(None, [bad])
