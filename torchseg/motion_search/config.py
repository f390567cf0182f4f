"""The settings of the motion searches: one frozen dataclass, the ``[motion]`` section of a config."""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import check_choice, check_flag, check_number
from ..scoring import BACKENDS, DEFAULT_BLOCK_EVALUATIONS, DEFAULT_CHUNK_BYTES, MODES


@dataclass(frozen=True)
class MotionSearchConfig:
    """Rigid motion estimation of a cluster: solvers, search grids and scoring."""

    region_radius: float = 0.1
    """Metres: hull voxels this close to a cluster's points form its region while its voxels are unknown."""
    score_mode: str = "nearest"
    """Score of the coarse stages and of the returned scores: "nearest" or "trilinear"."""
    fine_mode: str = "trilinear"
    """Score of the stencil (fine) stages and of ``refine_motion``: "nearest" or "trilinear"."""
    fine_blur_voxels: float = 0.5
    """Gaussian blur (voxels) of a bool target and reference hull for the fine score; 0: none (fractions: never)."""
    backend: str = "eager"
    """Nearest-score kernel: "eager", or "compiled" (torch.compile: 3-5x faster, 5-30 s once per process)."""
    chunk_bytes: int = DEFAULT_CHUNK_BYTES
    """Memory budget of one chunk of scoring intermediates, in bytes."""
    block_evaluations: int = DEFAULT_BLOCK_EVALUATIONS
    """Candidate-point evaluations per eager scoring block (cache-sized)."""
    shell_voxels: int = 1
    """Voxels of empty space around the region (given a reference hull) scored as "should stay empty"."""
    shell_weight: float = 1.0
    """Weight of each shell point relative to a region point."""
    coarse_max_points: int = 2048
    """Region points used by the coarse stages (an even subsample of larger regions)."""
    inlier_distance: float = 0.02
    """Metres: a point farther than this from where the motion of the others puts it is an outlier."""
    degenerate_distance: float = 0.01
    """Metres: two points closer, or 3+ points spread less off their line, count as one / two points."""
    axis_coarse_step_deg: float = 2.0
    """2 points: coarse step of the angle about the pair's axis (full circle)."""
    axis_fine_step_deg: float = 0.1
    """2 points: fine step of the angle, searched around the coarse best."""
    axis_fine_span_deg: float = 6.0
    """2 points: the fine search covers this many degrees either side of the coarse best."""
    local_radius_deg: float = 30.0
    """1 and 0 points: rotations up to this far from the initial guess are searched first."""
    local_step_deg: float = 5.0
    """1 and 0 points: grid step of that local rotation search."""
    fallback_score: float = 0.75
    """1 point: a local best below this score (or on the rim of the local ball) also searches the SO(3) grid."""
    so3_grid_size: int = 4096
    """1 point: rotations of the uniform SO(3) grid (about 15 degrees apart at 4096)."""
    translation_radius: float = 2.0
    """0 points: translations up to this far from the initial guess, in voxels, per axis."""
    translation_step: float = 1.0
    """0 points: grid step of that translation search, in voxels."""
    screen_keep: int = 64
    """0 points: that search scores its candidates on a quarter of the coarse points first and this many best of
    them on all (on the procedural family's held-out scenes every result as with all candidates on all points)."""
    refine_rotation_step_deg: float = 2.0
    """``refine_motion``: first rotation step of its stencil."""
    refine_translation_step: float = 0.5
    """``refine_motion``: first translation step of its stencil, in voxels."""
    final_rotation_step_deg: float = 0.1
    """Stencils halve their rotation step until it is below this."""
    final_translation_step: float = 0.05
    """Stencils halve their translation step (voxels) until it is below this."""
    refine_starts: int = 3
    """The best this many distinct coarse candidates (2 and 1 points) are refined; the best refined wins."""
    stencil_iterations: int = 12
    """Most moves of a stencil at one step size before the step is halved."""
    track_region: bool = True
    """``track_motions``: keep the region voxels each frame's motion moves inside its hull, and refine every frame
    against what is left (the region tracking of the paper, in one cluster's search)."""
    subvoxel_factor: int = 3
    """Given the cameras and silhouettes (``views``), every frame's motion of a cluster with 1 or 2 points is
    refined last against that frame's hull carved this many times finer than the grid around the moved region,
    and the region's voxels split as finely (at the grid's voxels alone a limb a few voxels across is placed to about
    a degree); 1: off."""
    subvoxel_margin: float = 2.0
    """Voxels (of the grid) of finer hull carved around the moved region for that refinement."""
    subvoxel_max_points: int = 65536
    """Most region points that refinement scores (an even subsample of the sub-voxels beyond it)."""

    def __post_init__(self):
        for name in ("score_mode", "fine_mode"):
            check_choice(f"motion.{name}", getattr(self, name), MODES)
        check_choice("motion.backend", self.backend, BACKENDS)
        for name in ("region_radius", "inlier_distance", "degenerate_distance", "axis_coarse_step_deg",
                     "axis_fine_step_deg", "axis_fine_span_deg", "local_step_deg", "translation_step",
                     "refine_rotation_step_deg", "refine_translation_step", "final_rotation_step_deg",
                     "final_translation_step", "subvoxel_margin"):
            check_number(f"motion.{name}", getattr(self, name), above=0, expected="a positive number")
        for name in ("local_radius_deg", "translation_radius", "fallback_score", "shell_weight", "fine_blur_voxels"):
            check_number(f"motion.{name}", getattr(self, name), minimum=0, expected="a number >= 0")
        for name in ("chunk_bytes", "block_evaluations", "coarse_max_points", "so3_grid_size", "refine_starts",
                     "screen_keep", "stencil_iterations", "subvoxel_max_points", "subvoxel_factor"):
            check_number(f"motion.{name}", getattr(self, name), integer=True, minimum=1)
        check_flag("motion.track_region", self.track_region)
        check_number("motion.shell_voxels", self.shell_voxels, integer=True, minimum=0)
