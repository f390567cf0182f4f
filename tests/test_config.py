import subprocess
import sys
from pathlib import Path

import pytest

from torchseg import config as config_module
from torchseg.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_default_toml_is_the_dataclass_defaults():
    loaded = config_module.load(ROOT / "configs" / "default.toml")
    assert loaded == config_module.Config()
    check = subprocess.run([sys.executable, str(ROOT / "tools" / "make_default_config.py"), "--check"],
                           capture_output=True, text=True)
    assert check.returncode == 0, check.stderr


def test_overrides_and_partial_files(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[hull]\nvoxel_size = 0.02\n[segmentation]\nrefine_motions = 'always'\n")
    cfg = config_module.load(f, ["hull.min_views=3", "motion.backend=eager", "device=cpu"])
    assert cfg.hull.voxel_size == 0.02 and cfg.hull.min_views == 3
    assert cfg.segmentation.refine_motions == "always"
    assert cfg.clustering == config_module.Config().clustering
    assert config_module.load(None, ["hull.voxel_size=1"]).hull.voxel_size == 1.0  # int -> float


def test_round_trip_through_toml(tmp_path):
    cfg = config_module.load(None, ["hull.voxel_size=0.015", "output.animation=false"])
    f = tmp_path / "run.toml"
    f.write_text(config_module.to_toml(cfg))
    assert config_module.load(f) == cfg


@pytest.mark.parametrize("override, message", [
    ("hull.voxel_sise=0.02", "unknown key 'voxel_sise'"),
    ("hul.voxel_size=0.02", "unknown section 'hul'"),
    ("hull.voxel_size=-1", "voxel_size"),
    ("hull.min_views=two", "expected int"),
    ("segmentation.refine_motions=sometimes", "expected one of"),
    ("device=tpu", "device"),
    ("device=5", "device: expected str, got 5"),  # the type is checked against the field, before any use
    ("output.frame_time=0", r"output.frame_time: expected a finite number > 0, got 0.0"),
    ("output.report=1", "output.report: expected bool, got 1"),
    ("hull.max_absent_views=1.5", "expected int, got 1.5"),
    ("novalue", "section.key=value"),
])
def test_bad_settings_are_refused(override, message):
    with pytest.raises(ConfigError, match=message):
        config_module.load(None, [override])


def test_bad_files_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        config_module.load(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[hull\nvoxel_size = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        config_module.load(bad)


def test_numbers_are_printed_plainly():
    import numpy as np

    from torchseg.errors import check_number

    with pytest.raises(ConfigError, match=r"x: expected a finite number > 0, got 'abc'$"):
        check_number("x", np.str_("abc"), above=0)
    with pytest.raises(ConfigError, match=r"x: expected an integer >= 1 and <= 3, got 4$"):
        check_number("x", np.int64(4), integer=True, minimum=1, maximum=3)
    with pytest.raises(ConfigError, match="got nan"):
        check_number("x", float("nan"))
    with pytest.raises(ConfigError, match="device: expected one of"):
        config_module.Config(device=5)
    check_number("x", 2, integer=True, minimum=1, maximum=3)  # in range: no error


def test_one_check_for_every_config():
    import torch

    from torchseg.errors import ShapeError, check_all_finite, check_choice, check_flag, check_number

    with pytest.raises(ConfigError, match=r"^m.x: expected a positive number, got 0$"):
        check_number("m.x", 0, above=0, expected="a positive number")
    with pytest.raises(ConfigError, match=r"^m.mode: expected one of \['a', 'b'\], got 'c'$"):
        check_choice("m.mode", "c", ("a", "b"))
    with pytest.raises(ConfigError, match=r"^m.n: expected one of \[6, 26\], got True$"):
        check_choice("m.n", True, (6, 26))  # a bool is not the number 1
    with pytest.raises(ConfigError, match=r"^m.on: expected true or false, got 'yes'$"):
        check_flag("m.on", "yes")
    check_choice("m.mode", "a", ("a", "b"))
    check_flag("m.on", False)
    a, b = torch.zeros(3), torch.tensor([0.0, float("nan")])
    with pytest.raises(ShapeError, match=r"^b: expected finite values, got a non-finite value at index \[1\]$"):
        check_all_finite({"a": a, "b": b})
    check_all_finite({"a": a, "i": torch.arange(3)})
    # the sections' messages name the section and the field
    from torchseg.clustering import ClusteringConfig
    from torchseg.triangulation import TriangulationConfig

    with pytest.raises(ConfigError, match=r"^clustering.floor_m: expected a finite number > 0, got -1.0$"):
        ClusteringConfig(floor_m=-1.0)
    with pytest.raises(ConfigError, match=r"^triangulation.pixel_noise_px: expected None or a number > 0, got 0$"):
        TriangulationConfig(pixel_noise_px=0)
