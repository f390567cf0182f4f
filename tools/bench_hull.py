"""Benchmark the visual hull: plain numpy vs torch dense vs torch coarse-to-fine.

Silhouettes of the synthetic humanoid (``make_scene("humanoid", size="full")``: 640x480,
8 of its 12 ring cameras) carved on cubic 128^3 and 256^3 grids around the body. The numpy
baseline is what a user writes first: all voxel centres at once, a loop over the cameras,
float32. Each method runs ``--repeats`` times taking turns; the table shows the best time,
the ratio against numpy measured in this run, and the peak memory above the start of one
more call (the resident high-water mark on CPU, ``torch.cuda.max_memory_allocated`` on CUDA).
The three results are compared before timing.

    python tools/bench_hull.py [--sizes 128 256] [--repeats 3] [--frames 1] [--device cpu]
                               [--threads N] [--distortion] [--clock auto|wall|cpu]
"""

from __future__ import annotations

import argparse
import ctypes
import time

import numpy as np
import torch

from torchseg.grid import VoxelGrid
from torchseg.hull import HullConfig, _carve_coarse_to_fine, carve, carve_dense
from torchseg.synthetic import make_scene

_LIBC = ctypes.CDLL("libc.so.6")  # glibc: the memory figures are Linux-only
CAMERAS = [0, 1, 3, 4, 6, 7, 9, 10]  # 8 of the humanoid's 12: four per ring
DISTORTION = (-0.12, 0.03, 0.0005, -0.0005, 0.0)


