"""Benchmark of score_rigid_motions and of the motion searches that use it.

Prints candidate-voxel evaluations per second for V region points and K candidate
motions, for a loop over candidates vectorised over the points in numpy (what a user
writes first: the baseline of the ratios), the batched eager ``nearest`` kernel, the fused
``torch.compile`` kernel (its first-call compile time reported apart) and ``trilinear``
through ``grid_sample``, all in one run on one machine; then the per-frame cost of the
real searches (2, 1 and 0 points, refinement) on the ``arm`` and ``arm_hand`` presets.

    python tools/bench_scoring.py [--threads N] [--quick] [--no-compile]
"""

from __future__ import annotations

import argparse
import math
import time
from functools import partial

import numpy as np
import torch

from torchseg.motion import axis_angle_to_matrix
from torchseg.scoring import score_rigid_motions

VOXEL = 0.01
SHAPE = (96, 96, 96)
ORIGIN = (0.0, 0.0, 0.0)
SLOW_SECONDS = 1.5  # slow methods are timed on a subset of candidates of about this cost


def numpy_loop(points: np.ndarray, R: np.ndarray, t: np.ndarray, occ: np.ndarray) -> np.ndarray:
    """One candidate at a time, numpy over the points."""
    origin = np.asarray(ORIGIN)
    shape = np.asarray(occ.shape)
    out = np.empty(len(R))
    for k in range(len(R)):
        idx = np.round((points @ R[k].T + t[k] - origin) / VOXEL).astype(np.int64)
        inside = ((idx >= 0) & (idx < shape)).all(1)
        hit = occ[idx[inside, 0], idx[inside, 1], idx[inside, 2]]
        out[k] = hit.sum() / len(points)
    return out


