"""The segmentation stage's tunables (``SegmentationConfig``) and the FORMAT.md label values."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..errors import check_choice, check_flag, check_number

#: FORMAT.md label values
OUTSIDE, UNASSIGNED, AMBIGUOUS = -1, 0, -2


REFINE_CHOICES = ("auto", "always", "never")


@dataclass(frozen=True)
class SegmentationConfig:
    """Tunables of the volume segmentation stage."""

    tolerance_voxels: int = 1
    """a moved voxel centre is inside when an occupied frame-k voxel centre is within this L-inf distance (voxels):
    the least tolerance, the grid's discretisation margin (``tolerance_m`` and the hull noise may raise it)"""
    tolerance_m: float = 0.02
    """... and at least this length (m), to the nearest whole voxel: the margin for what is physical, not the grid's,
    the hulls' departures from rigidity and the point-fitted motions' error (2 voxels at 1 cm, 1 at 2 cm, 4 at 5 mm;
    a capture of a much smaller object wants less); 0: the least tolerance is ``tolerance_voxels``"""
    noise_tolerance_voxels: int = 2
    """the capture's tolerance grows by up to this many voxels past the least while its hulls are noisier than it"""
    noise_share: float = 0.005
    """the tolerance grows while, in the median frame, the median segment with 3+ points has more than this share of
    its voxels away from other segments outside the hull under its point-fitted motion, best nudged by half a voxel
    (masks off by a pixel or two); 0: it never grows"""
    connectivity: int = 26
    """voxel connectivity (6, 18 or 26) joining a segment's consistent voxels to its seeds"""
    seed_radius_voxels: float = 1.5
    """hull voxels within this many voxels of a segment's observation point seed its mask"""
    min_core_consistency: float = 0.6
    """a frame where less than this fraction of a segment's core stays consistent is skipped for it"""
    min_region_voxels: int = 30
    """below this many own voxels, motions are scored on the hull near the points instead"""
    refine_motions: str = "auto"
    """refine motions against the segment's own voxels: 'auto' (segments with < 3 points), 'always', 'never'"""
    new_segment_volume: float = 1.5e-4
    """an unclaimed connected region of at least this volume (m^3) becomes a segment without points"""
    new_segment_fraction: float = 0.01
    """... and of at least this fraction of the reference hull"""
    max_new_segments: int = 8
    """at most this many segments are created from unclaimed volume over a run"""
    resolution_iterations: int = 100
    """exponentiated-gradient steps of the final resolution (segments rebuilding every frame's hull)"""
    resolution_max_frames: int = 24
    """the resolution fits at most this many folded frames, spread evenly over the capture (its cost is linear in
    them); 0: every frame"""
    resolution_step: float = 3.0
    """step size of those iterations (in log-assignment per unit of coverage residual)"""
    resolution_smoothness: float = 0.1
    """weight of the resolution's smoothness term (neighbouring voxels alike), relative to the coverage term"""
    resolution_fractions: bool = True
    """the resolution rebuilds the frames' inside fractions, each reference voxel carrying its own fraction, where the
    hull stage computed them (``hull.fractions``); false: the bool hulls, every voxel of mass 1"""
    resolution_proximity: float = 0.0
    """weight of the resolution's proximity term: a voxel's cost of going to a segment grows by this much per voxel of
    distance from that segment's core beyond the nearest core's (decides where the motions cannot)"""
    resolution_proximity_margin: float = 4.0
    """voxels: the proximity term's dead zone; a core at most this much farther than the nearest costs nothing"""
    resolution_flat_margin: float = 0.5
    """a voxel whose resolved weight leads the runner-up by less than this (the segments' motions rebuild the frames
    as well with either: a joint turning about a symmetric part) is settled by a random walk from the decided voxels
    and the segments' cores, among the segments within this margin of its top weight; 0: off"""
    strict_share: float = 0.7
    """a voxel two segments claim goes to those that move it well inside every frame: to at least this share of its
    reference fraction inside (hull fractions; without them: the nearest voxel occupied); 0: no tie-break"""
    placement_distance: float = 0.02
    """metres: a point no cluster took joins the segment whose motions carry it within this RMS distance (0: never)"""
    placement_ratio: float = 2.0
    """... when every other segment's motions leave it at least this many times farther"""
    chunk_bytes: int = 256 * 2**20
    """memory budget (bytes) of the batched voxel-consistency test and of the resolution's splats"""

    def __post_init__(self):
        check_number("segmentation.placement_ratio", self.placement_ratio, minimum=1)
        check_choice("segmentation.refine_motions", self.refine_motions, REFINE_CHOICES)
        check_flag("segmentation.resolution_fractions", self.resolution_fractions)
        check_choice("segmentation.connectivity", self.connectivity, (6, 18, 26))
        for name in ("tolerance_voxels", "noise_tolerance_voxels", "min_region_voxels", "max_new_segments",
                     "resolution_iterations", "resolution_max_frames", "chunk_bytes"):
            check_number(f"segmentation.{name}", getattr(self, name), integer=True, minimum=0)
        for name in ("seed_radius_voxels", "min_core_consistency", "new_segment_volume", "new_segment_fraction",
                     "resolution_step", "resolution_smoothness", "resolution_proximity",
                     "resolution_proximity_margin", "resolution_flat_margin", "strict_share", "placement_distance",
                     "noise_share", "tolerance_m"):
            check_number(f"segmentation.{name}", getattr(self, name), minimum=0)

    def least_tolerance(self, voxel_size: float) -> int:
        """The least tolerance (voxels) on a grid of ``voxel_size`` (m): ``tolerance_voxels``, or ``tolerance_m`` to the
        nearest whole voxel where that is more."""
        return max(self.tolerance_voxels, math.floor(self.tolerance_m / voxel_size + 0.5))
