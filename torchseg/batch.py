"""Many scenes at once: ``python -m torchseg.batch SCENE_DIR... --out RUNS``, on Ray when it is installed.

Every scene folder becomes one task that writes ``RUNS/<scene folder name>`` exactly as
``python -m torchseg.run`` does (``run.segment_scene``), plus ``batch.json``: the
fingerprint of the config and the scene's files, and the scene's summary row. A run
folder whose fingerprint matches is skipped, so an interrupted batch resumes where it
stopped; a scene that fails gets its one-line error in ``RUNS/summary.csv`` and the
others go on. ``RUNS/index.html`` links every report with its thumbnail. Exit codes: 0
every scene done, 1 some failed, 2 bad input (one line on stderr), 130 interrupted.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import html
import json
import os
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path

from .run import load_scene, segment_scene

#: the columns of RUNS/summary.csv; the last five stay empty for a scene without ground truth
SUMMARY_COLUMNS = ("scene", "status", "error", "segments", "joints", "ambiguous_share", "seconds",
                   "mean_iou", "mean_iou_labels", "max_rotation_deg", "max_translation_mm", "cluster_ari")
#: done: run now; skipped: complete from an earlier batch of the same config; failed; interrupted: not finished
STATUSES = ("done", "skipped", "failed", "interrupted")
FINGERPRINT_FILE = "batch.json"
_MAX_ERROR = 300

#: report(scene name, stage): where a running scene is
Report = Callable[[str, str], None]


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m torchseg.batch", description=__doc__.split("\n\n")[0],
        epilog="On a cluster (--ray-address) every node needs torchseg installed, and the scene folders and --out "
               "must be at the same paths on every node (a shared file system): the tasks read the scenes and write "
               "the run folders where they run.")
    p.add_argument("scenes", nargs="+", type=Path, metavar="SCENE_DIR",
                   help="a scene folder, or a folder searched for scene folders (those holding scene.json)")
    p.add_argument("--out", type=Path, required=True, help="folder of the run folders, summary.csv and index.html")
    p.add_argument("--config", type=Path, help="TOML file with the settings to change (see configs/default.toml)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one setting for every scene, e.g. --set hull.voxel_size=0.02 (repeatable)")
    p.add_argument("--ray-address", help="an existing Ray cluster, e.g. ray://head:10001 or auto; default: a local "
                                         "Ray runtime sized to this machine's cores")
    p.add_argument("--cpus-per-run", type=float, default=1, help="CPUs Ray reserves for one scene; its torch gets as "
                                                                 "many threads (default 1)")
    p.add_argument("--gpus-per-run", type=float, default=0, help="GPUs Ray reserves for one scene (fractions "
                                                                 "share one); use with --set device=cuda")
    p.add_argument("--no-ray", action="store_true", help="run the scenes one after another in this process")
    p.add_argument("--overwrite", action="store_true",
                   help="replace run folders written for another config or another version of the scene")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    from . import config as config_module
    from .errors import ConfigError, TorchsegError

    try:
        config = config_module.load(args.config, args.overrides)
        scenes = find_scenes(args.scenes)
        if args.cpus_per_run <= 0 or args.gpus_per_run < 0:
            raise ConfigError(f"--cpus-per-run: expected > 0 and --gpus-per-run: expected >= 0, got "
                              f"{args.cpus_per_run} and {args.gpus_per_run}")
        args.out.mkdir(parents=True, exist_ok=True)
        rows, interrupted = run_batch(scenes, args.out, config, ray_address=args.ray_address,
                                      cpus_per_run=args.cpus_per_run, gpus_per_run=args.gpus_per_run,
                                      use_ray=not args.no_ray, overwrite=args.overwrite, quiet=args.quiet)
    except (TorchsegError, FileNotFoundError, NotADirectoryError, FileExistsError) as e:
        print(f"torchseg.batch: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # before any scene ran
        print("torchseg.batch: interrupted", file=sys.stderr)
        return 130
    write_summary(rows, args.out / "summary.csv")
    write_index(rows, args.out / "index.html")
    counts = {s: sum(r["status"] == s for r in rows) for s in STATUSES}
    print(f"torchseg.batch: {len(rows)} scenes: " + ", ".join(f"{n} {s}" for s, n in counts.items() if n)
          + f"; wrote {args.out / 'summary.csv'}", file=sys.stderr)
    if interrupted:
        return 130
    return 1 if counts["failed"] else 0


def find_scenes(paths: list[Path]) -> list[Path]:
    """Scene folders: each path that is one (scene.json, calibration.json or calibration/), else those under it.

    Raises FileNotFoundError for a missing path or a folder without scenes, and
    ``TorchsegError`` when two scenes have the same folder name (they would share a run folder).
    """
    from .errors import TorchsegError

    found: list[Path] = []
    for path in paths:
        if not path.is_dir():
            raise FileNotFoundError(f"{path}: expected a scene folder or a folder of scenes, got no such directory")
        if _is_scene(path):
            found.append(path)
            continue
        under = sorted(p for p in path.rglob("*") if p.is_dir() and _is_scene(p))
        under = [p for p in under if not any(q in p.parents for q in under)]  # not a scene's own subfolders
        if not under:
            raise FileNotFoundError(f"{path}: expected scene folders (holding scene.json) in it, found none")
        found.extend(under)
    names: dict[str, Path] = {}
    for p in found:
        if p.name in names and names[p.name].resolve() != p.resolve():
            raise TorchsegError(f"{p}: same folder name as {names[p.name]}; both would write run folder {p.name}")
        names[p.name] = p
    return list(dict.fromkeys(found))


def _is_scene(path: Path) -> bool:
    return (path / "scene.json").is_file() or (path / "calibration.json").is_file() or (path / "calibration").is_dir()


def fingerprint(scene_dir: Path, config) -> dict:
    """Hashes of the config and of every file of the scene folder, and the torchseg version.

    Two batches computed the same run folder when their ``fingerprint`` entries are equal.
    """
    from . import __version__
    from . import config as config_module

    config_hash = hashlib.sha256(config_module.to_toml(config).encode()).hexdigest()
    scene_hash = hashlib.sha256()
    for f in sorted(p for p in scene_dir.rglob("*") if p.is_file()):
        scene_hash.update(f.relative_to(scene_dir).as_posix().encode() + b"\0")
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                scene_hash.update(block)
        scene_hash.update(b"\0")
    parts = {"config": config_hash, "scene": scene_hash.hexdigest(), "torchseg": __version__}
    whole = hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()
    return {"fingerprint": whole, **parts}


def run_batch(scenes: list[Path], runs: Path, config, *, ray_address: str | None = None, cpus_per_run: float = 1,
              gpus_per_run: float = 0, use_ray: bool = True, overwrite: bool = False,
              quiet: bool = False) -> tuple[list[dict], bool]:
    """Run every scene not already complete in ``runs``; returns the summary rows (in order) and whether interrupted.

    On Ray when it is importable and ``use_ray`` (the runtime already initialised in this
    process, else the cluster at ``ray_address``, else a local one), else one scene after
    another here. A KeyboardInterrupt stops the batch: running scenes are cancelled and
    leave no run folder behind, and their rows say ``interrupted``.
    """
    from tqdm import tqdm

    rows: dict[str, dict] = {}
    bar = tqdm(total=len(scenes), desc="scenes", unit="scene", disable=quiet, file=sys.stderr)
    interrupted = False
    try:
        todo = []
        for scene in scenes:
            try:
                fp = fingerprint(scene, config)
            except OSError as error:
                rows[scene.name] = {"scene": scene.name, "status": "failed", "error": one_line(error)}
                _finished(bar, rows[scene.name])
                continue
            previous = _read_fingerprint(runs / scene.name)
            if previous is not None and previous.get("fingerprint") == fp["fingerprint"]:
                rows[scene.name] = {**previous["summary"], "status": "skipped"}
                bar.update(1)
            else:
                todo.append((scene, fp))
        ray = _import_ray() if use_ray and todo else None
        if ray is None and use_ray and todo and ray_address:
            from .errors import ConfigError

            raise ConfigError(f"--ray-address {ray_address}: Ray is not installed (pip install torchseg[ray])")
        if use_ray and todo and ray is None and not quiet:
            bar.write("torchseg.batch: Ray is not installed (pip install torchseg[ray]): the scenes run one after "
                      "another", file=sys.stderr)
        if ray is None:
            _run_here(todo, runs, config, overwrite, rows, bar)
        else:
            _run_on_ray(ray, todo, runs, config, overwrite, rows, bar, ray_address, cpus_per_run, gpus_per_run)
    except KeyboardInterrupt:
        interrupted = True
    bar.close()
    out = []
    for scene in scenes:
        out.append(rows.get(scene.name) or {"scene": scene.name, "status": "interrupted"})
    return out, interrupted


def run_one(scene_dir: Path, runs: Path, config, fp: dict, overwrite: bool = False,
            report: Report | None = None) -> dict:
    """One batch task: segment ``scene_dir`` into ``runs/<folder name>``; returns its summary row.

    ``fp`` is the scene's ``fingerprint``, stored with the row in the run folder's
    ``batch.json`` once the folder is complete.

    Any error becomes a ``failed`` row with its one-line message; a KeyboardInterrupt passes
    (the run folder writer has then left nothing behind).
    """
    name = scene_dir.name
    report = report or (lambda scene, stage: None)
    row: dict = {}

    def stamp(folder: Path, done) -> None:  # inside the run folder before it is renamed: complete means stamped
        row.update(summary_row(name, done))
        (folder / FINGERPRINT_FILE).write_text(json.dumps({**fp, "summary": row}, indent=1))

    t0 = time.perf_counter()
    try:
        scene, truth = load_scene(scene_dir)
        segment_scene(scene, truth, config, runs / name, overwrite=overwrite,
                      progress=lambda stage, n, total: report(name, f"{stage} {n}/{total}"),
                      output_progress=lambda part: report(name, part), extra=stamp)
    except Exception as error:  # noqa: BLE001 - one scene's failure of any kind must not stop the batch
        return {"scene": name, "status": "failed", "error": one_line(error),
                "seconds": round(time.perf_counter() - t0, 2)}
    return row


def summary_row(name: str, done) -> dict:
    """The summary.csv row of a ``run.SceneRun``."""
    result = done.result
    seg = result.segmentation
    hull_voxels = max(int(result.hulls[result.scene.reference_frame].sum()), 1)
    row = {"scene": name, "status": "done", "error": "", "segments": len(seg.segment_ids),
           "joints": len(result.kinematics.joints), "ambiguous_share": _digits(seg.ambiguous_voxels / hull_voxels),
           "seconds": round(done.seconds, 2)}
    if done.accuracy is not None:
        for key in SUMMARY_COLUMNS[7:]:
            if key in done.accuracy:
                row[key] = _digits(done.accuracy[key])
    return row


def _digits(value) -> float:
    return float(f"{float(value):.6g}")


def one_line(error: BaseException) -> str:
    """An error as one line: torchseg's own errors as they are (they name file and field), others with their type."""
    from .errors import TorchsegError

    text = " ".join(str(error).split())
    if isinstance(error, TorchsegError | FileExistsError):
        return text
    if len(text) > _MAX_ERROR:  # a foreign error may carry a whole traceback (Ray's do)
        text = text[:_MAX_ERROR] + " ..."
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


