"""Benchmark torchseg.connected_components against scipy.ndimage.label and cc3d.

Volumes: a body-like hull (torso, head, limbs as capsules, a hole through the torso and a few
floating specks, as a visual hull has) and a worst-case serpentine (a one-voxel tube whose path
covers a quarter of the grid, laid across the run axis), at 128^3 and 256^3, 6- and
26-connectivity. Prints best-of-``--repeats`` times (the methods take turns) and ratios against scipy (= 1.0),
measured in this run, after checking that all three give the same labels.

    python tools/bench_labelling.py [--sizes 128 256] [--repeats 5] [--threads 1] [--clock wall|cpu]
"""

from __future__ import annotations

import argparse
import time
from functools import partial

import numpy as np
import torch

from torchseg.labelling import connected_components

_STRUCTURE_RANK = {6: 1, 18: 2, 26: 3}


def _capsules(n: int, capsules: list[tuple[tuple[float, ...], tuple[float, ...], float]]) -> torch.Tensor:
    """Union of capsules (a, b, radius) in the unit cube [0, 1]^3 sampled on an n^3 grid."""
    axis = (torch.arange(n, dtype=torch.float32) + 0.5) / n
    p = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).view(-1, 3)  # (V, 3)
    mask = torch.zeros(p.shape[0], dtype=torch.bool)
    for a, b, radius in capsules:
        a, b = torch.tensor(a), torch.tensor(b)
        ab = b - a
        s = ((p - a) @ ab / ab.dot(ab).clamp_min(1e-12)).clamp(0, 1)
        mask |= (p - a - s[:, None] * ab).norm(dim=1) < radius
    return mask.view(n, n, n)


def body(n: int) -> torch.Tensor:
    """A standing figure along z: torso, head, two arms (one bent), two legs, a hole, specks."""
    mask = _capsules(n, [
        ((0.5, 0.5, 0.42), (0.5, 0.5, 0.64), 0.16),     # torso
        ((0.5, 0.5, 0.84), (0.5, 0.5, 0.86), 0.08),     # head
        ((0.5, 0.5, 0.74), (0.5, 0.5, 0.80), 0.04),     # neck
        ((0.34, 0.5, 0.70), (0.18, 0.5, 0.52), 0.05),   # left upper arm
        ((0.18, 0.5, 0.52), (0.10, 0.34, 0.40), 0.04),  # left forearm
        ((0.66, 0.5, 0.70), (0.84, 0.55, 0.72), 0.05),  # right arm, raised
        ((0.84, 0.55, 0.72), (0.90, 0.62, 0.90), 0.04),
        ((0.42, 0.5, 0.36), (0.38, 0.44, 0.05), 0.07),  # legs
        ((0.58, 0.5, 0.36), (0.64, 0.56, 0.05), 0.07),
    ])
    axis = torch.arange(n)
    x, _, z = torch.meshgrid(axis, axis, axis, indexing="ij")
    hole = ((x - 0.5 * n) ** 2 + (z - 0.55 * n) ** 2) < (0.04 * n) ** 2  # a tunnel through the torso
    mask &= ~hole
    rng = np.random.default_rng(0)
    for _ in range(12):  # carving leftovers: single voxels and small blobs apart from the body
        i, j, k = rng.integers(2, n - 4, 3)
        mask[i:i + rng.integers(1, 3), j:j + rng.integers(1, 3), k:k + rng.integers(1, 3)] = True
    return mask


def serpentine(n: int) -> torch.Tensor:
    """One tube of one-voxel width, every voxel on a single path of about n^3 / 4 voxels.

    Even x slices hold a 2-D serpentine (lines along y at even z, joined at alternate ends);
    odd x slices hold one voxel joining consecutive slices at alternately the end and the start.
    """
    mask = torch.zeros(n, n, n, dtype=torch.bool)
    plane = torch.zeros(n, n, dtype=torch.bool)  # (y, z)
    plane[:, 0:n:2] = True
    lines = list(range(0, n, 2))
    for i, z in enumerate(lines[:-1]):
        plane[n - 1 if i % 2 == 0 else 0, z + 1] = True
    last_y = n - 1 if (len(lines) - 1) % 2 == 0 else 0
    ends = ((last_y, lines[-1]), (0, 0))
    mask[0:n:2] = plane
    for x in range(1, n - 1, 2):
        y, z = ends[(x // 2) % 2]
        mask[x, y, z] = True
    return mask


def _best_of(repeats: int, clock, calls: dict) -> dict[str, float]:
    """Best time (ms) of each call; the calls take turns, so that load from elsewhere hits all alike."""
    best = dict.fromkeys(calls, float("inf"))
    for _ in range(repeats):
        for name, call in calls.items():
            t0 = clock()
            call()
            best[name] = min(best[name], (clock() - t0) * 1e3)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument(
        "--threads", type=int, default=1,
        help="torch intra-op threads; 1 (default) matches single-threaded scipy and cc3d; 0: torch's own",
    )
    parser.add_argument(
        "--clock", choices=("wall", "cpu"), default="wall",
        help="wall time, or this process's CPU time (steadier on a shared machine; fair only with 1 thread)",
    )
    args = parser.parse_args()
    import cc3d  # the references, imported here: the volumes above serve other benchmarks without them
    import scipy.ndimage as ndi

    clock = time.perf_counter if args.clock == "wall" else time.process_time
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    threads = torch.get_num_threads()
    print(f"torch {torch.__version__}, {threads} threads; best of {args.repeats}, {args.clock} time in ms")
    header = f"{'volume':<12}{'n':>5}{'conn':>5}{'fg %':>7}{'comps':>7}{'scipy':>9}{'torch':>9}{'cc3d':>9}"
    header += f"{'torch/scipy':>13}{'cc3d/scipy':>12}"
    print(header)
    for n in args.sizes:
        for name, make in (("body", body), ("serpentine", serpentine)):
            mask = make(n)
            array = mask.numpy()
            for conn in (6, 26):
                structure = ndi.generate_binary_structure(3, _STRUCTURE_RANK[conn])
                ref, count = ndi.label(array, structure)
                labels, n_torch = connected_components(mask, conn)
                ours_cc3d = cc3d.connected_components(array, connectivity=conn)
                if n_torch != count or not np.array_equal(labels.numpy(), ref):
                    raise SystemExit(f"torch disagrees with scipy on {name} {n}^3, connectivity {conn}")
                if not np.array_equal(ours_cc3d, ref):
                    raise SystemExit(f"cc3d disagrees with scipy on {name} {n}^3, connectivity {conn}")
                t = _best_of(args.repeats, clock, {
                    "scipy": partial(ndi.label, array, structure),
                    "torch": partial(connected_components, mask, conn),
                    "cc3d": partial(cc3d.connected_components, array, connectivity=conn),
                })
                t_scipy, t_torch, t_cc3d = t["scipy"], t["torch"], t["cc3d"]
                print(
                    f"{name:<12}{n:>5}{conn:>5}{100 * array.mean():>7.2f}{count:>7}"
                    f"{t_scipy:>9.1f}{t_torch:>9.1f}{t_cc3d:>9.1f}"
                    f"{t_torch / t_scipy:>13.2f}{t_cc3d / t_scipy:>12.2f}"
                )


if __name__ == "__main__":
    main()
