"""Image files: decoding with truncation checks, and case-insensitive file lookup."""

from __future__ import annotations

import os
import threading

import cv2
import numpy as np

from dnet_jax.data.pipeline import BadSampleError

_JPEG_EXTS = (".jpg", ".jpeg")
_IMREAD_RGB = getattr(cv2, "IMREAD_COLOR_RGB", None)  # decode straight to RGB (OpenCV >= 4.10)


class CorruptImageError(BadSampleError):
    """An image file that exists but does not decode completely."""


class MissingFrameError(BadSampleError):
    """A frame that vanished after the dataset checked its files."""


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Decode an image file to (H, W, 3) uint8 RGB.

    Truncation is detected from the container (JPEG must end with the EOI marker FFD9, PNG with
    its IEND chunk), since libjpeg fills a truncated image with grey instead of failing.

    Raises:
      MissingFrameError: the file does not exist.
      CorruptImageError: the file is empty, truncated or does not decode; names the file.
    """
    path = str(path)
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise MissingFrameError(f"image {path} does not exist", path) from None
    if data.size == 0:
        raise CorruptImageError(f"image {path} is empty", path)
    head, tail = data[:8].tobytes(), data[-64:].tobytes()
    if head[:2] == b"\xff\xd8" and b"\xff\xd9" not in tail:
        raise CorruptImageError(f"image {path} is a truncated JPEG (no end-of-image marker)", path)
    if head == b"\x89PNG\r\n\x1a\n" and b"IEND" not in tail:
        raise CorruptImageError(f"image {path} is a truncated PNG (no IEND chunk)", path)
    img = cv2.imdecode(data, _IMREAD_RGB) if _IMREAD_RGB is not None else None
    if img is None:
        img = cv2.imdecode(data, cv2.IMREAD_COLOR)
        img = None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img is None or img.ndim != 3:
        raise CorruptImageError(f"image {path} could not be decoded", path)
    return img


class DirIndex:
    """Cached, case-insensitive directory listings (one ``listdir`` per folder)."""

    def __init__(self):
        self._dirs: dict[str, dict[str, str] | None] = {}
        self._lock = threading.Lock()

    def _listing(self, d: str) -> dict[str, str] | None:
        if d not in self._dirs:
            try:
                names = os.listdir(d)
            except (FileNotFoundError, NotADirectoryError):
                listing = None
            else:
                listing = {}
                for n in names:
                    listing.setdefault(n.lower(), n)
            with self._lock:
                self._dirs[d] = listing
        return self._dirs[d]

    def resolve(self, path: str) -> str | None:
        """The existing file matching ``path`` (case-insensitive, .jpg ~ .jpeg), else None."""
        d, name = os.path.split(path)
        listing = self._listing(d)
        if listing is None:
            return None
        stem, ext = os.path.splitext(name.lower())
        exts = _JPEG_EXTS if ext in _JPEG_EXTS else (ext,)
        for e in exts:
            hit = listing.get(stem + e)
            if hit is not None:
                return os.path.join(d, hit)
        return None

    def forget(self) -> None:
        with self._lock:
            self._dirs.clear()