def problem(V: int, K: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    centre = torch.tensor(SHAPE, dtype=torch.float32) * VOXEL / 2
    axes = torch.tensor([0.35, 0.25, 0.2]) * SHAPE[0] * VOXEL
    grid = torch.stack(torch.meshgrid(*[torch.arange(n) * VOXEL for n in SHAPE], indexing="ij"), -1)
    occ = (((grid - centre) / axes).square().sum(-1) <= 1)
    direction = torch.randn(V, 3, generator=g)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    radius = torch.rand(V, 1, generator=g) ** (1 / 3)
    points = centre + direction * radius * axes * 0.9
    R = axis_angle_to_matrix(torch.randn(K, 3, generator=g) * math.radians(10))
    t = centre - R @ centre + torch.randn(K, 3, generator=g) * 2 * VOXEL
    return points, R, t, occ


def timed(fn, repeats: int = 2) -> float:
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def bench_scoring(sizes, use_compile: bool) -> None:
    print(f"\nscore_rigid_motions: evaluations/s (candidate x point), grid {SHAPE}, "
          f"{torch.get_num_threads()} torch thread(s)")
    if use_compile:
        points, R, t, occ = problem(1000, 64)
        start = time.perf_counter()
        score_rigid_motions(points, R, t, occ, ORIGIN, VOXEL, backend="compiled")
        score_rigid_motions(points, R, t, occ, ORIGIN, VOXEL, backend="compiled", values=torch.ones(1000))
        print(f"  first calls of backend='compiled' (torch.compile of the overlap and agreement kernels, "
              f"once per process and dtype): "
              f"{time.perf_counter() - start:.1f} s")
    print(f"  {'V':>7} {'K':>6}  {'method':<28} {'evals/s':>10} {'x loop':>7}  checked")
    for V, K in sizes:
        points, R, t, occ = problem(V, K)
        pn, Rn, tn, occn = points.numpy().astype(np.float64), R.numpy(), t.numpy(), occ.numpy()
        k_loop = max(4, min(K, int(SLOW_SECONDS * 2e7 / V)))
        loop_time = timed(partial(numpy_loop, pn, Rn[:k_loop], tn[:k_loop], occn), 1)
        loop_rate = k_loop * V / loop_time
        reference = numpy_loop(pn, Rn[:k_loop], tn[:k_loop], occn)
        rows = [("numpy loop over candidates" + ("" if k_loop == K else f" ({k_loop} of K)"), loop_rate, "")]
        eager = None
        for name, kwargs in (("nearest, eager", {}), ("nearest, compiled", {"backend": "compiled"})):
            if name.endswith("compiled") and not use_compile:
                continue
            # best of 5: a call takes 10-100 ms, where one page fault or a busy core shows
            seconds = timed(partial(score_rigid_motions, points, R, t, occ, ORIGIN, VOXEL, **kwargs), 5)
            scores = score_rigid_motions(points, R, t, occ, ORIGIN, VOXEL, **kwargs)
            eager = scores if eager is None else eager
            # float32 against the float64 loop: a few points on cell faces may round apart
            ok = np.abs(scores[:k_loop].numpy() - reference).max() <= 3 / V
            rows.append((name, K * V / seconds, "= loop" if ok else "DIFFERS"))
        k_tri = max(4, min(K, int(SLOW_SECONDS * 3e7 / V)))
        seconds = timed(partial(score_rigid_motions, points, R[:k_tri], t[:k_tri], occ, ORIGIN, VOXEL,
                                mode="trilinear"))
        rows.append(("trilinear, grid_sample" + ("" if k_tri == K else f" ({k_tri} of K)"), k_tri * V / seconds, ""))
        for name, rate, note in rows:
            print(f"  {V:>7} {K:>6}  {name:<28} {rate:>10.3g} {rate / loop_rate:>7.1f}  {note}")


def bench_searches(backends) -> None:
    from torchseg.hull import HullConfig, Views, carve, scene_grid
    from torchseg.motion_search import MotionSearchConfig, region_near_points
    from torchseg.synthetic import make_scene

    print("\nmotion searches on the presets (size='small', 2 cm voxels): ms per frame, frames 1..F-1 "
          "each started from the true motion of the frame before")
    print(f"  {'preset':<9} {'segment':<10} {'search':<30} {'V':>5} " + " ".join(f"{b:>10}" for b in backends))
    for preset in ("arm", "arm_hand"):
        syn = make_scene(preset, size="small", seed=0)
        scene, truth = syn.scene, syn.truth
        grid = scene_grid(scene, HullConfig(voxel_size=syn.voxel_size))
        hulls = carve(scene.cameras, scene.silhouettes, grid)
        labels = truth.labels(grid)
        centres = grid.centres()
        ref_hull = hulls[scene.reference_frame]
        views = Views(scene.cameras, scene.silhouettes)
        F = scene.frames
        cases = []
        for s, name in enumerate(truth.segment_names):
            ids = (truth.point_segment == s).nonzero().squeeze(1)
            region = centres[(labels == s + 1) & ref_hull]
            points = truth.points3d[:, ids]
            if len(ids) >= 2:
                cases.append((name, "2 points, axis search", region, points[:, :2], "estimate"))
                cases.append((name, "2 points, sub-voxel refine (3x)", region, points[:, :2], "subvoxel"))
            if len(ids) >= 1:
                near = centres[ref_hull][region_near_points(centres[ref_hull], points[0, :1], 0.1)]
                cases.append((name, "1 point, near region", near, points[:, :1], "estimate"))
                cases.append((name, "1 point, refine on segment", region, points[:, :1], "refine"))
                cases.append((name, "1 point, sub-voxel refine (3x)", region, points[:, :1], "subvoxel"))
            if preset == "arm_hand" and name == "hand":
                cases.append((name, "0 points, 6-DoF search", region, points[:, :0], "estimate"))
                cases.append((name, "0 points, 6-DoF refine", region, points[:, :0], "refine"))
        for name, label, region, points, kind in cases:
            s = truth.segment_names.index(name)
            cells = []
            for backend in backends:
                config = MotionSearchConfig(backend=backend)
                run = partial(_search_frames, kind, truth.motions[s], points, region, hulls, grid, config, ref_hull,
                              views)
                cells.append(timed(run, 1) / (F - 1) * 1000)
            print(f"  {preset:<9} {name:<10} {label:<30} {region.shape[0]:>5} "
                  + " ".join(f"{c:>10.1f}" for c in cells))


def _search_frames(kind, motions, points, region, hulls, grid, config, ref_hull, views) -> None:
    """Frames 1..F-1: searched from the true previous motion, or refined from the true motion (on the grid, or
    on hulls carved finer around the region: the carving included)."""
    from torchseg.motion_search import estimate_motion, refine_motion, refine_subvoxel

    if kind == "subvoxel":
        refine_subvoxel(region, motions, views, grid, 0, config, points[0], points)
        return
    for k in range(1, hulls.shape[0]):
        if kind == "estimate":
            estimate_motion(points[0], points[k], region, hulls[k], grid, motions[k - 1], config, ref_hull)
        else:
            refine_motion(region, hulls[k], grid, motions[k], config, ref_hull=ref_hull,
                          ref_points=points[0], cur_points=points[k])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--quick", action="store_true", help="V = 1e4 only")
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile backend")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    sizes = [(10_000, 360), (10_000, 4096)] + ([] if args.quick else [(100_000, 360), (100_000, 4096)])
    bench_scoring(sizes, not args.no_compile)
    bench_searches(["eager"] + ([] if args.no_compile else ["compiled"]))


if __name__ == "__main__":
    main()
