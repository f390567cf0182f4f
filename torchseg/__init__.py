"""torchseg: segment an articulated object into rigid body segments from multi-view silhouettes."""

from .cameras import Cameras
from .errors import ConfigError, SceneError, ShapeError, TorchsegError, TorchsegWarning
from .grid import Volume, VoxelGrid
from .labelling import LabellingConfig, component_sizes, components_touching, connected_components
from .motion import RigidMotion, kabsch
from .scene import Scene
from .scoring import score_rigid_motions

__version__ = "0.1.0"

__all__ = [
    "Cameras", "ConfigError", "RigidMotion", "Scene", "SceneError", "ShapeError", "TorchsegError", "TorchsegWarning",
    "Volume", "VoxelGrid", "kabsch",
    "LabellingConfig", "component_sizes", "components_touching", "connected_components",
    "score_rigid_motions",
]
