"""Count the host syncs of a small preset run: per folded frame and per ``score()`` call.

A host sync here is a tensor turned into a Python value (``item``, ``bool``, ``int``,
``float``, ``__index__``, ``tolist``, ``numpy``): on a CUDA device each one waits for
the queue to drain. The tracer patches those methods of ``torch.Tensor`` and books
every call to the torchseg line that made it (the innermost frame under
``torchseg/``), split by where it happened: inside ``ScoredRegion.score`` (the scorer's
hot path), inside ``segmentation.fold_frame`` (per folded frame), in the last frame's
``refine_history``, or elsewhere in the run. Ops whose output size depends on the data
(``nonzero``, boolean-mask indexing) sync on CUDA too but are not counted here; on a
CUDA device ``--cuda-debug`` adds ``torch.cuda.set_sync_debug_mode("warn")``, which
reports those as well.

    python tools/count_syncs.py [--preset arm_hand] [--size small] [--top 25] [--device cpu|cuda] [--as-device]
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import sys
from pathlib import Path

import torch

PACKAGE = str(Path(__file__).resolve().parents[1] / "torchseg")
CONVERSIONS = ("item", "__bool__", "__int__", "__float__", "__index__", "tolist", "numpy")


class SyncTracer:
    """Books every tensor-to-Python conversion to (phase, torchseg call site)."""

    def __init__(self):
        self.counts: collections.Counter = collections.Counter()  # (innermost phase, site) -> syncs
        self.totals: collections.Counter = collections.Counter()  # phase anywhere on the stack -> syncs
        self.phase = ["run"]
        self.depth = 0  # re-entrancy guard: conversions inside the tracer itself
        self._saved = {}

    def site(self) -> str:
        """The innermost torchseg line on the stack; a check in ``errors.py`` is booked to its caller too."""
        frame, sites = sys._getframe(2), []
        while frame is not None:
            if frame.f_code.co_filename.startswith(PACKAGE):
                path = Path(frame.f_code.co_filename).relative_to(Path(PACKAGE).parent)
                sites.append(f"{path}:{frame.f_lineno} ({frame.f_code.co_name})")
                if not frame.f_code.co_filename.endswith("errors.py"):
                    return " <- ".join(sites)
            frame = frame.f_back
        return " <- ".join(sites) or "(outside torchseg)"

    def _wrap(self, name):
        original = getattr(torch.Tensor, name)

        def counted(tensor, *args, **kwargs):
            if self.depth == 0:
                self.depth += 1
                try:
                    self.counts[(self.phase[-1], self.site())] += 1
                    for phase in set(self.phase):
                        self.totals[phase] += 1
                finally:
                    self.depth -= 1
            return original(tensor, *args, **kwargs)

        return original, counted

    def __enter__(self):
        for name in CONVERSIONS:
            self._saved[name], counted = self._wrap(name)
            setattr(torch.Tensor, name, counted)
        return self

    def __exit__(self, *exc):
        for name, original in self._saved.items():
            setattr(torch.Tensor, name, original)

    @contextlib.contextmanager
    def within(self, phase: str):
        self.phase.append(phase)
        try:
            yield
        finally:
            self.phase.pop()

    def total(self, phase: str) -> int:
        """Syncs made while ``phase`` ran, nested phases (``score()`` inside a fold) included."""
        return self.totals[phase]


def _phased(tracer: SyncTracer, owner, name: str, phase: str, calls: collections.Counter):
    """Patch ``owner.name`` so that its calls (not nested in the same phase) are booked to ``phase``."""
    original = getattr(owner, name)

    def wrapped(*args, **kwargs):
        if tracer.phase[-1] == phase:
            return original(*args, **kwargs)
        calls[phase] += 1
        with tracer.within(phase):
            return original(*args, **kwargs)

    setattr(owner, name, wrapped)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="arm_hand")
    parser.add_argument("--size", default="small")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--top", type=int, default=25, help="call sites listed per phase")
    parser.add_argument("--cuda-debug", action="store_true", help="also torch.cuda.set_sync_debug_mode('warn')")
    parser.add_argument("--as-device", action="store_true",
                        help="on the CPU, queue the stencils' moves as on a CUDA device (same results)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.as_device:
        from torchseg.motion_search import stencils

        stencils._MOVES_PER_SYNC["cpu"] = stencils._DEVICE_MOVES_PER_SYNC

    from torchseg import pipeline, scoring, segmentation
    from torchseg.config import load
    from torchseg.synthetic import make_scene

    scene = make_scene(args.preset, args.size).scene
    config = load(None, [f"device={args.device}"])
    tracer = SyncTracer()
    calls: collections.Counter = collections.Counter()
    _phased(tracer, scoring.ScoredRegion, "score", "score()", calls)
    _phased(tracer, segmentation, "fold_frame", "fold_frame", calls)
    _phased(tracer, segmentation, "refine_history", "refine_history", calls)
    if args.cuda_debug:
        torch.cuda.set_sync_debug_mode("warn")
    with tracer:
        pipeline.run(scene, config)

    policy = ", stencil moves queued as on a device" if args.as_device else ""
    print(f"host syncs of a {args.preset}/{args.size} run on {args.device}{policy} (tensor -> Python value)")
    print(f"  {'phase':<16} {'calls':>7} {'syncs':>8} {'per call':>9}   (nested score() calls included)")
    for phase in ("score()", "fold_frame", "refine_history", "run"):
        n = tracer.total(phase)
        c = calls[phase] if phase != "run" else 1
        print(f"  {phase:<16} {c:>7} {n:>8} {n / max(c, 1):>9.1f}")
    for phase, per, unit in (("score()", calls["score()"], "call"), ("fold_frame", calls["fold_frame"], "folded frame"),
                             ("refine_history", 1, "run")):
        rows = sorted(((n, site) for (p, site), n in tracer.counts.items() if p == phase), reverse=True)
        if not rows:
            continue
        print(f"\n{phase}: call sites by syncs (outside score(); per {unit})" if phase != "score()"
              else f"\n{phase}: call sites by syncs (per {unit})")
        for n, site in rows[: args.top]:
            print(f"  {n:>7} {n / max(per, 1):>9.2f}  {site}")
        if len(rows) > args.top:
            print(f"  ... {len(rows) - args.top} more sites, {sum(n for n, _ in rows[args.top:])} syncs")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
