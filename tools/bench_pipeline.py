"""End-to-end benchmark: seconds per stage of ``pipeline.run`` on synthetic presets.

    python tools/bench_pipeline.py                    # arm and humanoid, full size
    python tools/bench_pipeline.py --presets arm --size small --device cpu

Prints, per preset, the seconds of each stage (hull, triangulation, segmentation,
kinematics) and its share of the run, plus the accuracy against the ground truth, so a
speed-up that costs accuracy shows in the same table. Scene generation is not timed.
"""

from __future__ import annotations

import argparse
import time

import torch

from torchseg import pipeline
from torchseg.config import load
from torchseg.evaluate import score_run
from torchseg.synthetic import make_scene


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="*", default=["arm", "humanoid"])
    p.add_argument("--size", default="full", choices=("small", "full"))
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {a.device}, size {a.size}")
    header = f"{'preset':<10} {'stage':<14} {'seconds':>8} {'share':>6}"
    print(header)
    print("-" * len(header))
    warm = make_scene("arm", "small")  # first calls pay for imports and kernel set-up: not timed
    pipeline.run(warm.scene, load(None, [f"hull.voxel_size={warm.voxel_size}", f"device={a.device}"]))
    for name in a.presets:
        syn = make_scene(name, a.size)
        config = load(None, [f"hull.voxel_size={syn.voxel_size}", f"device={a.device}"])
        t0 = time.perf_counter()
        result = pipeline.run(syn.scene, config)
        total = time.perf_counter() - t0
        for stage, seconds in result.timings.items():
            print(f"{name:<10} {stage:<14} {seconds:8.2f} {seconds / total:6.1%}")
        print(f"{name:<10} {'total':<14} {total:8.2f} {1:6.1%}")
        acc = score_run(result, syn.truth)
        print(f"{name:<10} grid {'x'.join(map(str, result.grid.shape))}, {int(result.hulls[0].sum())} hull voxels, "
              f"{len(result.segmentation.segment_ids)} segments; mean IoU {acc['mean_iou']:.3f}, "
              f"ambiguous {100 * acc['ambiguous_fraction']:.1f}%, max motion error "
              f"{acc['max_rotation_deg']:.2f} deg / {acc['max_translation_mm']:.1f} mm, ARI {acc['cluster_ari']:.3f}")


if __name__ == "__main__":
    main()
