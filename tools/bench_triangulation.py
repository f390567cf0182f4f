"""Benchmark torchseg.triangulate: one batched solve against a per-point loop, in one run.

Points in a 0.6 m cube seen by C cameras on a ring (f = 1000 px, 0.5 px noise, 1 % wrong
clicks of 30 px). Rows: the batched call over all F x N points; the same function called
point by point (the loop a naive port would write); a numpy DLT per point (linear only,
no Gauss-Newton, no outlier test: a lower bound on any Python-loop implementation).
Rates are point-views per second (points x cameras seeing them); ratios are against the
per-point loop measured in this run. The loops run on a sample of points and are scaled.

    python tools/bench_triangulation.py [--cameras 8 16] [--points 20000] [--loop-points 200]
                                        [--repeats 3] [--device cpu|cuda] [--threads N]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

from torchseg.cameras import Cameras, look_at
from torchseg.triangulation import TriangulationConfig, triangulate


def ring(C: int, device) -> Cameras:
    a = torch.arange(C, dtype=torch.float64) * 2 * math.pi / C
    eye = torch.stack([2.2 * torch.cos(a), 2.2 * torch.sin(a), 1.0 + 0.6 * (torch.arange(C) % 2)], -1)
    R, t = look_at(eye, torch.tensor([[0.0, 0.0, 0.5]]).double().expand(C, 3), torch.tensor([0.0, 0.0, 1.0]))
    K = torch.tensor([[1000.0, 0, 319.5], [0, 1000.0, 239.5], [0, 0, 1]], dtype=torch.float64).expand(C, 3, 3)
    cams = Cameras(tuple(f"c{i}" for i in range(C)), K.clone(), R, t, torch.zeros(C, 5), ((640, 480),) * C)
    return cams.to(device=device, dtype=torch.float32)


def scene(C: int, P: int, device, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    F = 10
    N = max(1, P // F)
    cams = ring(C, device)
    X = ((torch.rand(F, N, 3, generator=g) - 0.5) * 0.6 + torch.tensor([0.0, 0.0, 0.5])).to(device)
    uv, z = cams.project(X)
    uv = uv + 0.5 * torch.randn(uv.shape, generator=g).to(device)
    wrong = (torch.rand(uv.shape[:3], generator=g) < 0.01).to(device)
    uv = uv + 30.0 * wrong[..., None]
    visible = (z > 0) & cams.in_image(uv)
    visible &= (torch.rand(visible.shape, generator=g) < 0.8).to(device)
    return cams, uv, visible, wrong & visible


def numpy_dlt(K, R, t, uv, used):
    out = np.zeros((uv.shape[1], 3))
    Kinv = np.linalg.inv(K)
    for n in range(uv.shape[1]):  # the per-point loop being measured
        rows = []
        for c in np.nonzero(used[:, n])[0]:
            x = Kinv[c] @ np.array([uv[c, n, 0], uv[c, n, 1], 1.0])
            P = np.hstack([R[c], t[c][:, None]])
            rows += [x[0] * P[2] - P[0], x[1] * P[2] - P[1]]
        h = np.linalg.svd(np.asarray(rows))[2][-1]
        out[n] = h[:3] / h[3]
    return out


def timed(fn, repeats: int, device) -> float:
    best = math.inf
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t0)
    return best


def bench(C: int, args, device, config: TriangulationConfig) -> None:
    """Print the three rows for C cameras."""
    cams, uv, visible, wrong = scene(C, args.points, device)
    F, _, N, _ = uv.shape
    pv_all = int(visible.sum())
    tracks = triangulate(cams, uv, visible, config)  # warm-up, and a sanity figure below
    t_batch = timed(lambda: triangulate(cams, uv, visible, config), args.repeats, device)

    sample = [(f, n) for f in range(F) for n in range(N)][: args.loop_points]
    pv_loop = sum(int(visible[f, :, n].sum()) for f, n in sample)

    def loop():
        for f, n in sample:  # the baseline: one point per call
            triangulate(cams, uv[f : f + 1, :, n : n + 1], visible[f : f + 1, :, n : n + 1], config)

    t_loop = timed(loop, args.repeats, device)
    Kn, Rn, tn = (x.double().cpu().numpy() for x in (cams.K, cams.R, cams.t))
    uvn = uv[0].double().cpu().numpy()[:, : args.loop_points]
    usedn = visible[0].cpu().numpy()[:, : args.loop_points]
    pv_np = int(usedn[:, usedn.sum(0) >= 2].sum())
    t_np = timed(lambda: numpy_dlt(Kn, Rn, tn, uvn, usedn[:, usedn.sum(0) >= 2]), args.repeats, device)

    base = pv_loop / t_loop
    for name, pts, pv, t in (
        ("per-point loop (baseline)", len(sample), pv_loop, t_loop),
        ("numpy DLT per point", int((usedn.sum(0) >= 2).sum()), pv_np, t_np),
        ("batched triangulate", F * N, pv_all, t_batch),
    ):
        rate = pv / t
        print(f"{C:>3} {pts:>7} {name:<28} {t:>9.4f} {rate:>14.0f} {rate / base:>8.1f}")
    print(f"    present {tracks.present.float().mean():.3f}; wrong clicks in visible views {int(wrong.sum())}, "
          f"dropped {int(tracks.dropped.sum())}, of them wrong {int((tracks.dropped & wrong).sum())}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cameras", type=int, nargs="+", default=[8, 16])
    ap.add_argument("--points", type=int, default=20000)
    ap.add_argument("--loop-points", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    config = TriangulationConfig()
    print(f"device {device}, torch threads {torch.get_num_threads()}, best of {args.repeats}")
    print(f"{'C':>3} {'points':>7} {'method':<28} {'seconds':>9} {'point-views/s':>14} {'ratio':>8}")
    for C in args.cameras:
        bench(C, args, device, config)

if __name__ == "__main__":
    main()
