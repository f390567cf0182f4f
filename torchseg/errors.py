"""Typed errors raised at torchseg's public boundaries.

Every error says what was expected and ends with what was received, so that a
user can fix the input without reading the code.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch


class TorchsegError(Exception):
    """Base class of every error torchseg raises on purpose."""


class ShapeError(TorchsegError, ValueError):
    """A tensor argument has the wrong shape, dtype or content."""


class ConfigError(TorchsegError, ValueError):
    """A configuration key or value is unknown or out of range."""


class TorchsegWarning(UserWarning):
    """A result torchseg computed on purpose despite a fault it met (a dropped view, a fallback).

    ``pipeline.run`` collects every one raised during a run into ``RunResult.warnings``, and
    the run folder writes them to summary.json, segments.json and report.html.
    """


class SceneError(TorchsegError, ValueError):
    """A scene folder is malformed: the message names the file and the field."""

    def __init__(self, path: str | Path, field: str | None, message: str):
        self.path = str(path)
        self.field = field
        where = f"{self.path}" + (f" [{field}]" if field else "")
        super().__init__(f"{where}: {message}")


def check_number(name: str, value, *, integer: bool = False, minimum: float | None = None,
                 above: float | None = None, maximum: float | None = None, expected: str | None = None) -> None:
    """Raise ``ConfigError`` unless ``value`` is a finite number (an int when ``integer``; never a bool)
    with ``value >= minimum``, ``value > above`` and ``value <= maximum`` (each when given).

    The one range check of every config's ``__post_init__``: ``check_number("hull.voxel_size", v, above=0)`` ->
    "hull.voxel_size: expected a finite number > 0, got 0.0". ``expected`` words the requirement
    instead where a section's messages have their own wording ("a positive number").
    """
    kinds = (int,) if integer else (int, float)
    ok = isinstance(value, kinds) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (minimum is None or value >= minimum) and (above is None or value > above)
    ok = ok and (maximum is None or value <= maximum)
    if not ok:
        if expected is None:
            bounds = [f">= {minimum}" if minimum is not None else "", f"> {above}" if above is not None else "",
                      f"<= {maximum}" if maximum is not None else ""]
            expected = ("an integer" if integer else "a finite number") + " " + " and ".join(b for b in bounds if b)
        raise ConfigError(f"{name}: expected {expected}, got {plain(value)}")


def check_choice(name: str, value, choices) -> None:
    """Raise ``ConfigError`` unless ``value`` is one of ``choices``: "name: expected one of [...], got 'x'"."""
    if isinstance(value, bool) or value not in choices:
        raise ConfigError(f"{name}: expected one of {list(choices)}, got {plain(value)}")


def check_flag(name: str, value) -> None:
    """Raise ``ConfigError`` unless ``value`` is a bool: "name: expected true or false, got 'yes'"."""
    if not isinstance(value, bool):
        raise ConfigError(f"{name}: expected true or false, got {plain(value)}")


def plain(value) -> str:
    """A value as a user wrote it: numpy scalars as Python ones (``'abc'``, not ``np.str_('abc')``)."""
    if isinstance(value, np.generic):
        value = value.item()
    return repr(value)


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


def check_all_finite(named: dict[str, torch.Tensor]) -> None:
    """``check_finite`` of every ``{name: tensor}`` with one host sync when all are finite."""
    flags = [torch.isfinite(t).all() for t in named.values() if t.is_floating_point() and t.numel()]
    if flags and not bool(torch.stack(flags).all()):
        for name, tensor in named.items():
            check_finite(name, tensor)


def _fmt(expected: Sequence[int | str | None]) -> str:
    return "(" + ", ".join("?" if e is None else str(e) for e in expected) + ")"
