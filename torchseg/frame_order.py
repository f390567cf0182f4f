"""The order a sequence is folded in from its reference frame, and each frame's neighbour towards the
reference, whose motion starts its search: one rule for the segmentation's folds and ``track_motions``."""

from __future__ import annotations


def frame_order(frames: int, reference_frame: int) -> list[int]:
    """The order frames are folded in: onwards from the reference, then backwards from it."""
    return [*range(reference_frame + 1, frames), *range(reference_frame - 1, -1, -1)]


def towards_reference(frame: int, reference_frame: int) -> int:
    """The frame next to ``frame`` on the reference's side: folded before it (``frame_order``)."""
    return frame - 1 if frame > reference_frame else frame + 1
