"""Synthetic articulated scenes with ground truth: ``make_scene("arm")`` and friends.

``make_scene("random", seed=S)`` draws a procedural scene (``procedural``). Run
``python -m torchseg.synthetic PRESET OUT_DIR [--size full]`` (or ``random --seed S``) to write one to disk.
"""

from .body import Body, Segment
from .generator import (
    SCENES,
    SIZES,
    GroundTruth,
    SyntheticScene,
    make_scene,
    read_ground_truth,
)
from .presets import PRESETS

__all__ = ["PRESETS", "SCENES", "SIZES", "Body", "GroundTruth", "Segment", "SyntheticScene", "make_scene",
           "read_ground_truth"]
