"""Accuracy over the procedural scene family: the pipeline against a naive baseline, per scene and as a distribution.

    python tools/bench_accuracy.py                         # seeds 0-39 at small size, both halves
    python tools/bench_accuracy.py --seeds 0:20 --size full --jobs 2 --json runs/acc.json

Seeds are split in two halves: the first (``tune``) is the one to tune the method on, the
second (``holdout``) is only reported. For every scene (``make_scene("random", seed=S)``)
it prints the resolved and exclusive mean IoU (``evaluate.score_run``), the ambiguous share,
segments found minus true, motion errors over segments and frames (median and 95th
percentile, degrees and mm at the true segment's centroid, and the worst frame), point
ARI, median joint centre error (mm; from the true axis line for a hinge), seconds, and the
resolved IoU of the naive baseline run in the same process (every hull voxel takes the
cluster of its nearest point, ``evaluate.naive_labels``), and what the flat voxels cost: the share of the hull the
resolution leaves flat (``flat%``, settled by its random walk) and the mean IoU were each of them given its true
segment's match (``flatIoU``, ``evaluate.flat_bound``: the most a better settle could gain). Then, per half:
median, 10th percentile and minimum of each figure, the share of scenes with the exact segment count,
and on how many scenes the pipeline beats the baseline.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import time
import warnings

import torch


def parse_seeds(text: str) -> list[int]:
    if ":" in text:
        lo, hi = text.split(":")
        return list(range(int(lo), int(hi)))
    return [int(s) for s in text.split(",")]


def score_scene(job: tuple[int, str, list[str]]) -> dict:
    seed, size, overrides = job
    torch.set_num_threads(1)
    from torchseg import pipeline
    from torchseg.config import load
    from torchseg.evaluate import (
        flat_bound,
        joint_errors,
        mask_iou,
        matched_segments,
        motion_errors,
        naive_labels,
        score_run,
        truth_partition,
    )
    from torchseg.synthetic import make_scene

    syn = make_scene("random", size, seed)
    config = load(None, [f"hull.voxel_size={syn.voxel_size}", *overrides])
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():  # they are in result.warnings, counted below
            warnings.simplefilter("ignore")
            result = pipeline.run(syn.scene, config)
    except Exception as e:  # a failure is a result of the benchmark, not its end
        return {"seed": seed, "error": f"{type(e).__name__}: {e}"}
    seconds = time.perf_counter() - t0
    acc = score_run(result, syn.truth)
    part = truth_partition(syn.truth.labels(result.grid), result.hulls[result.scene.reference_frame].cpu())
    rot, trans = motion_errors(result, syn.truth, part)
    joints = joint_errors(result, syn.truth, part)
    flat_share, flat_iou = flat_bound(result, syn.truth, part)
    naive = naive_labels(result)
    S = len(syn.truth.segment_names)
    naive_iou = sum(max((mask_iou(naive == k, part == s) for k in range(1, int(naive.max()) + 1)), default=0.0)
                    for s in range(1, S + 1)) / S
    found = [j for j in joints if j is not None]
    ref = syn.scene.reference_frame
    keep = torch.ones(rot.shape[1], dtype=torch.bool)
    keep[ref] = False
    undetermined = result.segmentation.undetermined
    matched = matched_segments(result, syn.truth, part)
    rot_undetermined = None if undetermined is None else [
        bool(undetermined[k, f]) if k is not None else False for k in matched for f in range(rot.shape[1]) if keep[f]]
    return {
        "seed": seed, "family": make_family(seed), "segments_true": S,
        "segments_found": len(result.segmentation.segment_ids), "frames": syn.scene.frames,
        "cameras": len(syn.scene.cameras), "points": len(syn.scene.point_ids),
        "iou": acc["mean_iou"], "iou_exclusive": acc["mean_iou_labels"], "ambiguous": acc["ambiguous_fraction"],
        "iou_per_segment": {r["name"]: r["iou"] for r in acc["segments"]},
        "rot": rot[:, keep].flatten().tolist(), "trans": trans[:, keep].flatten().tolist(),
        "ari": acc["cluster_ari"], "joint_mm": found, "joints_missing": len(joints) - len(found),
        "seconds": seconds, "naive_iou": naive_iou, "warnings": len(result.warnings),
        "flagged": _count(result.segmentation.flagged), "undetermined": _count(result.segmentation.undetermined),
        "rot_undetermined": rot_undetermined, "flat": flat_share, "flat_bound": flat_iou,
    }


def _count(mask) -> int | None:
    """How many motions a motion-check mask (S, F) marks; None when the check was off."""
    return None if mask is None else int(mask.sum())


def make_family(seed: int) -> str:
    from torchseg.synthetic.procedural import FAMILIES

    return FAMILIES[seed % len(FAMILIES)]


def quantile(values, q: float) -> float:
    v = [x for x in values if x is not None and not math.isnan(x)]
    return float(torch.tensor(v, dtype=torch.float64).quantile(q)) if v else math.nan


def row(r: dict) -> str:
    if "error" in r:
        return f"{r['seed']:>4}  failed: {r['error']}"
    return (f"{r['seed']:>4} {r['family']:<9} {r['segments_true']:>2} {r['segments_found'] - r['segments_true']:>+3} "
            f"{r['iou']:6.3f} {r['iou_exclusive']:6.3f} {100 * r['ambiguous']:5.1f} "
            f"{quantile(r['rot'], 0.5):6.2f} {quantile(r['rot'], 0.95):6.2f} {max(r['rot'], default=math.nan):7.1f} "
            f"{quantile(r['trans'], 0.5):6.1f} {quantile(r['trans'], 0.95):6.1f} {r['ari']:5.2f} "
            f"{quantile(r['joint_mm'], 0.5):6.1f} {r['joints_missing']:>3} {r['naive_iou']:6.3f} "
            f"{100 * r['flat']:5.1f} {r['flat_bound']:6.3f} {r['seconds']:6.1f}")


HEADER = (f"{'seed':>4} {'family':<9} {'S':>2} {'dS':>3} {'IoU':>6} {'excl':>6} {'amb%':>5} {'rot50':>6} "
          f"{'rot95':>6} {'rotmax':>7} {'mm50':>6} {'mm95':>6} {'ARI':>5} {'jnt50':>6} {'jm':>3} {'naive':>6} "
          f"{'flat%':>5} {'flatIoU':>6} {'s':>6}")


def summary(name: str, rows: list[dict]) -> None:
    ok = [r for r in rows if "error" not in r]
    print(f"\n{name}: {len(rows)} scenes, {len(rows) - len(ok)} failed")
    if not ok:
        return
    rot = [x for r in ok for x in r["rot"]]
    trans = [x for r in ok for x in r["trans"]]
    figures = {
        "resolved IoU": [r["iou"] for r in ok], "exclusive IoU": [r["iou_exclusive"] for r in ok],
        "ambiguous share": [r["ambiguous"] for r in ok], "naive IoU": [r["naive_iou"] for r in ok],
        "point ARI": [r["ari"] for r in ok], "seconds": [r["seconds"] for r in ok],
        "flat share": [r["flat"] for r in ok], "flat bound IoU": [r["flat_bound"] for r in ok],
    }
    print(f"  {'figure':<16} {'median':>8} {'p10':>8} {'min':>8} {'max':>8}")
    for k, v in figures.items():
        print(f"  {k:<16} {quantile(v, 0.5):8.3f} {quantile(v, 0.1):8.3f} {min(v):8.3f} {max(v):8.3f}")
    exact = sum(r["segments_found"] == r["segments_true"] for r in ok)
    ahead = sum(r["iou"] > r["naive_iou"] for r in ok)
    joints = [x for r in ok for x in r["joint_mm"]]
    counts = sorted(r["segments_found"] - r["segments_true"] for r in ok)
    print(f"  segment count exact on {exact}/{len(ok)} ({exact / len(ok):.0%}); segments found - true: {counts}")
    over = sum(x > 20 for x in rot)
    print(f"  rotation error over segments x frames: median {quantile(rot, 0.5):.2f} deg, "
          f"p95 {quantile(rot, 0.95):.2f}, max {max(rot, default=math.nan):.1f}; "
          f"frames over 20 deg: {over} of {len(rot)}")
    if all(r.get("rot_undetermined") is not None for r in ok):  # the motion check marks what the evidence cannot tell
        pairs = [(x, u) for r in ok for x, u in zip(r["rot"], r["rot_undetermined"])]
        told = [x for x, u in pairs if not u]
        marked = [x for x, u in pairs if u]
        print(f"  ... of the motions not marked undetermined: median {quantile(told, 0.5):.2f} deg, "
              f"p95 {quantile(told, 0.95):.2f}, over 20 deg {sum(x > 20 for x in told)} of {len(told)}; "
              f"marked: {len(marked)}, over 20 deg {sum(x > 20 for x in marked)}")
    print(f"  translation error at the centroid: median {quantile(trans, 0.5):.1f} mm, p95 {quantile(trans, 0.95):.1f}")
    print(f"  joint centre error: median {quantile(joints, 0.5):.1f} mm, p90 {quantile(joints, 0.9):.1f}; "
          f"joints not fitted {sum(r['joints_missing'] for r in ok)} of {sum(r['segments_true'] - 1 for r in ok)}")
    print(f"  ahead of the naive baseline on {ahead}/{len(ok)} scenes")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0:40", help="a range lo:hi or a comma list (default 0:40)")
    p.add_argument("--size", default="small", choices=("small", "full"))
    p.add_argument("--jobs", type=int, default=1, help="scenes run side by side, one torch thread each")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument("--json", help="write every scene's figures to this file")
    a = p.parse_args()
    seeds = parse_seeds(a.seeds)
    half = len(seeds) // 2
    print(f"torch {torch.__version__}, size {a.size}, {len(seeds)} seeds, {a.jobs} jobs; tune {seeds[:half]}, "
          f"holdout {seeds[half:]}")
    print(HEADER)
    jobs = [(s, a.size, a.overrides) for s in seeds]
    rows = []
    if a.jobs > 1:
        with multiprocessing.get_context("spawn").Pool(a.jobs) as pool:
            for r in pool.imap(score_scene, jobs):
                print(row(r), flush=True)
                rows.append(r)
    else:
        for job in jobs:
            r = score_scene(job)
            print(row(r), flush=True)
            rows.append(r)
    summary("tune", rows[:half])
    summary("holdout", rows[half:])
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh)


if __name__ == "__main__":
    main()
