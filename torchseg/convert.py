"""Convert a real capture into a FORMAT.md scene folder.

```
python -m torchseg.convert --calibration easymocap|colmap|nerfstudio|panoptic PATH
                           --masks MASKS [--points FILE] --out SCENE
                           [--cameras PATTERN,...] [--bounds X0 Y0 Z0 X1 Y1 Z1] [--reference-frame F]
                           [--threshold 128] [--scale S] [--name NAME] [--overwrite]
```

PATH is the calibration (``torchseg.importers``: each format's conventions), MASKS the
silhouettes (``importers.masks``: per-camera folders, an image pattern with ``{camera}``
and ``{frame}``, or a video per camera ``videos/{camera}.mp4``), FILE the 2-D observations
(``importers.points``: observations.csv or a tracker's per-camera arrays). Frames are counted
from the masks. Every calibrated camera (of those ``--cameras`` selects, shell patterns)
needs masks, of the calibration's image size where it has one. The silhouettes are written
as 8-bit PNGs one frame at a time, never all in memory; the scene folder appears only once
complete (``scene.write_scene``). Exit code 0 on success, 2 on bad input with one line that
names the file and the field.
"""

from __future__ import annotations

import argparse
import fnmatch
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from .cameras import DIST_LENGTHS, Cameras
from .errors import SceneError, TorchsegError
from .importers import FORMATS, read_calibration
from .importers.masks import MaskSource
from .importers.points import read_points
from .scene import SILHOUETTE_THRESHOLD, Scene, write_scene


def convert(calibration: str, path: str | Path, masks: str | Path, out: str | Path, points: str | Path | None = None,
            *, cameras: list[str] | None = None, bounds=None, reference_frame: int = 0,
            threshold: int = SILHOUETTE_THRESHOLD, scale: float = 1.0, name: str | None = None,
            overwrite: bool = False) -> Path:
    """Write the scene folder ``out`` from a calibration, masks and (optional) observations.

    calibration: a format of ``importers.FORMATS``; cameras: shell patterns selecting cameras
    by name (default all); bounds: ((x0, y0, z0), (x1, y1, z1)) for scene.json, or None;
    threshold: a mask value >= this is object; scale: multiplies the calibration's world
    units to metres (after the format's own: Panoptic's cm are already converted).
    Returns ``out``.
    """
    if not 0 < threshold <= 255:
        raise SceneError(masks, "threshold", f"expected 0 < threshold <= 255, got {threshold}")
    calib = read_calibration(calibration, path)
    if cameras:
        calib = [c for c in calib if any(fnmatch.fnmatchcase(c.name, p) for p in cameras)]
        if not calib:
            raise SceneError(path, "cameras", f"expected cameras matching {cameras}, got none")
    names = [c.name for c in calib]
    source = MaskSource(masks, names)  # refuses a camera without masks, by name
    resolution = [c.resolution or source.size(c.name) for c in calib]
    D = min(n for n in DIST_LENGTHS if n >= max(len(c.dist) for c in calib))
    dist = np.stack([np.pad(c.dist, (0, D - len(c.dist))) for c in calib])  # trailing zeros change nothing
    cams = Cameras(tuple(names), torch.from_numpy(np.stack([c.K for c in calib])),
                   torch.from_numpy(np.stack([c.R for c in calib])),
                   torch.from_numpy(np.stack([c.t for c in calib]) * scale), torch.from_numpy(dist), tuple(resolution))
    F, C = source.frames, len(names)
    if points is None:
        point_ids, uv, visible = (), np.zeros((F, C, 0, 2)), np.zeros((F, C, 0), dtype=bool)
    else:
        point_ids, uv, visible = read_points(points, names, F)
    H, W = cams.image_size
    scene = Scene(
        name=name or Path(out).name, frames=F, reference_frame=reference_frame, cameras=cams,
        # write_scene writes these blank silhouettes first; _stream_silhouettes replaces them
        # frame by frame inside its temporary folder, so the real ones are never all in memory
        silhouettes=torch.zeros(1, C, H, W, dtype=torch.bool).expand(F, C, H, W),
        point_ids=point_ids, uv=torch.from_numpy(uv), visible=torch.from_numpy(visible),
        bounds=None if bounds is None else (tuple(map(float, bounds[0])), tuple(map(float, bounds[1]))),
    )
    return write_scene(scene, out, overwrite=overwrite,
                       extra=lambda root: _stream_silhouettes(source, names, resolution, threshold, root))


def _stream_silhouettes(source: MaskSource, names, resolution, threshold: int, root: Path) -> None:
    readers = [source.read(c, size, threshold) for c, size in zip(names, resolution)]
    for f in range(source.frames):
        for c, reader in enumerate(readers):
            mask = next(reader)
            image = Image.fromarray(mask.astype(np.uint8) * 255, mode="L")
            image.save(root / "silhouettes" / names[c] / f"{f:06d}.png")
    for reader in readers:  # a video that decodes to more frames than it has packets raises here
        for _ in reader:
            pass


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m torchseg.convert", description=__doc__.split("\n\n")[0])
    p.add_argument("--calibration", nargs=2, metavar=("FORMAT", "PATH"), required=True,
                   help=f"calibration format ({', '.join(FORMATS)}) and its file or folder")
    p.add_argument("--masks", required=True, help="folder of <camera>/<frame>.png, or a pattern with {camera} "
                                                  "(a video per camera) or {camera} and {frame} (images)")
    p.add_argument("--points", help="observations.csv, or a folder / {camera} pattern of tracker arrays (.npy/.csv)")
    p.add_argument("--out", required=True, help="the scene folder to write")
    p.add_argument("--cameras", help="comma-separated shell patterns of the camera names to keep (default all)")
    p.add_argument("--bounds", nargs=6, type=float, metavar="V", help="working volume: x0 y0 z0 x1 y1 z1 (m)")
    p.add_argument("--reference-frame", type=int, default=0)
    p.add_argument("--threshold", type=int, default=SILHOUETTE_THRESHOLD, help="mask value >= this is object")
    p.add_argument("--scale", type=float, default=1.0, help="calibration units -> metres")
    p.add_argument("--name", help="scene name (default: the folder name)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing scene folder")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    kind, path = args.calibration
    if kind not in FORMATS:
        print(f"torchseg.convert: error: --calibration: expected one of {list(FORMATS)}, got {kind!r}", file=sys.stderr)
        return 2
    bounds = None if args.bounds is None else (args.bounds[:3], args.bounds[3:])
    try:
        out = convert(kind, path, args.masks, args.out, args.points,
                      cameras=args.cameras.split(",") if args.cameras else None, bounds=bounds,
                      reference_frame=args.reference_frame, threshold=args.threshold, scale=args.scale,
                      name=args.name, overwrite=args.overwrite)
    except (TorchsegError, FileExistsError) as e:
        print(f"torchseg.convert: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