def write_summary(rows: list[dict], path: Path) -> None:
    """``summary.csv``: one row per scene, ``SUMMARY_COLUMNS``."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, SUMMARY_COLUMNS, extrasaction="ignore")
        w.writeheader()
        for row in rows:
            w.writerow({k: row.get(k, "") for k in SUMMARY_COLUMNS})
    os.replace(tmp, path)


def write_index(rows: list[dict], path: Path) -> None:
    """``index.html``: every scene with its status; a complete run links its report.html behind render.png."""
    cells = []
    for row in rows:
        name = html.escape(row["scene"])
        run = path.parent / row["scene"]
        complete = row["status"] in ("done", "skipped")
        thumb = ""
        if complete and (run / "render.png").is_file():
            thumb = f'<img src="{name}/render.png" alt="{name}" width="200">'
        link = f'<a href="{name}/report.html">{thumb or name}</a>' if complete and (run / "report.html").is_file() \
            else thumb
        share, iou = row.get("ambiguous_share", ""), row.get("mean_iou", "")
        values = [name, row["status"], row.get("segments", ""), row.get("joints", ""),
                  "" if share == "" else f"{100 * float(share):.1f} %", row.get("seconds", ""),
                  "" if iou == "" else f"{float(iou):.3f}", html.escape(str(row.get("error", "")))]
        cells.append(f'<tr class="{row["status"]}"><td>{link}</td>' + "".join(f"<td>{v}</td>" for v in values)
                     + "</tr>")
    page = f"""<!doctype html>
