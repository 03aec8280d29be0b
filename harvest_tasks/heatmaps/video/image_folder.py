"""An image folder as a camera's frames: one image per frame (*.jpg|jpeg|png in natural order,
frame2 before frame10), read by index with OpenCV."""

from __future__ import annotations

import os
import re
import time
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from harvest_tasks.heatmaps.video.frame_source import FrameSource, VideoError

__all__ = ["IMAGE_SUFFIXES", "ImageFolderSource", "list_images"]

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def _natural_key(name: str) -> list:
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def list_images(folder: str | os.PathLike) -> list[Path]:
    """The frames of an image folder: *.jpg|jpeg|png, in natural order (frame2 before frame10)."""
    folder = Path(folder)
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
    return sorted(files, key=lambda p: _natural_key(p.name))


class ImageFolderSource(FrameSource):
    """One image per frame (*.jpg|jpeg|png in natural order), read by index."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.is_dir():
            raise VideoError(f"{self.path}: no such image folder")
        self.files = list_images(self.path)
        self.seconds = {"decode": 0.0, "convert": 0.0}
        if not self.files:
            raise VideoError(f"{self.path}: no images (*.jpg, *.jpeg, *.png) in the folder")
        self._size: tuple[int, int] | None = None

    @property
    def num_frames(self) -> int:
        return len(self.files)

    @property
    def size(self) -> tuple[int, int]:
        if self._size is None:
            image = self._load(0, "bgr")
            self._size = (image.shape[1], image.shape[0])
        return self._size

    def _load(self, index: int, channels: str = "rgb") -> np.ndarray:
        path = self.files[index]
        started = time.perf_counter()
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        decoded = time.perf_counter()
        self.seconds["decode"] += decoded - started
        if image is None:
            raise VideoError(f"{path}: cannot read the image (frame {index} of {self.path})")
        if channels == "rgb":
            image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
            self.seconds["convert"] += time.perf_counter() - decoded
        return image

    def read(self, frame_indices: Iterable[int], channels: str = "rgb") -> list[np.ndarray]:
        indices = self._check_indices(frame_indices, channels)
        out = []
        for i in indices:
            if i >= len(self.files):
                raise VideoError(f"{self.path}: frame {i} does not exist: the folder has {len(self.files)} images, "
                                 f"the last frame is {len(self.files) - 1}")
            image = self._load(i, channels)
            size = (image.shape[1], image.shape[0])
            if size != self.size:
                raise VideoError(f"{self.files[i]}: image is {size[0]}x{size[1]}, the folder's first is "
                                 f"{self.size[0]}x{self.size[1]}")
            out.append(image)
        return out
