"""Benchmark of ``torchseg.batch``: scenes per hour on Ray with N workers against one after another.

    python tools/bench_batch.py                       # 8 small arm scenes, 2 workers
    python tools/bench_batch.py --scenes 16 --workers 4 --quick

Both runs use torch on one thread per scene (the batch's ``--cpus-per-run 1``), the same
generated scenes and the same config, in this one process: first sequentially
(``run_batch(use_ray=False)``), then on a local Ray runtime of ``--workers`` CPUs, whose
start-up is timed apart. The first Ray batch includes each worker importing torch and
pyvista once, as a real batch pays it (the sequential one pays those imports once, in this
process); a second batch on the same runtime shows the rate of warm workers. Prints
seconds, scenes per hour and the ratio to the sequential run, and checks that both wrote
the same labels.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from torchseg.batch import run_batch
from torchseg.config import load
from torchseg.synthetic import make_scene

QUICK = ["output.animation=false", "output.overlays=false", "output.exports=false", "output.meshes=false"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=8)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--preset", default="arm")
    p.add_argument("--frames", type=int, default=None, help="frames per scene (default: the preset's)")
    p.add_argument("--voxel-size", type=float, default=None, help="hull.voxel_size (default: the preset's)")
    p.add_argument("--quick", action="store_true", help="only the arrays, render.png and report.html per run")
    a = p.parse_args()
    import ray

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="bench_batch.") as tmp:
        root = Path(tmp)
        scenes = []
        for seed in range(a.scenes):
            syn = make_scene(a.preset, "small", seed=seed, frames=a.frames)
            scenes.append(syn.write(root / "scenes" / f"{a.preset}_{seed:03d}"))
        voxel = a.voxel_size or syn.voxel_size
        config = load(None, [f"hull.voxel_size={voxel}", *(QUICK if a.quick else [])])
        print(f"torch {torch.__version__}, ray {ray.__version__}; {a.scenes} scenes {a.preset} small, "
              f"{syn.scene.frames} frames, voxel {voxel} m, outputs {'quick' if a.quick else 'all'}; "
              f"1 torch thread per scene")

        t0 = time.perf_counter()
        rows, _ = run_batch(scenes, root / "sequential", config, use_ray=False, quiet=True)
        sequential = time.perf_counter() - t0
        assert all(r["status"] == "done" for r in rows), rows

        t0 = time.perf_counter()
        ray.init(num_cpus=a.workers, include_dashboard=False, logging_level="warning")
        startup = time.perf_counter() - t0
        on_ray = []
        for out in ("ray", "ray_warm"):  # the second batch finds the workers' imports done
            t0 = time.perf_counter()
            rows, _ = run_batch(scenes, root / out, config, use_ray=True, cpus_per_run=1, quiet=True)
            on_ray.append(time.perf_counter() - t0)
            assert all(r["status"] == "done" for r in rows), rows
        ray.shutdown()
        same = all(np.array_equal(np.load(root / "ray" / s.name / "segmentation.npz")["labels"],
                                  np.load(root / "sequential" / s.name / "segmentation.npz")["labels"])
                   for s in scenes)

    header = f"{'mode':<28} {'seconds':>8} {'scenes/hour':>12} {'ratio':>6}"
    print(header)
    print("-" * len(header))
    for mode, seconds in (("sequential", sequential), (f"ray, {a.workers} workers", on_ray[0]),
                          (f"ray, {a.workers} workers + start-up", on_ray[0] + startup),
                          (f"ray, {a.workers} warm workers", on_ray[1])):
        print(f"{mode:<28} {seconds:8.1f} {3600 * a.scenes / seconds:12.0f} {sequential / seconds:6.2f}")
    print(f"ray start-up {startup:.1f} s; labels equal in both runs: {same}")


if __name__ == "__main__":
    main()
