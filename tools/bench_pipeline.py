"""End-to-end benchmark: seconds per stage of ``pipeline.run`` on synthetic presets.

    python tools/bench_pipeline.py                    # arm and humanoid, full size
    python tools/bench_pipeline.py --presets arm --size small --device cpu
    python tools/bench_pipeline.py --loaded --presets arm chain --size small

Prints, per preset, the seconds of each stage (hull, triangulation, segmentation,
kinematics) and its share of the run, plus the accuracy against the ground truth, so a
speed-up that costs accuracy shows in the same table. Scene generation is not timed.

``--loaded``: the shared-cores case instead. Each preset runs in a fresh process alone,
then in two processes at once (started together), once with torch's own thread count and
once with the ``threads = 0`` choice from the free cores (what ``python -m torchseg.run``
does); prints the seconds and the ratio of the pair's slower run to the one alone.
"""

from __future__ import annotations

import argparse
import multiprocessing
import time

import torch

from torchseg import pipeline
from torchseg.config import load
from torchseg.evaluate import score_run
from torchseg.synthetic import make_scene


def _timed_run(name: str, size: str, device: str, threads: int | None, barrier, results) -> None:
    """In a child process: warm up, wait for the others, then time ``pipeline.run`` of the preset."""
    from torchseg.threads import choose_threads

    syn = make_scene(name, size)
    config = load(None, [f"hull.voxel_size={syn.voxel_size}", f"device={device}"])
    warm = make_scene("arm", "small")
    pipeline.run(warm.scene, load(None, [f"hull.voxel_size={warm.voxel_size}", f"device={device}"]))
    barrier.wait()
    if threads is not None:
        torch.set_num_threads(choose_threads(threads))
    used = torch.get_num_threads()
    t0 = time.perf_counter()
    pipeline.run(syn.scene, config)
    results.put((time.perf_counter() - t0, used))


def _together(count: int, name: str, size: str, device: str, threads: int | None) -> list[tuple[float, int]]:
    """(seconds, threads) of ``count`` runs of the preset started at the same moment, each in its own process."""
    context = multiprocessing.get_context("spawn")
    barrier, results = context.Barrier(count), context.Queue()
    workers = [context.Process(target=_timed_run, args=(name, size, device, threads, barrier, results))
               for _ in range(count)]
    for w in workers:
        w.start()
    out = [results.get() for _ in workers]
    for w in workers:
        w.join()
    return out


def loaded(presets: list[str], size: str, device: str) -> None:
    print(f"{'preset':<10} {'policy':<20} {'threads':>9} {'alone s':>8} {'two at once s':>14} {'ratio':>6}")
    for name in presets:
        for label, threads in (("torch's default", None), ("threads = 0 (free)", 0)):
            (alone, used), = _together(1, name, size, device, threads)
            pair = _together(2, name, size, device, threads)
            slower = max(s for s, _ in pair)
            counts = f"{used}; " + "/".join(str(n) for _, n in pair)
            print(f"{name:<10} {label:<20} {counts:>9} {alone:8.2f} "
                  f"{' / '.join(f'{s:.2f}' for s, _ in pair):>14} {slower / alone:6.2f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="*", default=["arm", "humanoid"])
    p.add_argument("--size", default="full", choices=("small", "full"))
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--loaded", action="store_true", help="two runs at once against one alone (see above)")
    a = p.parse_args()
    if a.loaded:
        loaded(a.presets, a.size, a.device)
        return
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
