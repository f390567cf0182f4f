"""The method end to end: ``run(scene, config) -> RunResult``, no I/O.

1. visual hull of every frame (``hull``),
2. 3-D tracks of the observation points (``triangulation``); two points' tracks exchanged in some
   frames are swapped back (``identity_switches``),
3. frame after frame from the reference: point clusters by rigidity (``clustering``),
   each segment's rigid motion (``motion_search``), the reference volume segmented by
   the voxels that move consistently with each segment (``segmentation``); after the
   last frame, the motions are refined against each segment's final own voxels,
4. every motion checked against the hulls, the points and its neighbouring frames: a per-frame
   confidence, and a motion the evidence cannot support flagged and replaced (``motion_check``),
5. joints and the kinematic tree (``kinematics``).
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import torch

from . import clustering, framestore, hull, identity_switches, kinematics, motion_check, segmentation, triangulation
from .clustering import PointClusters
from .config import Config
from .errors import SceneError, ShapeError, TorchsegWarning
from .grid import VoxelGrid
from .kinematics import Kinematics
from .scene import Scene
from .segmentation import Segmentation
from .triangulation import Tracks

#: progress(stage, done, total): called as each stage advances
Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class RunResult:
    """Everything a run computed (the run folder is written from this)."""

    scene: Scene
    config: Config
    grid: VoxelGrid
    hulls: framestore.FrameStore
    """frame -> (X, Y, Z) bool visual hull of every frame (``hulls[k]``; kept bit-packed and cropped)"""
    tracks: Tracks
    clusters: PointClusters
    segmentation: Segmentation
    kinematics: Kinematics
    history: tuple[dict, ...]
    """per folded frame: frame, ambiguous_voxels, unassigned_voxels, segments, seconds"""
    timings: dict[str, float]
    """seconds per stage"""
    warnings: tuple[str, ...] = ()
    """every fault the run met and worked around (a view left out, a fallback taken), once each, in order"""


def run(scene: Scene, config: Config | None = None, progress: Progress | None = None) -> RunResult:
    """Segment ``scene`` into rigid segments, their motions over every frame and their joints.

    Every ``TorchsegWarning`` (and other warning from torchseg's own modules) raised on the way is
    kept in ``RunResult.warnings`` and raised again once the run is done.
    """
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = _run(scene, config, progress)
    package = __file__.rsplit("/", 1)[0]
    ours = [w for w in caught if issubclass(w.category, TorchsegWarning) or w.filename.startswith(package)]
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    messages = tuple(dict.fromkeys(str(w.message) for w in ours))
    return dataclasses.replace(result, warnings=messages)


def _run(scene: Scene, config: Config | None, progress: Progress | None) -> RunResult:
    if not isinstance(scene, Scene):
        raise ShapeError(f"scene: expected a torchseg.Scene, got {type(scene).__name__}")
    config = config or Config()
    progress = progress or (lambda stage, done, total: None)
    scene = scene.to(torch.device(config.device))
    timings: dict[str, float] = {}
    ref, F = scene.reference_frame, scene.frames

    with _timed(timings, "hull"):
        grid = hull.scene_grid(scene, config.hull)
        scene = hull.screen_views(scene, grid, config.hull)  # missing and disagreeing views abstain
        # frame -> (X, Y, Z) hull and fractions, kept compact; the grid cropped to what any frame occupies
        grid, hulls, fractions = framestore.carve_frames(scene, grid, config.hull)
    progress("hull", 1, 1)

    with _timed(timings, "triangulation"):
        tracks = triangulation.scene_tracks(scene, config.triangulation)  # (F, N, 3)
        # two points' tracks exchanged in some frames (a tracker's identity switch) are swapped back, with a warning
        tracks, _ = identity_switches.repair_switches(tracks, config.identity_switches, config.clustering)
    progress("triangulation", 1, 1)

    with _timed(timings, "segmentation"):
        clusters = clustering.cluster_points(tracks, [], ref, config.clustering, last=False)
        state = segmentation.start(hulls[ref], grid, tracks, ref, clusters.clusters,
                                   fractions[ref] if fractions is not None else None)
        framestore.compact_state(state, fractions.levels if fractions is not None else None)
        history = []
        order = segmentation.frame_order(F, ref)
        for done, k in enumerate(order, start=1):
            t0 = time.perf_counter()
            # after the last frame, a point still open for several clusters joins the one it clearly fits best
            clusters = clustering.update_clusters(clusters, tracks, k, config.clustering, last=done == len(order))
            state = segmentation.fold_frame(state, k, hulls[k], clusters.clusters, config.segmentation, config.motion,
                                            fractions[k] if fractions is not None else None)
            if done == len(order):  # every frame's motion again, against the segments' final own voxels
                views = hull.Views(scene.cameras, scene.silhouettes, config.hull, scene.absent)  # finer hulls
                state = segmentation.refine_history(state, config.segmentation, config.motion, views)
            history.append({"frame": k, **segmentation.counts(state), "seconds": time.perf_counter() - t0})
            progress("segmentation", done, len(order))
        if not state.segments:
            raise SceneError(Path(scene.path or scene.name) / "observations.csv", None,
                             "no body segment was found: no observation point is seen by two cameras in enough "
                             f"frames ({len(scene.point_ids)} points in the scene), and no part of the hull is "
                             "left over to be a segment without points")
        seg = segmentation.relabel(segmentation.finish(state, F, config.segmentation))

    if config.motion_check.enabled:
        with _timed(timings, "motion_check"):  # flagged motions are replaced, each said in a warning
            seg, _ = motion_check.check_motions(seg, hulls, grid, tracks, ref, config.motion_check)
        progress("motion check", 1, 1)

    with _timed(timings, "kinematics"):
        kin = kinematics.fit_kinematics(seg.resolved, grid, seg.motions, seg.segment_ids, config=config.kinematics)
    progress("kinematics", 1, 1)

    return RunResult(scene, config, grid, hulls, tracks, clusters, seg, kin, tuple(history), timings)


@contextmanager
def _timed(timings: dict, stage: str):
    t0 = time.perf_counter()
    yield
    timings[stage] = time.perf_counter() - t0
