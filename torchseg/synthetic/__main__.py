"""Write a synthetic preset scene to a folder: ``python -m torchseg.synthetic arm scenes/arm``,
or ``python -m torchseg.synthetic random --seed 7 scenes/random7`` for a procedural one."""

from __future__ import annotations

import argparse
import sys

from ..errors import TorchsegError
from . import SCENES, SIZES, make_scene


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m torchseg.synthetic", description=__doc__)
    p.add_argument("preset", choices=SCENES, help="a preset, or random (the procedural scene of --seed)")
    p.add_argument("out", help="scene folder to write (must not exist unless --overwrite)")
    p.add_argument("--size", choices=SIZES, default="full")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frames", type=int, default=None)
    p.add_argument("--noise-px", type=float, default=None)
    p.add_argument("--dropout", type=float, default=None)
    p.add_argument("--no-occlusion", action="store_true")
    p.add_argument("--hide", nargs="*", default=(), help="segments that get no observation points")
    p.add_argument("--overwrite", action="store_true")
    a = p.parse_args(argv)
    try:
        syn = make_scene(a.preset, a.size, a.seed, frames=a.frames, noise_px=a.noise_px, dropout=a.dropout,
                         occlusion=False if a.no_occlusion else None, hidden_segments=tuple(a.hide))
        path = syn.write(a.out, overwrite=a.overwrite)
    except (TorchsegError, FileExistsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {path}: {syn.scene.frames} frames, {len(syn.scene.cameras)} cameras, "
          f"{len(syn.scene.point_ids)} points, {len(syn.truth.segment_names)} segments")
    return 0


if __name__ == "__main__":
    sys.exit(main())
