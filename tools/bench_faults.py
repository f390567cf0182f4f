"""Capture faults: accuracy of ``pipeline.run`` on synthetic scenes with one fault applied, against the clean run.

    python tools/bench_faults.py                                  # arm and arm_hand, small
    python tools/bench_faults.py --scenes arm humanoid chain --size full --faults empty_mask cut_mask

Each fault is applied alone to the scene in memory (a missing silhouette file as the reader
gives it: an all-False mask marked absent) and the pipeline runs on it. Printed per scene and
fault: the resolved mean IoU (``evaluate.score_run``) and its change against the clean run of
the same scene in the same process, the largest motion error over segments and frames, how
many (true segment, frame) motions are more than 5 degrees off before the motion check
(``motion_check``) and after it, how many of those left are neither flagged nor marked
undetermined (the target: none), how many motions the check flagged, how many it marked
undetermined (the evidence does not tell them from a turn of ``motion_check.undetermined_deg``),
the run's warnings, and the seconds (a ratio against the
clean run). The pipeline runs with the check off and the check is then applied to its result
as ``pipeline.run`` would (same config), so that one run gives both sides. A fault the run
refuses prints the error's one line, as the command line would with exit code 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
import warnings

import torch
import torch.nn.functional as F

from torchseg import motion_check, pipeline
from torchseg.config import load
from torchseg.errors import TorchsegError
from torchseg.evaluate import mask_iou, score_run, truth_partition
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


def _wrong_motions(result, truth, part) -> tuple[int, int]:
    """(true segment, frame) motions more than WRONG_DEG off, each true segment against the run's segment that
    matches it best (resolved IoU, as ``evaluate.motion_errors``); and how many of them are not flagged."""
    seg, grid = result.segmentation, result.grid
    resolved = seg.resolved.cpu()
    wrong = unflagged = 0
    for s in range(1, len(truth.segment_names) + 1):
        own = part == s
        if not bool(own.any()) or not seg.segment_ids:
            continue
        k = max(range(len(seg.segment_ids)), key=lambda j: mask_iou(resolved == seg.segment_ids[j], own))
        centre = grid.index_to_world(own.nonzero().double()).mean(0)
        true = truth.motions[s - 1].to(dtype=torch.float64)
        rot, _ = motion_error(seg.motions[k].to("cpu", torch.float64), true, centre)
        bad = rot > math.radians(WRONG_DEG)
        wrong += int(bad.sum())
        if seg.flagged is not None:
            bad &= ~seg.flagged[k].cpu()
        if seg.undetermined is not None:
            bad &= ~seg.undetermined[k].cpu()
        unflagged += int(bad.sum())
    return wrong, unflagged


def _run(scene, config, truth):
    t0 = time.perf_counter()
    unchecked = dataclasses.replace(config, motion_check=dataclasses.replace(config.motion_check, enabled=False))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # they are in result.warnings
        try:
            result = pipeline.run(scene, unchecked)
        except TorchsegError as e:
            return None, f"exit 2: {e}", time.perf_counter() - t0
        checked = result
        if config.motion_check.enabled:
            seg, _ = motion_check.check_motions(result.segmentation, result.hulls, result.grid, result.tracks,
                                                result.scene.reference_frame, config.motion_check)
            checked = dataclasses.replace(result, segmentation=seg)
    seconds = time.perf_counter() - t0
    acc = score_run(checked, truth)
    part = truth_partition(truth.labels(result.grid), result.hulls[result.scene.reference_frame].cpu())
    acc["wrong_before"], _ = _wrong_motions(result, truth, part)
    acc["wrong"], acc["unflagged"] = _wrong_motions(checked, truth, part)
    flagged = checked.segmentation.flagged
    undetermined = checked.segmentation.undetermined
    acc["flagged"] = int(flagged.sum()) if flagged is not None else 0
    acc["undetermined"] = int(undetermined.sum()) if undetermined is not None else 0
    acc["warnings"] = len(result.warnings) + sum(int(x.any(-1).sum()) for x in (flagged, undetermined) if x is not None)
    return acc, None, seconds


def _counts(acc) -> str:
    """max rotation error (after the check), motions > WRONG_DEG off before and after it, of those unflagged,
    motions flagged, motions undetermined, warnings."""
    return (f"{acc['max_rotation_deg']:8.2f} {acc['wrong_before']:7d} {acc['wrong']:7d} {acc['unflagged']:6d} "
            f"{acc['flagged']:7d} {acc['undetermined']:5d} {acc['warnings']:8d}")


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
    header = (f"{'scene':<9} {'fault':<25} {'mean IoU':>8} {'change':>7} {'max rot':>8} "
              f"{f'>{WRONG_DEG:g} deg':>7} {'checked':>7} {'unflag':>6} {'flagged':>7} {'undet':>5} {'warnings':>8} "
              f"{'time':>6}")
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
        print(f"{name:<9} {'clean':<25} {clean['mean_iou']:8.3f} {'':>7} {_counts(clean)} {clean_s:5.1f}s")
        for fault in a.faults:
            g = torch.Generator().manual_seed(a.seed)
            acc, error, seconds = _run(FAULTS[fault](syn.scene, g, syn.truth), config, syn.truth)
            if acc is None:
                print(f"{name:<9} {fault:<25} {error[:160]}")
                continue
            print(f"{name:<9} {fault:<25} {acc['mean_iou']:8.3f} {acc['mean_iou'] - clean['mean_iou']:+7.3f} "
                  f"{_counts(acc)} {seconds / clean_s:5.1f}x")


if __name__ == "__main__":
    main()
