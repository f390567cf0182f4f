"""Write a run folder (FORMAT.md) atomically from a ``pipeline.RunResult``.

Everything is written into a hidden temporary sibling folder that is renamed into
place once complete: a failed or interrupted run leaves no run folder behind, and an
existing one is replaced only with ``overwrite``.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .. import config as config_module
from ..evaluate import accuracy_table

HISTORY_COLUMNS = ("frame", "ambiguous_voxels", "unassigned_voxels", "segments", "seconds")


def check_target(out: str | Path, overwrite: bool) -> Path:
    """Refuse an existing run folder unless ``overwrite`` (raise FileExistsError)."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: run folder exists; pass --overwrite to replace it")
    return out


def write_run(result, out: str | Path, overwrite: bool = False, accuracy: dict | None = None,
              progress: Callable[[str], None] | None = None, extra: Callable[[Path], None] | None = None) -> Path:
    """Write ``result`` to the run folder ``out``; returns its path.

    ``extra(folder)``, when given, may add files to the complete temporary folder before
    it is renamed into place (the batch's ``batch.json``).
    """
    out = check_target(out, overwrite)
    out.parent.mkdir(parents=True, exist_ok=True)
    progress = progress or (lambda what: None)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        _write_all(result, tmp, accuracy, progress)
        if extra is not None:
            extra(tmp)
        _move_into_place(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def segments_json(result) -> dict:
    """``segments.json`` content (FORMAT.md)."""
    seg, scene = result.segmentation, result.scene
    counts = seg.voxel_counts()
    names = result.kinematics.names
    number = _frame_numbers(scene)
    segments = []
    for s, sid in enumerate(seg.segment_ids):
        motion = [{"frame": number[f], "R": seg.motions.R[s, f].tolist(), "t": seg.motions.t[s, f].tolist(),
                   "score": round(float(seg.scores[s, f]), 4), **_checked(seg, s, f)} for f in range(scene.frames)]
        segments.append({"id": sid, "name": names[s], "points": [scene.point_ids[i] for i in seg.segment_points[s]],
                         "voxels": counts[s], "skipped_frames": [number[f] for f in seg.skipped[s]],
                         "motion": motion})
    return {"reference_frame": number[scene.reference_frame], "frames": number, "segments": segments,
            "unassigned_voxels": seg.unassigned_voxels, "ambiguous_voxels": seg.ambiguous_voxels,
            "warnings": list(result.warnings)}


def _checked(seg, s: int, f: int) -> dict:
    """The motion check's verdict on segment s's motion in frame f (none when the check was off)."""
    if seg.motion_confidence is None:
        return {}
    out = {"confidence": round(float(seg.motion_confidence[s, f]), 4), "flagged": bool(seg.flagged[s, f]),
           "replaced": bool(seg.replaced[s, f])}
    if seg.undetermined is not None:
        out["undetermined"] = bool(seg.undetermined[s, f])
    return out


def flagged_frames(result) -> dict[int, list[int]]:
    """Segment id -> the frame numbers whose motion the check flagged (segments with none left out)."""
    seg = result.segmentation
    if seg.flagged is None:
        return {}
    number = _frame_numbers(result.scene)
    out = {sid: [number[f] for f in seg.flagged[s].nonzero()[:, 0].tolist()] for s, sid in enumerate(seg.segment_ids)}
    return {sid: frames for sid, frames in out.items() if frames}


def _frame_numbers(scene) -> list[int]:
    """The capture's number of every frame of the scene: a run of a frame range keeps them."""
    return list(scene.frame_numbers) if scene.frame_numbers else list(range(scene.frames))


def _write_all(result, root: Path, accuracy, progress) -> None:
    seg, out_cfg = result.segmentation, result.config.output
    grid = result.grid
    np.savez_compressed(
        root / "segmentation.npz",
        labels=seg.labels.cpu().numpy().astype(np.int16),
        origin=np.asarray(grid.origin, dtype=np.float64),
        voxel_size=np.float64(grid.voxel_size),
        membership=seg.membership.cpu().numpy(),
        resolved=seg.resolved.cpu().numpy().astype(np.int16),
        confidence=seg.confidence.cpu().numpy().astype(np.float32),
    )
    (root / "segments.json").write_text(json.dumps(segments_json(result), indent=1))
    with open(root / "history.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(HISTORY_COLUMNS)
        number = _frame_numbers(result.scene)
        for row in result.history:
            w.writerow([number[row["frame"]], row["ambiguous_voxels"], row["unassigned_voxels"], row["segments"],
                        f"{row['seconds']:.4f}"])
    joints = result.kinematics.to_json()
    (root / "joints.json").write_text(json.dumps(joints, indent=1))
    (root / "config.toml").write_text(config_module.to_toml(result.config))
    progress("arrays")

    motions = seg.motions.to("cpu")
    names = dict(zip(result.kinematics.ids, result.kinematics.names))
    meshes = {}
    if out_cfg.meshes or out_cfg.exports or out_cfg.animation:
        from .meshes import segment_meshes

        meshes = segment_meshes(seg.resolved.cpu(), grid, seg.segment_ids)
        if out_cfg.meshes:
            (root / "segments").mkdir()
            for sid, mesh in meshes.items():
                mesh.export(root / "segments" / f"{sid}.ply")
        progress("meshes")
    if out_cfg.exports:
        from ..exports import write_exports

        write_exports(root, result.kinematics, motions, [meshes[i] for i in seg.segment_ids], seg.resolved.cpu(),
                      grid, frame_time=out_cfg.frame_time, config=result.config.export)
        progress("exports")
    images = {}
    if out_cfg.render:
        from .render import render_segments

        render_segments(root / "render.png", seg.labels.cpu(), grid, names=names, title=result.scene.name)
        images["Segmented reference volume"] = "render.png"
        progress("render")
    if out_cfg.animation:
        from .render import render_animation

        render_animation(root / "animation.gif", meshes, motions, joints, segment_ids=seg.segment_ids, names=names)
        images["Animation"] = "animation.gif"
        progress("animation")
    if out_cfg.overlays:
        from .render import render_overlays

        scene = result.scene
        paths = render_overlays(root, scene.cameras.to("cpu"), scene.silhouettes[scene.reference_frame].cpu(),
                                seg.resolved.cpu(), grid)
        for name, p in paths.items():
            images[f"Overlay {name}"] = str(Path(p).relative_to(root))
        progress("overlays")
    if out_cfg.report:
        from .report import write_report

        table = None if accuracy is None else accuracy_table(accuracy)
        write_report(root / "report.html", summary=summary(result), history=list(result.history), motions=motions,
                     segment_ids=seg.segment_ids, timings=result.timings, images=images, joints=joints,
                     accuracy=table, names=names, centroids=result.kinematics.centroids.float(),
                     warnings=result.warnings, confidence=seg.motion_confidence, flagged=seg.flagged,
                     replaced=seg.replaced, undetermined=seg.undetermined,
                     frame_numbers=_frame_numbers(result.scene))
        progress("report")


def summary(result) -> dict:
    """The headline numbers of a run."""
    seg, scene = result.segmentation, result.scene
    hull_voxels = int(result.hulls[scene.reference_frame].sum())
    return {
        "scene": scene.name, "frames": scene.frames, "cameras": len(scene.cameras),
        "observation points": len(scene.point_ids), "grid": "x".join(map(str, result.grid.shape)),
        "voxel size (m)": result.grid.voxel_size, "hull voxels (reference)": hull_voxels,
        "segments": len(seg.segment_ids), "ambiguous voxels": seg.ambiguous_voxels,
        "unassigned voxels": seg.unassigned_voxels, "seconds": round(sum(result.timings.values()), 2),
        "warnings": len(result.warnings),
        "flagged motions": "not checked" if seg.flagged is None else int(seg.flagged.sum()),
        "replaced motions": "not checked" if seg.replaced is None else int(seg.replaced.sum()),
        "undetermined motions": "not checked" if seg.undetermined is None else int(seg.undetermined.sum()),
    }


def _move_into_place(tmp: Path, out: Path) -> None:
    os.chmod(tmp, 0o755)
    if out.exists():
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        os.replace(out, old)
        try:
            os.replace(tmp, out)
        except BaseException:
            os.replace(old, out)
            raise
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)
