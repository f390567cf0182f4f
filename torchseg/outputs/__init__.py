"""What a run shows a person: segment meshes, pictures, the animation and the HTML report.

pyvista (VTK) is imported inside the functions that render, so importing this package
stays cheap. The run-folder writer (``run_folder``) calls these.
"""

from .meshes import MeshConfig, segment_meshes
from .render import (
    AMBIGUOUS_COLOUR,
    PALETTE,
    UNASSIGNED_COLOUR,
    AnimationConfig,
    OverlayConfig,
    RenderConfig,
    label_colours,
    project_labels,
    render_animation,
    render_overlays,
    render_segments,
    segment_colour,
)
from .report import ReportConfig, write_report

__all__ = [
    "AMBIGUOUS_COLOUR", "PALETTE", "UNASSIGNED_COLOUR", "AnimationConfig", "MeshConfig", "OverlayConfig",
    "RenderConfig", "ReportConfig", "label_colours", "project_labels", "render_animation", "render_overlays",
    "render_segments", "segment_colour", "segment_meshes", "write_report",
]
