"""Synthetic articulated scenes with ground truth: ``make_scene("arm")`` and friends.

Run ``python -m torchseg.synthetic PRESET OUT_DIR [--size full]`` to write one to disk.
"""

from .body import Body, Segment
from .generator import SIZES, GroundTruth, SyntheticScene, make_scene, read_ground_truth
from .presets import PRESETS

__all__ = ["PRESETS", "SIZES", "Body", "GroundTruth", "Segment", "SyntheticScene", "make_scene", "read_ground_truth"]
