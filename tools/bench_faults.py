"""Capture faults: accuracy of ``pipeline.run`` on synthetic scenes with one fault applied, against the clean run.

    python tools/bench_faults.py                                  # arm and arm_hand, small
    python tools/bench_faults.py --scenes arm humanoid chain --size full --faults empty_mask cut_mask

Each fault is applied alone to the scene in memory (a missing silhouette file as the reader
gives it: an all-False mask marked absent) and the pipeline runs on it. Printed per scene and
fault: the resolved mean IoU (``evaluate.score_run``) and its change against the clean run of
the same scene in the same process, the largest motion error over segments and frames, how
many (segment, frame) motions are more than 5 degrees off, the run's warnings, and the seconds
(a ratio against the clean run). A fault the run refuses prints the error's one line, as the
command line would with exit code 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
import warnings

import torch
import torch.nn.functional as F

from torchseg import pipeline
from torchseg.config import load
from torchseg.errors import TorchsegError
from torchseg.evaluate import score_run, truth_partition
from torchseg.motion import axis_angle_to_matrix, motion_error
from torchseg.synthetic import make_scene

#: Frames a per-frame fault hits (a few, away from the reference frame 0), and the stretch a camera is lost for.
HIT_FRAMES = (3, 4, 5)
STRETCH = range(3, 8)
#: Camera a one-view fault hits.
CAMERA = 2
#: A motion this far off (degrees) counts as wrong.
WRONG_DEG = 5.0


def _boundary(sil: torch.Tensor, px: int, salt: float, g: torch.Generator) -> torch.Tensor:
    """Every mask eroded or dilated by ``px`` pixels at random per image, then ``salt`` of its pixels flipped."""
    x = sil.float().flatten(0, 1)[:, None]  # (F*C, 1, H, W)
    if px:
        k = 2 * px + 1
        grown = F.max_pool2d(x, k, 1, px)
        shrunk = -F.max_pool2d(-x, k, 1, px)
        pick = (torch.rand(x.shape[0], generator=g) < 0.5)[:, None, None, None]
        x = torch.where(pick, grown, shrunk)
    out = (x[:, 0] > 0.5).view_as(sil)
    if salt:
        out ^= torch.rand(sil.shape, generator=g) < salt
    return out


def _with_sil(scene, sil):
    return dataclasses.replace(scene, silhouettes=sil)


def _empty_mask(scene, g):
    sil = scene.silhouettes.clone()
    sil[list(HIT_FRAMES), CAMERA] = False
    return _with_sil(scene, sil)


def _cut_mask(scene, g):
    sil = scene.silhouettes.clone()
    for f in HIT_FRAMES:
        cols = sil[f, CAMERA].any(0).nonzero()[:, 0]
        if len(cols):
            sil[f, CAMERA, :, int(cols.float().mean()):] = False
    return _with_sil(scene, sil)


def _absent(scene, frames, camera):
    absent = torch.zeros(scene.frames, len(scene.cameras), dtype=torch.bool)
    absent[list(frames), camera] = True
    return dataclasses.replace(scene, silhouettes=scene.silhouettes & ~absent[..., None, None], absent=absent)


def _wrong_click(scene, g):
    uv = scene.uv.clone()
    seen = scene.visible[list(HIT_FRAMES), CAMERA].all(0).nonzero()[:, 0]  # a point that camera sees in those frames
    n = int(seen[0]) if len(seen) else 0
    uv[list(HIT_FRAMES), CAMERA, n] += torch.tensor([25.0 / math.sqrt(2)] * 2, dtype=uv.dtype)
    return dataclasses.replace(scene, uv=uv)


def _swapped_tracks(scene, g, truth):
    """Two points of different segments swap ids in some frames (a tracker's identity switch)."""
    seg = truth.point_segment
    a = 0
    b = int((seg != seg[a]).nonzero()[0, 0])
    frames = list(HIT_FRAMES)
    uv, vis = scene.uv.clone(), scene.visible.clone()
    uv[frames, :, a], uv[frames, :, b] = scene.uv[frames, :, b], scene.uv[frames, :, a]
    vis[frames, :, a], vis[frames, :, b] = scene.visible[frames, :, b], scene.visible[frames, :, a]
    return dataclasses.replace(scene, uv=uv, visible=vis)


def _calibration(scene, g, deg=0.0, focal=0.0):
    cams = scene.cameras
    axes = torch.randn(len(cams), 3, generator=g, dtype=torch.float64)
    delta = axis_angle_to_matrix(axes / axes.norm(dim=-1, keepdim=True) * math.radians(deg)).to(cams.R.dtype)
    K = cams.K.clone()
    K[:, 0, 0] *= 1 + focal
    K[:, 1, 1] *= 1 + focal
    wrong = type(cams)(cams.names, K, delta @ cams.R, cams.t, cams.dist, cams.resolution)
    return dataclasses.replace(scene, cameras=wrong)


def _dropped(scene, g, share=0.3):
    lost = scene.visible & (torch.rand(scene.visible.shape, generator=g) < share)
    uv = scene.uv.masked_fill(lost[..., None], math.nan)
    return dataclasses.replace(scene, uv=uv, visible=scene.visible & ~lost)


FAULTS = {
    "boundary_1px_salt": lambda s, g, t: _with_sil(s, _boundary(s.silhouettes, 1, 5e-4, g)),
    "boundary_2px_salt": lambda s, g, t: _with_sil(s, _boundary(s.silhouettes, 2, 5e-4, g)),
    "salt_0.1%": lambda s, g, t: _with_sil(s, _boundary(s.silhouettes, 0, 1e-3, g)),
    "empty_mask": lambda s, g, t: _empty_mask(s, g),
    "cut_mask": lambda s, g, t: _cut_mask(s, g),
    "file_absent": lambda s, g, t: _absent(s, HIT_FRAMES[:1], CAMERA),
    "camera_lost_stretch": lambda s, g, t: _absent(s, STRETCH, CAMERA),
    "click_25px_off": lambda s, g, t: _wrong_click(s, g),
    "tracks_swapped": lambda s, g, t: _swapped_tracks(s, g, t),
    "rotation_0.1deg": lambda s, g, t: _calibration(s, g, deg=0.1),
    "rotation_0.3deg": lambda s, g, t: _calibration(s, g, deg=0.3),
    "focal_0.5%": lambda s, g, t: _calibration(s, g, focal=0.005),
    "observations_30%_dropped": lambda s, g, t: _dropped(s, g),
}


def _wrong_motions(result, truth) -> int:
    """(segment, frame) motions more than WRONG_DEG off, each true segment against the run's best match."""
    seg, grid = result.segmentation, result.grid
    part = truth_partition(truth.labels(grid), result.hulls[result.scene.reference_frame].cpu())
    wrong = 0
    for s in range(1, len(truth.segment_names) + 1):
        own = part == s
        if not bool(own.any()):
            continue
        overlap = [int((own & (seg.resolved.cpu() == sid)).sum()) for sid in seg.segment_ids]
        k = max(range(len(overlap)), key=overlap.__getitem__)
        centre = grid.index_to_world(own.nonzero().double()).mean(0)
        true = truth.motions[s - 1].to(dtype=torch.float64)
        rot, _ = motion_error(seg.motions[k].to("cpu", torch.float64), true, centre)
        wrong += int((rot > math.radians(WRONG_DEG)).sum())
    return wrong


def _run(scene, config, truth):
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # they are in result.warnings
        try:
            result = pipeline.run(scene, config)
        except TorchsegError as e:
            return None, f"exit 2: {e}", time.perf_counter() - t0
    seconds = time.perf_counter() - t0
    acc = score_run(result, truth)
    acc["wrong"] = _wrong_motions(result, truth)
    acc["warnings"] = len(result.warnings)
    return acc, None, seconds


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", nargs="*", default=["arm", "arm_hand"], help="synthetic presets")
    p.add_argument("--size", default="small", choices=("small", "full"))
    p.add_argument("--seed", type=int, default=0, help="seed of the scenes and of the faults")
    p.add_argument("--faults", nargs="*", default=list(FAULTS), choices=list(FAULTS))
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="config override for every run, e.g. --set hull.disagreement=1 (the screen off)")
    a = p.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, size {a.size}, seed {a.seed}; "
          f"faults hit camera {CAMERA} in frames {list(HIT_FRAMES)} (a stretch: {STRETCH.start}-{STRETCH.stop - 1})")
    header = (f"{'scene':<9} {'fault':<25} {'mean IoU':>8} {'change':>7} {'max rot':>8} {f'>{WRONG_DEG:g} deg':>7} "
              f"{'warnings':>8} {'time':>6}")
    print(header)
    print("-" * len(header))
    warm = make_scene("arm", "small")  # first calls pay for imports and kernel set-up: not timed
    _run(warm.scene, load(None, [f"hull.voxel_size={warm.voxel_size}"]), warm.truth)
    for name in a.scenes:
        syn = make_scene(name, a.size, seed=a.seed)
        config = load(None, [f"hull.voxel_size={syn.voxel_size}", *a.overrides])
        clean, error, clean_s = _run(syn.scene, config, syn.truth)
        if clean is None:
            print(f"{name:<9} {'clean':<25} {error}")
            continue
        print(f"{name:<9} {'clean':<25} {clean['mean_iou']:8.3f} {'':>7} {clean['max_rotation_deg']:8.2f} "
              f"{clean['wrong']:7d} {clean['warnings']:8d} {clean_s:5.1f}s")
        for fault in a.faults:
            g = torch.Generator().manual_seed(a.seed)
            acc, error, seconds = _run(FAULTS[fault](syn.scene, g, syn.truth), config, syn.truth)
            if acc is None:
                print(f"{name:<9} {fault:<25} {error[:160]}")
                continue
            print(f"{name:<9} {fault:<25} {acc['mean_iou']:8.3f} {acc['mean_iou'] - clean['mean_iou']:+7.3f} "
                  f"{acc['max_rotation_deg']:8.2f} {acc['wrong']:7d} {acc['warnings']:8d} {seconds / clean_s:5.1f}x")


if __name__ == "__main__":
    main()
