"""Benchmark long captures: seconds per frame and peak resident memory at 20, 80 and 300 frames.

The humanoid preset (12 cameras on two rings; ``make_scene("humanoid", size, frames=F)``: the same
motion spread over F frames) is generated and segmented at each frame count, each in a fresh process
so that its peak resident set is its own. Seconds per frame are the pipeline's (``pipeline.run``,
hull to kinematics, without writing the run folder) over the frames; the ratio column is against the
first frame count, measured in this run. Peak memory is the process's resident high-water mark
during the run (VmHWM), the scene (its silhouettes) included; "scene" is the resident set before the
run starts.

    python tools/bench_scale.py [--frames 20 80 300] [--size small|full] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time


def _status_mib(key: str) -> float:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(key + ":")) / 1024


def child(frames: int, size: str) -> dict:
    """One run of ``frames`` frames in this process: its figures."""
    from torchseg import pipeline
    from torchseg.config import load
    from torchseg.synthetic import make_scene

    syn = make_scene("humanoid", size=size, frames=frames)
    config = load(None, [f"hull.voxel_size={syn.voxel_size}"])
    scene_mib = _status_mib("VmRSS")
    start = time.perf_counter()
    result = pipeline.run(syn.scene, config)
    seconds = time.perf_counter() - start
    stored = result.hulls.nbytes  # the dense tensor before FrameStore
    return {"frames": frames, "seconds": seconds, "timings": result.timings, "grid": list(result.grid.shape),
            "segments": len(result.segmentation.segment_ids), "scene_mib": scene_mib,
            "peak_mib": _status_mib("VmHWM"), "hull_store_mib": stored / 2**20}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, nargs="+", default=[20, 80, 300])
    parser.add_argument("--size", choices=["small", "full"], default="small",
                        help="small: 320x240, 2 cm voxels; full: 640x480, 1 cm")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of each run")
    parser.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    if args.child is not None:
        print(json.dumps(child(args.child, args.size)))
        return
    print(f"humanoid ({args.size}), 12 cameras, torch threads {args.threads}; one process per frame count")
    rows = []
    for frames in args.frames:
        out = subprocess.run([sys.executable, __file__, "--child", str(frames), "--size", args.size,
                              "--threads", str(args.threads)], capture_output=True, text=True, check=True)
        row = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append(row)
        t = row["timings"]
        print(f"{frames} frames: {row['seconds']:.1f} s (hull {t['hull']:.1f}, segmentation {t['segmentation']:.1f}),"
              f" grid {'x'.join(map(str, row['grid']))}, {row['segments']} segments", flush=True)
    base = rows[0]["seconds"] / rows[0]["frames"]
    print("\n| frames | s / frame | vs first | hull s / frame | peak memory (MiB) | scene (MiB) | hulls stored (MiB) |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for row in rows:
        spf = row["seconds"] / row["frames"]
        stored = f"{row['hull_store_mib']:.1f}"
        print(f"| {row['frames']} | {spf:.2f} | {spf / base:.2f} | {row['timings']['hull'] / row['frames']:.2f} | "
              f"{row['peak_mib']:.0f} | {row['scene_mib']:.0f} | {stored} |")


if __name__ == "__main__":
    main()
