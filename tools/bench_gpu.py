"""Benchmark every stage on a CUDA device against the CPU, in one run: the script to run when a GPU is at hand.

Four measurements, each computed on both devices from the same inputs, the results compared
before the times are trusted:

- the visual hull (``hull.carve``) of the humanoid's 8 ring cameras on a cubic grid (256^3);
- ``score_rigid_motions`` of K candidate motions of V region points, ``nearest`` and ``trilinear``;
- ``connected_components`` of a body-like volume, 6- and 26-connected;
- the ``humanoid`` preset end to end (``pipeline.run``, 12 cameras, 20 frames), with its mean IoU
  on each device (the motion searches take the same steps, so the figures agree to float rounding).

Each kernel is timed best of ``--repeats`` with the device synchronised around every call; the
ratio column is CPU seconds over device seconds, measured in this process. Without a CUDA device
``--device cpu`` runs the same script CPU against CPU (the tests run it so, ``--quick``).

    python tools/bench_gpu.py [--device cuda] [--quick] [--repeats 3] [--threads N] [--skip-pipeline]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the other benchmarks' scenes

from bench_labelling import body  # noqa: E402
from bench_scoring import ORIGIN, VOXEL, problem  # noqa: E402

from torchseg import pipeline  # noqa: E402
from torchseg.config import load  # noqa: E402
from torchseg.evaluate import score_run  # noqa: E402
from torchseg.grid import VoxelGrid  # noqa: E402
from torchseg.hull import HullConfig, carve  # noqa: E402
from torchseg.labelling import connected_components  # noqa: E402
from torchseg.scoring import score_rigid_motions  # noqa: E402
from torchseg.synthetic import make_scene  # noqa: E402

CAMERAS = [0, 1, 3, 4, 6, 7, 9, 10]  # 8 of the humanoid's 12, as bench_hull.py


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def best_seconds(fn, device: torch.device, repeats: int) -> float:
    """Best wall time of ``fn()`` over ``repeats`` calls, after one untimed call (kernel set-up, caches)."""
    fn()
    _sync(device)
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        _sync(device)
        best = min(best, time.perf_counter() - start)
    return best


def _once(fn, device: torch.device):
    """``fn()`` and its wall time, the device synchronised."""
    _sync(device)
    start = time.perf_counter()
    out = fn()
    _sync(device)
    return out, time.perf_counter() - start


def hull_case(device: torch.device, n: int):
    """(name, call on a device, check of the two results) for carving the humanoid's first frame on n^3."""
    syn = make_scene("humanoid", size="full", frames=1)
    cams, sil = syn.scene.cameras.select(CAMERAS), syn.scene.silhouettes[:1, CAMERAS]
    lo, hi = (torch.tensor(b, dtype=torch.float64) for b in syn.scene.bounds)
    side = float((hi - lo).max())
    grid = VoxelGrid(tuple(float(v) for v in (lo + hi) / 2 - side / 2), side / n, (n, n, n))
    config = HullConfig()
    inputs = {d: (cams.to(d), sil.to(d)) for d in (torch.device("cpu"), device)}

    def on(d):
        return lambda: carve(*inputs[d], grid, config)

    def check(a, b):
        # the projections round apart at a voxel whose centre falls on a silhouette's pixel edge: a handful
        differ, occupied = int((a.cpu() != b.cpu()).sum()), int(a.sum())
        return differ <= max(1, occupied // 10_000), f"{differ} of {occupied} occupied voxels differ"

    return f"hull {n}^3 x {len(CAMERAS)} cameras", on, check


def scoring_case(device: torch.device, V: int, K: int, mode: str):
    points, R, t, occ = problem(V, K)
    inputs = {d: (points.to(d), R.to(d), t.to(d), occ.to(d)) for d in (torch.device("cpu"), device)}

    def on(d):
        p, r, tt, o = inputs[d]
        return lambda: score_rigid_motions(p, r, tt, o, ORIGIN, VOXEL, mode=mode)

    def check(a, b):
        # float32 sums in another order, and for nearest a point or two on a cell face rounded apart (1/V each)
        worst = float((a.cpu().double() - b.cpu().double()).abs().max())
        return worst <= max(1e-4, 3 / V), f"largest score difference {worst:.1e}"

    return f"scoring {mode} V={V} K={K}", on, check


def labelling_case(device: torch.device, n: int, connectivity: int):
    mask = body(n)
    inputs = {d: mask.to(d) for d in (torch.device("cpu"), device)}

    def on(d):
        return lambda: connected_components(inputs[d], connectivity)

    def check(a, b):
        same = a[1] == b[1] and torch.equal(a[0].cpu(), b[0].cpu())
        return same, f"{a[1]} and {b[1]} components" + ("" if same else ", labels differ")

    return f"labelling body {n}^3 {connectivity}-conn", on, check


def pipeline_case(device: torch.device, size: str, frames: int):
    syn = make_scene("humanoid", size=size, frames=frames)

    def on(d):
        config = load(None, [f"hull.voxel_size={syn.voxel_size}", f"device={d}"])
        return lambda: pipeline.run(syn.scene, config)

    def check(a, b):
        ious = [score_run(r, syn.truth)["mean_iou"] for r in (a, b)]
        close = abs(ious[0] - ious[1]) <= 0.005
        return close, f"mean IoU {ious[0]:.3f} on the CPU, {ious[1]:.3f} on the device"

    return f"humanoid ({size}) {frames} frames end to end", on, check


def _warm_pipeline(device: torch.device) -> None:
    """One small run first: imports, kernel set-up and the device's context are not timed."""
    warm = make_scene("arm", "small", frames=3)
    pipeline.run(warm.scene, load(None, [f"hull.voxel_size={warm.voxel_size}", f"device={device}"]))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda", help="the device compared with the CPU (cpu: a smoke run)")
    parser.add_argument("--quick", action="store_true", help="small sizes: a check that the script runs")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    parser.add_argument("--skip-pipeline", action="store_true", help="the kernels only")
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("bench_gpu: no CUDA device here (torch.cuda.is_available() is False); "
              "run it with --device cpu to check the script, or on a machine with a GPU", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    cpu = torch.device("cpu")
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    print(f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads, device {device} ({name}); "
          f"best of {args.repeats}, wall time, the device synchronised around every call")
    if args.quick:
        cases = [hull_case(device, 64), scoring_case(device, 1000, 64, "nearest"),
                 scoring_case(device, 1000, 64, "trilinear"), labelling_case(device, 64, 6)]
        if not args.skip_pipeline:
            cases.append(pipeline_case(device, "small", 4))
    else:
        cases = [hull_case(device, 256), scoring_case(device, 100_000, 1024, "nearest"),
                 scoring_case(device, 100_000, 1024, "trilinear"), scoring_case(device, 10_000, 360, "nearest"),
                 labelling_case(device, 256, 6), labelling_case(device, 256, 26)]
        if not args.skip_pipeline:
            cases.append(pipeline_case(device, "full", 20))
    header = f"{'case':<44} {'cpu s':>9} {str(device) + ' s':>9} {'cpu / device':>13}  check"
    print(header)
    print("-" * len(header))
    failed = 0
    for label, on, check in cases:
        if label.startswith("humanoid"):  # minutes a run: timed once, the timed runs compared
            for d in (cpu, device):
                _warm_pipeline(d)
            (a, t_cpu), (b, t_dev) = _once(on(cpu), cpu), _once(on(device), device)
        else:
            a, b = on(cpu)(), on(device)()
            t_cpu, t_dev = best_seconds(on(cpu), cpu, args.repeats), best_seconds(on(device), device, args.repeats)
        ok, note = check(a, b)
        failed += not ok
        print(f"{label:<44} {t_cpu:9.4f} {t_dev:9.4f} {t_cpu / t_dev:13.2f}  {'ok' if ok else 'DIFFERS'}: {note}",
              flush=True)
    if failed:
        print(f"bench_gpu: {failed} case(s) differ between the CPU and {device}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
