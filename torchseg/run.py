"""Command line: ``python -m torchseg.run [--scene DIR] [--out DIR] [--config FILE] ...``.

Without ``--scene`` the ``arm`` preset (the original experiment) is generated and the
run is written to ``runs/arm``. Exit codes: 0 success, 2 bad input (one line on stderr),
1 an internal error (one line; ``TORCHSEG_TRACEBACK=1`` shows the traceback), 130
interrupted; a failed run leaves no run folder behind. ``load_scene`` and ``segment_scene``
are what one run does, shared with ``python -m torchseg.batch``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")

if TYPE_CHECKING:
    from .config import Config
    from .pipeline import Progress, RunResult
    from .scene import Scene
    from .synthetic import GroundTruth


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m torchseg.run", description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", type=Path, help="scene folder (FORMAT.md or AMA layout); default: the arm preset")
    p.add_argument("--preset", default="arm", help="synthetic preset to generate when --scene is not given")
    p.add_argument("--size", default="full", choices=("small", "full"), help="size of the generated preset")
    p.add_argument("--out", type=Path, help="run folder to write (default runs/<scene name>)")
    p.add_argument("--config", type=Path, help="TOML file with the settings to change (see configs/default.toml)")
    p.add_argument("--device", choices=("cpu", "cuda"), help="torch device (default: the config's, cpu)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one setting, e.g. --set hull.voxel_size=0.02 (repeatable)")
    p.add_argument("--frames", metavar="START:STOP[:STEP]",
                   help="segment only these frames of the scene, e.g. 0:300:2 (outputs keep the scene's frame numbers)")
    p.add_argument("--reference", type=int, metavar="N",
                   help="the reference frame, a frame number of the scene (with --frames one of those kept); "
                        "default: the scene's, or the kept frame nearest to it")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run folder")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    from .errors import TorchsegError

    try:
        return _main(args)
    except (TorchsegError, FileExistsError, FileNotFoundError, NotADirectoryError) as e:
        print(f"torchseg: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("torchseg: interrupted; no run folder was written", file=sys.stderr)
        return 130
    except MemoryError as e:
        print(f"torchseg: error: out of memory ({e}); try a larger hull.voxel_size or a smaller hull.chunk_bytes",
              file=sys.stderr)
        return 2
    except Exception as e:  # noqa: BLE001 - a bug, said in one line; TORCHSEG_TRACEBACK=1 shows where
        if os.environ.get("TORCHSEG_TRACEBACK"):
            raise
        print(f"torchseg: internal error (please report it, with TORCHSEG_TRACEBACK=1 for the traceback): "
              f"{type(e).__name__}: {e}; no run folder was written", file=sys.stderr)
        return 1


def _main(args) -> int:
    from . import config as config_module
    from .outputs.run_folder import summary

    overrides = list(args.overrides)
    if args.device:
        overrides.append(f"device={args.device}")
    config = config_module.load(args.config, overrides)

    if args.scene is None:
        from .synthetic import make_scene

        syn = make_scene(args.preset, args.size)
        scene, truth = syn.scene, syn.truth
        if "hull.voxel_size" not in " ".join(overrides) and args.config is None:
            import dataclasses

            config = dataclasses.replace(config, hull=dataclasses.replace(config.hull, voxel_size=syn.voxel_size))
    else:
        scene, truth = load_scene(args.scene)
    if args.frames is not None or args.reference is not None:
        scene = select_frames(scene, args.frames, args.reference)
        if truth is not None:
            truth = None
            print("torchseg: no ground-truth scores for a frame range or another reference frame "
                  "(the ground truth is relative to the scene's own)", file=sys.stderr)
    from .threads import torch_threads

    bars = _Bars(disabled=args.quiet)
    # the whole process is this run's: its threads are chosen once, from the cores free now
    with torch_threads(config.threads):
        done = segment_scene(scene, truth, config, args.out or Path("runs") / scene.name, overwrite=args.overwrite,
                             progress=bars.update, output_progress=bars.output)
    bars.close()
    _print_summary(summary(done.result), done.result, done.accuracy, done.out, done.seconds)
    return 0


@dataclass(frozen=True)
class SceneRun:
    """What ``segment_scene`` did: the pipeline's result, its ground-truth scores, where it went, how long."""

    result: RunResult
    accuracy: dict | None
    """``evaluate.score_run`` of the result, None without ground truth"""
    out: Path
    seconds: float
    """wall seconds of the pipeline, the scoring and the writing of the run folder"""


def select_frames(scene: Scene, frames: str | None, reference: int | None) -> Scene:
    """The scene sliced to ``--frames START:STOP[:STEP]`` with ``--reference N`` (ConfigError naming the flag)."""
    from .errors import ConfigError
    from .scene import frame_range, slice_frames

    kept = range(scene.frames) if frames is None else frame_range(frames, scene.frames)
    if reference is not None and reference not in kept:
        where = f"the scene's 0..{scene.frames - 1}" if frames is None else f"the frames of --frames {frames}"
        raise ConfigError(f"--reference {reference}: not one of {where}")
    return slice_frames(scene, kept, reference)


