"""Rigid motion of a point cluster, reference frame -> frame k, from its points and the hull.

By the number of the cluster's points present in frame k:

- >= 3: weighted Kabsch in closed form, robust to one wrong point (leave-one-out);
- 2: the pair fixes 5 DoF; the angle about its axis is searched coarse to fine;
- 1: rotations about the point: around the initial guess first, a uniform SO(3) grid
  (super-Fibonacci) when the local best is poor, then a shrinking stencil;
- 0: a 6-DoF search around the initial guess (e.g. a neighbouring segment's motion).

Every candidate set is scored at once by the scorer of ``score_rigid_motions``. What is
scored is a *band*: the region's reference-frame voxels, which should land inside the
frame-k hull, and, given the reference hull, the empty voxels just around the region,
which should land outside it (voxels of the hull outside the region belong to other
segments and are left out). The score is the agreement ``1 - mean (s - v)^2`` of the
sampled hull s with those values v. Coarse stages use ``config.score_mode`` (nearest) on
the hull as given; fine stages ``config.fine_mode`` (trilinear) on hulls blurred by
``config.fine_blur_voxels``, smooth below the voxel size. Candidates are listed nearest the
initial guess first, so ties (plateaus of the score) keep the guess; the best few distinct
coarse candidates are refined. ``refine_motion`` polishes a motion against a segment's
whole voxel set; ``track_motions`` runs frame after frame, each started from the one before.

Accuracy is bounded by the hull, not the search: on hulls sampled at voxel centres the
best score sits up to a few degrees off the truth for thin segments a few voxels across
(the reference hull's aliasing is fixed, so the bias repeats over frames); on
anti-aliased (fractional) hulls the same searches reach about 0.1 degree on the toy, but
still about a degree on limbs 4-5 voxels across, and the best score sits there even for
the true occupancy of the meshes: the grid itself is the limit. ``refine_subvoxel``
therefore refines 1-2 point motions last against hulls carved from the silhouettes
``config.subvoxel_factor`` times finer, in a box around the segment only (the presets at
1 cm: 0.5-1.5 degrees at worst -> 0.14-0.77).

Layout, one concept per file; a file imports only files above it (one way), and the
package only modules below it in the house (``scoring``, ``hull``, ``motion``, ``grid``)::

    file         concept                                          imports (package | house)
    config.py    MotionSearchConfig                               - | errors, scoring
    grids.py     candidate sets: signed ranges, balls, cubes,     - | errors
                 the SO(3) grid (so3_grid)
    points.py    the points alone: present rows, robust_kabsch,   - | errors, motion, scoring
                 region_near_points
    scorer.py    _Scorer: band and empty shell, blurred hulls,    config | errors, grid, motion, scoring
                 coarse and fine scores, checks of the inputs
    stencils.py  distinct starts; rotation and 6-D stencils       config, scorer | motion
    solvers.py   search_axis, search_point, search_free,          config, grids, points, scorer, stencils | motion
                 the >= 3 point solver
    dispatch.py  estimate_motion, refine_motion, score_motion     config, points, scorer, solvers, stencils | grid
    subvoxel.py  refine_subvoxel on hulls carved finer            config, dispatch, points, scorer | hull, grid
    tracking.py  track_motions over a sequence                    config, dispatch, subvoxel | hull, scoring

Every name the single module ``motion_search.py`` held is importable from here.
"""

# the private names too: segmentation, tools and tests reach some of them through this package
from .config import MotionSearchConfig
from .dispatch import _refine, estimate_motion, refine_motion, score_motion  # noqa: F401
from .grids import _PHI, _PSI, _ball, _cube, _quaternion_to_matrix, _signed_range, _so3_grid, so3_grid  # noqa: F401
from .points import _present_points, region_near_points, robust_kabsch  # noqa: F401
from .scorer import (  # noqa: F401
    _BLUR_CACHE_SIZE,
    _BLURRED,
    _band,
    _blur,
    _blur_uncached,
    _check_hull,
    _check_init,
    _pick,
    _Scorer,
)
from .solvers import _align, _solve_many_points, search_axis, search_free, search_point  # noqa: F401
from .stencils import _distinct_best, _stencil_free, _stencil_rotation  # noqa: F401
from .subvoxel import _box_around, _subvoxel_band, refine_subvoxel  # noqa: F401
from .tracking import track_motions

__all__ = [
    "MotionSearchConfig",
    "estimate_motion",
    "refine_motion",
    "refine_subvoxel",
    "region_near_points",
    "robust_kabsch",
    "score_motion",
    "search_axis",
    "search_free",
    "search_point",
    "so3_grid",
    "track_motions",
]
