"""Typed errors raised at torchseg's public boundaries.

Every error says what was expected and ends with what was received, so that a
user can fix the input without reading the code.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch


class TorchsegError(Exception):
    """Base class of every error torchseg raises on purpose."""


class ShapeError(TorchsegError, ValueError):
    """A tensor argument has the wrong shape, dtype or content."""


class ConfigError(TorchsegError, ValueError):
    """A configuration key or value is unknown or out of range."""


class SceneError(TorchsegError, ValueError):
    """A scene folder is malformed: the message names the file and the field."""

    def __init__(self, path: str | Path, field: str | None, message: str):
        self.path = str(path)
        self.field = field
        where = f"{self.path}" + (f" [{field}]" if field else "")
        super().__init__(f"{where}: {message}")


def check_shape(name: str, tensor: torch.Tensor, expected: Sequence[int | str | None]) -> None:
    """Raise ``ShapeError`` unless ``tensor`` has the shape pattern ``expected``.

    ``expected`` holds ints (exact sizes), strings (a named size such as ``"N"``; equal
    names must have equal sizes) or None (any size); a leading ``"*"`` admits any number
    of leading dimensions. Example: ``check_shape("R", R, ("K", 3, 3))``.
    """
    if not isinstance(tensor, torch.Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor of shape {_fmt(expected)}, got {type(tensor).__name__}")
    shape = tuple(tensor.shape)
    pattern = list(expected)
    if pattern and pattern[0] == "*":
        pattern = pattern[1:]
        ok = len(shape) >= len(pattern)
        shape_tail = shape[len(shape) - len(pattern):] if ok else shape
    else:
        ok = len(shape) == len(pattern)
        shape_tail = shape
    named: dict[str, int] = {}
    if ok:
        for size, want in zip(shape_tail, pattern):
            if want is None:
                continue
            if isinstance(want, str):
                if named.setdefault(want, size) != size:
                    ok = False
            elif size != want:
                ok = False
    if not ok:
        raise ShapeError(f"{name}: expected shape {_fmt(expected)}, got {shape}")


def check_finite(name: str, tensor: torch.Tensor) -> None:
    """Raise ``ShapeError`` if ``tensor`` holds a NaN or an infinity."""
    if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
        bad = (~torch.isfinite(tensor)).nonzero()[0].tolist()
        raise ShapeError(f"{name}: expected finite values, got a non-finite value at index {bad}")


def _fmt(expected: Sequence[int | str | None]) -> str:
    return "(" + ", ".join("?" if e is None else str(e) for e in expected) + ")"
