"""The run configuration: one frozen dataclass per stage, loaded from TOML.

``configs/default.toml`` lists every key with its default and a comment; a file passed
with ``--config`` only needs the keys it changes, and ``--set section.key=value``
overrides single values on top.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

import tomllib

from .clustering import ClusteringConfig
from .errors import ConfigError, check_flag, check_number, plain
from .exports.physics import ExportConfig
from .hull import HullConfig
from .identity_switches import IdentitySwitchConfig
from .kinematics import KinematicsConfig
from .motion_check import MotionCheckConfig
from .motion_search import MotionSearchConfig
from .segmentation import SegmentationConfig
from .triangulation import TriangulationConfig

DEVICES = ("cpu", "cuda")


@dataclass(frozen=True)
class OutputConfig:
    """What the run folder holds besides the arrays and JSON files FORMAT.md fixes."""

    meshes: bool = True
    """write segments/<id>.ply (marching cubes of each segment at the reference frame)"""
    render: bool = True
    """write render.png (pyvista, off-screen)"""
    animation: bool = True
    """write animation.gif of the segments moving through the frames"""
    overlays: bool = True
    """write overlays/<camera>.png: the labels projected onto each reference silhouette"""
    exports: bool = True
    """write model.bvh, model.urdf, model.xml (MuJoCo), model.glb and joint_values.csv ([export] says how)"""
    report: bool = True
    """write report.html"""
    frame_time: float = 1 / 30
    """seconds between frames in the BVH and glTF animations"""

    def __post_init__(self):
        for f in dataclasses.fields(self):
            if f.name != "frame_time":
                check_flag(f"output.{f.name}", getattr(self, f.name))
        check_number("output.frame_time", self.frame_time, above=0)


@dataclass(frozen=True)
class Config:
    """Everything ``pipeline.run`` can be told, one section per stage."""

    device: str = "cpu"
    """torch device the tensors live on: "cpu" or "cuda" (labelling always runs where its input is)"""
    threads: int = 0
    """torch CPU threads of a command-line run; 0: the cores not busy (1-minute load average) when it starts"""
    hull: HullConfig = field(default_factory=HullConfig)
    triangulation: TriangulationConfig = field(default_factory=TriangulationConfig)
    identity_switches: IdentitySwitchConfig = field(default_factory=IdentitySwitchConfig)
    clustering: ClusteringConfig = field(default_factory=ClusteringConfig)
    motion: MotionSearchConfig = field(default_factory=MotionSearchConfig)
    segmentation: SegmentationConfig = field(default_factory=SegmentationConfig)
    motion_check: MotionCheckConfig = field(default_factory=MotionCheckConfig)
    kinematics: KinematicsConfig = field(default_factory=KinematicsConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    export: ExportConfig = field(default_factory=ExportConfig)

    def __post_init__(self):
        if not isinstance(self.device, str) or self.device.split(":")[0] not in DEVICES:
            raise ConfigError(f"device: expected one of {list(DEVICES)}, got {plain(self.device)}")
        check_number("threads", self.threads, integer=True, minimum=0,
                     expected="an integer >= 0 (0: from the free cores)")


# the settings outside any section, in the order config.toml lists them
_TOP_LEVEL = ("device", "threads")


def sections() -> dict[str, type]:
    """Section name -> the stage dataclass it configures."""
    hints = typing.get_type_hints(Config)
    return {f.name: hints[f.name] for f in dataclasses.fields(Config) if dataclasses.is_dataclass(hints[f.name])}


def from_dict(data: dict, base: Config | None = None, source: str = "config") -> Config:
    """A Config from nested ``{section: {key: value}}`` (top-level keys for ``device``) over ``base``."""
    base = base or Config()
    known = sections()
    top = {}
    for key, value in data.items():
        if key in known:
            if not isinstance(value, dict):
                raise ConfigError(f"{source}: [{key}] must be a table, got {plain(value)}")
            top[key] = _section(known[key], getattr(base, key), value, f"{source}: {key}")
        elif key in {f.name for f in dataclasses.fields(Config)}:
            top[key] = _coerce(value, typing.get_type_hints(Config)[key], f"{source}: {key}")
        else:
            valid = sorted([*known, *(f.name for f in dataclasses.fields(Config) if f.name not in known)])
            raise ConfigError(f"{source}: unknown section {key!r}, valid: {valid}")
    return dataclasses.replace(base, **top)


def load(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Read a TOML config (or the defaults when None) and apply ``section.key=value`` overrides."""
    config = Config()
    if path is not None:
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{p}: config file not found") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{p}: not valid TOML: {e}") from None
        config = from_dict(data, config, str(p))
    for item in overrides:
        config = from_dict(_parse_override(item), config, f"--set {item}")
    return config


def to_toml(config: Config) -> str:
    """The config as TOML text (what a run folder records as config.toml)."""
    lines = [f"{name} = {_toml_value(getattr(config, name))}" for name in _TOP_LEVEL]
    for name in sections():
        lines.append(f"\n[{name}]")
        for f in dataclasses.fields(getattr(config, name)):
            value = getattr(getattr(config, name), f.name)
            if value is not None:
                lines.append(f"{f.name} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"


def _section(cls, current, values: dict, where: str):
    names = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    changes = {}
    for key, value in values.items():
        if key not in names:
            raise ConfigError(f"{where}: unknown key {key!r}, valid: {sorted(names)}")
        changes[key] = _coerce(value, hints[key], f"{where}.{key}")
    try:
        return dataclasses.replace(current, **changes)
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None


def _coerce(value, hint, where: str):
    """Check a TOML value against a field's annotation (int -> float is allowed)."""
    allowed = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
    if type(None) in allowed and (value is None or (isinstance(value, str) and value.lower() == "none")):
        return None
    for t in allowed:
        if t is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if t is int and isinstance(value, int) and not isinstance(value, bool):
            return value
        if t in (str, bool) and isinstance(value, t):
            return value
    names = " or ".join(getattr(t, "__name__", str(t)) for t in allowed)
    raise ConfigError(f"{where}: expected {names}, got {plain(value)}")


def _parse_override(item: str) -> dict:
    if "=" not in item or "." not in item.split("=", 1)[0] and item.split("=", 1)[0] not in _TOP_LEVEL:
        raise ConfigError(f"--set {item}: expected section.key=value, e.g. hull.voxel_size=0.02")
    key, raw = item.split("=", 1)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw  # a bare word is a string: --set motion.backend=compiled
    if "." not in key:
        return {key: value}
    section, name = key.split(".", 1)
    return {section: {name: value}}


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, float):
        return repr(value)
    return str(value)