def load_scene(scene_dir: str | Path) -> tuple[Scene, GroundTruth | None]:
    """The scene of a folder and its ``ground_truth/`` when it has one (generated scenes do)."""
    from .scene import read_scene

    scene_dir = Path(scene_dir)
    scene = read_scene(scene_dir)
    truth = None
    if (scene_dir / "ground_truth" / "segments.json").exists():
        from .synthetic import read_ground_truth

        truth = read_ground_truth(scene_dir, scene.point_ids)
    return scene, truth


def segment_scene(scene: Scene, truth: GroundTruth | None, config: Config, out: str | Path, *,
                  overwrite: bool = False, progress: Progress | None = None,
                  output_progress: Callable[[str], None] | None = None,
                  extra: Callable[[Path, SceneRun], None] | None = None) -> SceneRun:
    """Run the pipeline on ``scene``, score it against ``truth`` and write the run folder ``out`` atomically.

    What ``python -m torchseg.run`` and every task of ``python -m torchseg.batch`` do. An
    existing ``out`` is refused (FileExistsError) before any work unless ``overwrite``;
    ``progress(stage, done, total)`` follows the pipeline, ``output_progress(part)`` the writing;
    ``extra(folder, run)`` may add files to the complete folder before it is renamed into place.
    """
    import torch

    from . import pipeline
    from .evaluate import score_run
    from .outputs.run_folder import check_target, write_run

    if config.device.startswith("cuda") and not torch.cuda.is_available():
        from .errors import ConfigError

        raise ConfigError("device: cuda was asked for but torch sees no CUDA device")
    out = check_target(out, overwrite)
    t0 = time.perf_counter()
    result = pipeline.run(scene, config, progress=progress)
    accuracy = score_run(result, truth) if truth is not None else None
    add = None if extra is None else lambda folder: extra(folder, SceneRun(result, accuracy, out,
                                                                           time.perf_counter() - t0))
    write_run(result, out, overwrite=overwrite, accuracy=accuracy, progress=output_progress, extra=add)
    return SceneRun(result, accuracy, out, time.perf_counter() - t0)


class _Bars:
    """tqdm bars per stage, driven by the pipeline's progress callback."""

    def __init__(self, disabled: bool):
        from tqdm import tqdm

        self._tqdm, self.disabled, self.bars = tqdm, disabled, {}

    def update(self, stage: str, done: int, total: int) -> None:
        bar = self.bars.get(stage)
        if bar is None:
            bar = self.bars[stage] = self._tqdm(total=total, desc=f"{stage:>13}", unit="frame" if total > 1 else "step",
                                                disable=self.disabled, leave=True, file=sys.stderr)
        bar.update(done - bar.n)
        if done >= total:
            bar.close()

    def output(self, what: str) -> None:
        bar = self.bars.get("outputs")
        if bar is None:
            bar = self.bars["outputs"] = self._tqdm(desc=f"{'outputs':>13}", unit="part", disable=self.disabled,
                                                    file=sys.stderr)
        bar.set_postfix_str(what)
        bar.update(1)

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()


def _print_summary(numbers: dict, result, accuracy, out: Path, seconds: float) -> None:
    seg, kin = result.segmentation, result.kinematics
    lines = [f"torchseg: {numbers['scene']}: {numbers['frames']} frames, {numbers['cameras']} cameras, "
             f"{numbers['observation points']} points, grid {numbers['grid']} at {numbers['voxel size (m)']} m, "
             f"{numbers['hull voxels (reference)']} hull voxels"]
    lines.append(f"  {'id':>3} {'name':<18} {'points':>6} {'voxels':>7}  skipped frames")
    for s, sid in enumerate(seg.segment_ids):
        lines.append(f"  {sid:>3} {kin.names[s]:<18} {len(seg.segment_points[s]):>6} {seg.voxel_counts()[s]:>7}  "
                     f"{list(seg.skipped[s]) or '-'}")
    lines.append(f"  ambiguous {seg.ambiguous_voxels} voxels, unassigned {seg.unassigned_voxels}")
    if seg.flagged is not None:
        from .outputs.run_folder import flagged_frames

        flagged = flagged_frames(result)
        where = "; ".join(f"segment {sid}: frames {frames}" for sid, frames in flagged.items())
        lines.append(f"  motion check: {numbers['flagged motions']} motions flagged, {numbers['replaced motions']} "
                     f"replaced" + (f" ({where})" if where else "")
                     + f", {numbers['undetermined motions']} undetermined"
                     + f"; lowest confidence {float(seg.motion_confidence.min()):.2f}")
    for j in kin.joints:
        lines.append(f"  joint {j.parent}->{j.child}: {j.type:<12} centre "
                     f"({', '.join(f'{v:+.3f}' for v in j.center)}) residual {j.residual_mm:.1f} mm")
    lines.append("  seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in result.timings.items())
                 + f"; total with outputs {seconds:.1f}")
    if accuracy is not None:
        ious = ", ".join(f"{r['name']} {r['iou']:.3f}" for r in accuracy["segments"])
        lines.append(f"  vs ground truth: mean IoU {accuracy['mean_iou']:.3f} ({ious}); "
                     f"ambiguous {100 * accuracy['ambiguous_fraction']:.1f}% of the hull")
        if "max_rotation_deg" in accuracy:
            lines.append(f"  motion error: max {accuracy['max_rotation_deg']:.2f} deg, "
                         f"{accuracy['max_translation_mm']:.1f} mm; point clusters ARI {accuracy['cluster_ari']:.3f}")
    lines.append(f"  wrote {out}")
    print("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