<html><head><meta charset="utf-8"><title>torchseg batch: {len(rows)} scenes</title>
<style>body{{font-family:sans-serif}} td,th{{padding:4px 10px;text-align:left;vertical-align:middle}}
tr.failed,tr.interrupted{{color:#b00}} tr:nth-child(even){{background:#f4f4f4}}</style></head><body>
<h1>torchseg batch: {len(rows)} scenes</h1>
<table><tr><th>run</th><th>scene</th><th>status</th><th>segments</th><th>joints</th><th>ambiguous</th>
<th>seconds</th><th>mean IoU</th><th>error</th></tr>
{chr(10).join(cells)}
</table><p>Numbers per scene in <a href="summary.csv">summary.csv</a>.</p></body></html>
"""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(page)
    os.replace(tmp, path)


def _run_here(todo, runs, config, overwrite, rows, bar) -> None:
    for scene, fp in todo:
        bar.set_postfix_str(scene.name)
        row = run_one(scene, runs, config, fp, overwrite,
                      report=lambda name, stage: bar.set_postfix_str(f"{name}: {stage}"))
        rows[scene.name] = row
        _finished(bar, row)


def _run_on_ray(ray, todo, runs, config, overwrite, rows, bar, address, cpus, gpus) -> None:
    started = not ray.is_initialized()
    if started:
        from .errors import ConfigError

        local = {} if address else {"num_cpus": os.cpu_count()}
        try:
            ray.init(address=address, include_dashboard=False, logging_level="warning", **local)
        except Exception as error:  # noqa: BLE001 - whatever Ray raises, the answer is one line
            raise ConfigError(f"--ray-address {address or '(local)'}: Ray did not start: {one_line(error)}") from None
    pending: dict = {}
    try:
        board = ray.remote(_StageBoard).options(num_cpus=0).remote()
        task = ray.remote(_ray_task).options(num_cpus=cpus, num_gpus=gpus, max_retries=0)
        threads = max(1, int(cpus))
        pending = {task.remote(scene, runs, config, fp, overwrite, board, threads): scene.name for scene, fp in todo}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            for ref in ready:
                name = pending.pop(ref)
                try:
                    row = ray.get(ref)
                except Exception as error:  # noqa: BLE001 - a worker that died fails its scene only
                    row = {"scene": name, "status": "failed", "error": one_line(error)}
                rows[name] = row
                _finished(bar, row)
            stages = ray.get(board.stages.remote())
            bar.set_postfix_str(", ".join(f"{n}: {stages.get(n, 'queued')}" for n in pending.values()), refresh=True)
    except KeyboardInterrupt:
        for ref in pending:
            ray.cancel(ref)  # a KeyboardInterrupt in the task: the run folder writer removes its temporary folder
        ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=20)
        for ref in ready:  # a scene that finished before its cancel arrived keeps its row
            try:
                rows[pending[ref]] = ray.get(ref)
            except Exception:  # noqa: BLE001 - cancelled: the row says interrupted
                continue
        for name in pending.values():  # a task killed harder than that may leave its hidden folder
            for tmp in runs.glob(f".{name}.*.tmp"):
                shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if started:
            ray.shutdown()


def _ray_task(scene, runs, config, fp, overwrite, board, threads) -> dict:
    import torch

    torch.set_num_threads(threads)
    row = run_one(scene, runs, config, fp, overwrite, report=lambda name, stage: board.set.remote(name, stage))
    return row


class _StageBoard:
    """A Ray actor holding the latest stage of each running scene, for the driver's progress bar."""

    def __init__(self):
        self._stages: dict[str, str] = {}

    def set(self, name: str, stage: str) -> None:
        self._stages[name] = stage

    def stages(self) -> dict[str, str]:
        return dict(self._stages)


def _finished(bar, row: dict) -> None:
    if row["status"] == "failed":
        bar.write(f"{row['scene']}: failed: {row['error']}", file=sys.stderr)
    bar.update(1)


def _import_ray():
    try:
        import ray
    except ImportError:
        return None
    return ray


def _read_fingerprint(run: Path) -> dict | None:
    try:
        data = json.loads((run / FINGERPRINT_FILE).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and isinstance(data.get("summary"), dict) else None


if __name__ == "__main__":
    sys.exit(main())