def carve_numpy(K, R, t, dist, resolution, silhouettes, origin, voxel_size, shape, min_views=2, max_out=0):
    """Visual hull (X, Y, Z) bool of one frame, silhouettes (C, H, W) bool, in vectorised numpy."""
    axes = [o + voxel_size * np.arange(n, dtype=np.float32) for o, n in zip(origin, shape, strict=True)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    n_seen = np.zeros(len(centres), dtype=np.int16)
    n_out = np.zeros(len(centres), dtype=np.int16)
    for c in range(len(K)):
        Xc = centres @ R[c].T + t[c]
        z = Xc[:, 2]
        x, y = Xc[:, 0] / z, Xc[:, 1] / z
        k1, k2, p1, p2, k3 = dist[c][:5]
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        u = np.rint(K[c, 0, 0] * xd + K[c, 0, 1] * yd + K[c, 0, 2])
        v = np.rint(K[c, 1, 1] * yd + K[c, 1, 2])
        w, h = resolution[c]
        seen = (z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
        inside = np.zeros(len(centres), dtype=bool)
        inside[seen] = silhouettes[c, v[seen].astype(np.int64), u[seen].astype(np.int64)]
        n_seen += seen
        n_out += seen & ~inside
    return ((n_seen >= min_views) & (n_out <= max_out)).reshape(shape)


class PeakMemory:
    """Peak memory (MiB) above the level at entry: CUDA allocator, else the kernel's resident high-water mark."""

    def __init__(self, device: torch.device):
        self.device = device
        self.peak = float("nan")

    def __enter__(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            self.start = torch.cuda.memory_allocated()
        else:
            _LIBC.malloc_trim(0)  # release freed heap now, not in the middle of the call
            try:  # "5" resets VmHWM to the current resident set (Linux >= 4.0)
                with open("/proc/self/clear_refs", "w") as f:
                    f.write("5")
                self.start = _status_kib("VmRSS")
            except OSError:
                self.start = None
        return self

    def __exit__(self, *exc):
        if self.device.type == "cuda":
            torch.cuda.synchronize()
            self.peak = (torch.cuda.max_memory_allocated() - self.start) / 2**20
        elif self.start is not None:
            self.peak = (_status_kib("VmHWM") - self.start) / 2**10


def _status_kib(key: str) -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(key + ":"))


def _return_freed_memory() -> None:
    """Serve every allocation over 64 KiB by mmap so that freeing it lowers the resident set (glibc)."""
    _LIBC.mallopt(-3, 1 << 16)  # M_MMAP_THRESHOLD; setting it also stops glibc from raising it


def timed(fn, device, clock):
    if device.type == "cuda":
        torch.cuda.synchronize()
    start = clock()
    out = fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return clock() - start, out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--frames", type=int, default=1, help="frames carved per call (numpy loops over them)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--distortion", action="store_true", help=f"give every camera the distortion {DISTORTION}")
    parser.add_argument("--clock", choices=["auto", "wall", "cpu"], default="auto",
                        help="cpu: process time, steadier on a shared machine; auto: cpu on CPU, wall on CUDA")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    clock_name = ("wall" if device.type == "cuda" else "cpu") if args.clock == "auto" else args.clock
    clock = time.perf_counter if clock_name == "wall" else time.process_time

    syn = make_scene("humanoid", size="full", frames=max(args.frames, 1),
                     distortion=DISTORTION if args.distortion else None)
    cams = syn.scene.cameras.select(CAMERAS)
    sil = syn.scene.silhouettes[: args.frames, CAMERAS]  # (F, C, H, W)
    H, W = cams.image_size
    np_cams = [getattr(cams, n).double().numpy().astype(np.float32) for n in ("K", "R", "t", "dist")]
    np_sil = sil.numpy()
    cams_dev, sil_dev = cams.to(device), sil.to(device)
    lo, hi = (np.array(b) for b in syn.scene.bounds)
    side = float((hi - lo).max())
    config = HullConfig()
    lens = "on" if args.distortion else "off"
    print(f"humanoid, {len(cams)} cameras {W}x{H}, {args.frames} frame(s), distortion {lens}, "
          f"device {device}, torch threads {torch.get_num_threads()}; best of {args.repeats}, {clock_name} clock")

    measured = []
    for n in args.sizes:
        grid = VoxelGrid(tuple(float(v) for v in (lo + hi) / 2 - side / 2), side / n, (n, n, n))

        def run_numpy(grid=grid):
            return np.stack([carve_numpy(*np_cams, cams.resolution, np_sil[f], grid.origin, grid.voxel_size,
                                         grid.shape) for f in range(args.frames)])

        methods = {
            "numpy, vectorised (float32)": run_numpy,
            "torch dense": lambda grid=grid: carve_dense(cams_dev, sil_dev, grid, config),
            "torch coarse-to-fine": lambda grid=grid: carve(cams_dev, sil_dev, grid, config),
        }
        dense = carve_dense(cams_dev, sil_dev, grid, config)
        fine, refined = _carve_coarse_to_fine(cams_dev, sil_dev, grid, config)
        baseline = torch.from_numpy(run_numpy())
        assert torch.equal(fine, dense), "coarse-to-fine differs from dense"
        differ = int((baseline != dense.cpu()).sum())
        best = {name: float("inf") for name in methods}
        for _ in range(args.repeats):
            for name, fn in methods.items():
                best[name] = min(best[name], timed(fn, device, clock)[0])
        measured.append((n, methods, best))
        print(f"{n}^3: {int(dense.sum())} occupied voxels, coarse-to-fine tested {refined} voxels one by one "
              f"({100 * refined / grid.numel / args.frames:.1f}% of the grid); numpy differs from torch at {differ} "
              "voxels (float rounding)")

    _return_freed_memory()  # after timing: the page faults it causes would slow every method down
    rows = []
    for n, methods, best in measured:
        base = best["numpy, vectorised (float32)"]
        for name, fn in methods.items():
            with PeakMemory(device) as mem:
                fn()
            rows.append((f"{n}^3", name, best[name], base / best[name], mem.peak))

    print("\n| grid | method | time (s) | speed-up vs numpy | peak memory (MiB) |\n|---|---|---:|---:|---:|")
    for grid, name, seconds, ratio, mib in rows:
        print(f"| {grid} | {name} | {seconds:.3f} | {ratio:.1f}x | {mib:.0f} |")


if __name__ == "__main__":
    main()
