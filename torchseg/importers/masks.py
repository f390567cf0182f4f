"""Silhouette sources for ``convert``: image folders, image patterns, or one video per camera.

- a folder ``MASKS`` of per-camera folders ``MASKS/<camera>/<frame>.<png|jpg|...>``, any
  (zero-padded or not) numbering: frame numbers are the last run of digits of each file name;
- a pattern with ``{camera}`` and ``{frame}`` fields naming images, e.g.
  ``masks/{camera}/mask_{frame}.png`` (``{frame}``: digits, in the file name);
- a pattern with only ``{camera}`` naming one video per camera, e.g. ``videos/{camera}.mp4``,
  decoded with PyAV in order, every frame (no seeking, so frame-accurate).

Frames are counted from the masks: every camera must have the same frame numbers (images)
or the same number of frames (videos); the lowest number is frame 0. A mask is grey (RGB is
converted; an alpha channel, where present, is the mask) and thresholded: value >=
``threshold`` is object, so soft (anti-aliased, compressed) masks give binary silhouettes.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from PIL import Image

from ..errors import SceneError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")


class MaskSource:
    """Where each camera's masks come from; ``frames`` (F) counted, ``size(camera)`` (w, h)."""

    def __init__(self, spec: str | Path, cameras: list[str]):
        self.spec = str(spec)
        self.cameras = list(cameras)
        self.video = "{camera}" in self.spec and "{frame}" not in self.spec
        if self.video:
            self.files = {c: Path(self.spec.replace("{camera}", c)) for c in self.cameras}
            for c, file in self.files.items():
                if not file.is_file():
                    raise SceneError(file, "masks", f"camera {c!r}: expected its mask video, got no such file")
            counts = {c: _count_frames(f) for c, f in self.files.items()}
            self.frames = _same(counts, "frames", self.spec)
        else:
            per_camera = {c: self._images(c) for c in self.cameras}
            numbers = {c: tuple(sorted(files)) for c, files in per_camera.items()}
            first = self.cameras[0]
            for c in self.cameras:
                if numbers[c] != numbers[first]:
                    missing = sorted(set(numbers[first]) ^ set(numbers[c]))[:3]
                    raise SceneError(self._where(c), "frames", f"camera {c!r}: expected the frame numbers of camera "
                                                               f"{first!r}, got a different set (e.g. {missing})")
            self.images = {c: [per_camera[c][n] for n in numbers[c]] for c in self.cameras}
            self.frames = len(numbers[first])
        if self.frames == 0:
            raise SceneError(self.spec, "frames", "expected at least one mask per camera, got none")

    def _where(self, camera: str) -> Path:
        if "{camera}" in self.spec:
            return Path(self.spec.replace("{camera}", camera).replace("{frame}", "*"))
        return Path(self.spec) / camera

    def _images(self, camera: str) -> dict[int, Path]:
        """Frame number -> image file of one camera."""
        if "{camera}" in self.spec:
            pattern = self.spec.replace("{camera}", camera)
            folder = Path(pattern).parent
            regex = re.compile(re.escape(Path(pattern).name).replace(re.escape("{frame}"), r"(\d+)") + "$")
            if not folder.is_dir():
                raise SceneError(folder, "masks", f"camera {camera!r}: expected a folder of masks, got none")
            found = {}
            for file in folder.iterdir():
                m = regex.match(file.name)
                if m:
                    found[int(m.group(1))] = file
        else:
            folder = Path(self.spec) / camera
            if not folder.is_dir():
                raise SceneError(folder, "masks", f"camera {camera!r}: expected a folder of masks, got no such folder")
            found = {}
            for file in folder.iterdir():
                digits = re.findall(r"\d+", file.stem)
                if file.suffix.lower() in IMAGE_SUFFIXES and digits:
                    number = int(digits[-1])
                    if number in found:
                        raise SceneError(file, "frame",
                                         f"camera {camera!r}: frame {number} also in {found[number].name}")
                    found[number] = file
        if not found:
            raise SceneError(self._where(camera), "masks", f"camera {camera!r}: expected mask images, got none")
        return found

    def size(self, camera: str) -> tuple[int, int]:
        """(width, height) of a camera's masks."""
        if self.video:
            import av

            with av.open(str(self.files[camera])) as container:
                stream = container.streams.video[0]
                return stream.codec_context.width, stream.codec_context.height
        with Image.open(self.images[camera][0]) as img:
            return img.size

    def read(self, camera: str, size: tuple[int, int], threshold: int) -> Iterator[np.ndarray]:
        """The camera's masks (h, w) bool in frame order, each checked to be ``size`` (w, h)."""
        if self.video:
            yield from _video_masks(self.files[camera], camera, size, threshold, self.frames)
            return
        for file in self.images[camera]:
            try:
                with Image.open(file) as img:
                    _check_size(file, camera, img.size, size)
                    band = img.convert("RGBA").getchannel("A") if _has_alpha(img) else img.convert("L")
                    yield np.asarray(band) >= threshold
            except SceneError:
                raise
            except (OSError, ValueError, SyntaxError) as e:
                raise SceneError(file, "image", f"expected a readable image, got {type(e).__name__}: {e}") from e


def _has_alpha(img) -> bool:
    return img.mode in ("RGBA", "LA", "PA") or "transparency" in img.info


def _check_size(file, camera: str, got: tuple[int, int], want: tuple[int, int]) -> None:
    if tuple(got) != tuple(want):
        raise SceneError(file, "size", f"camera {camera!r}: expected {want[0]}x{want[1]} (width x height, the "
                                       f"calibration's), got {got[0]}x{got[1]}")


def _same(counts: dict, what: str, spec: str) -> int:
    values = set(counts.values())
    if len(values) > 1:
        raise SceneError(spec, what, f"expected the same number of {what} for every camera, got {counts}")
    return values.pop()


def _count_frames(file: Path) -> int:
    """Frames of a video, counted by demuxing its packets (one per frame; nothing decoded)."""
    import av

    try:
        with av.open(str(file)) as container:
            stream = container.streams.video[0]
            return sum(1 for packet in container.demux(stream) if packet.size)
    except (av.error.FFmpegError, IndexError) as e:
        raise SceneError(file, "video", f"expected a readable video, got {type(e).__name__}: {e}") from e


def _video_masks(file: Path, camera: str, size, threshold: int, frames: int) -> Iterator[np.ndarray]:
    import av

    n = 0
    try:
        with av.open(str(file)) as container:
            for frame in container.decode(video=0):
                if n == 0:
                    _check_size(file, camera, (frame.width, frame.height), size)
                yield frame.to_ndarray(format="gray") >= threshold
                n += 1
    except av.error.FFmpegError as e:
        raise SceneError(file, "video", f"expected a readable video, got {type(e).__name__}: {e}") from e
    if n != frames:
        raise SceneError(file, "frames", f"camera {camera!r}: expected {frames} decoded frames (its packets), got {n}")
