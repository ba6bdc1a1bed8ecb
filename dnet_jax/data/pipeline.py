"""Input pipeline: Monodepth2's per-sample transforms and a threaded, sharded, resumable loader.

Numpy, cv2 and PIL only (the data side never imports JAX). Transforms: :func:`resize_pyramid`
(``area`` | ``lanczos``, (H/2^s, W/2^s) per scale s), :func:`sample_jitter` /
:func:`apply_jitter` (one colour jitter per sample), :func:`scaled_intrinsics` (K in pixels of
each scale; a flip gives ``c_x' = W_s − 1 − c_x``), :func:`stereo_transform`. :class:`Loader`
is a thread pool, deterministic per ``(seed, epoch)``: order from ``default_rng([seed, epoch])``,
sample i's augmentation from ``default_rng([seed, epoch, i])``. Flip convention: docs/data.md.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import math
import threading
from dataclasses import dataclass
from typing import Any, Iterator, Protocol

import cv2
import numpy as np
from PIL import Image

from dnet_jax.camera import intrinsics

# Monodepth2's normalised KITTI intrinsics as the (4, 4) form the samples carry.
MONODEPTH2_K = intrinsics(1.0, 1.0, homogeneous=True)

# Monodepth2's augmentation ranges (torchvision ColorJitter arguments).
BRIGHTNESS, CONTRAST, SATURATION, HUE = 0.2, 0.2, 0.2, 0.1


# --------------------------------------------------------------------------------------------
# Resizing


def scale_shape(height: int, width: int, scale: int) -> tuple[int, int]:
    """``(H // 2^s, W // 2^s)``: the size of scale s, as Monodepth2 computes it."""
    return height // (2**scale), width // (2**scale)


def _unit_pyramid(level, height: int, width: int, num_scales: int, out) -> list[np.ndarray]:
    """``level(h, w)`` (an (h, w, 3) uint8 image) / 255 as float32 for the size of every scale s,
    written into ``out[s]`` when given; an empty scale raises ValueError."""
    res = []
    for s in range(num_scales):
        h, w = scale_shape(height, width, s)
        if h < 1 or w < 1:
            raise ValueError(f"scale {s} of {height}x{width} is empty; use fewer scales")
        dst = np.empty((h, w, 3), np.float32) if out is None else out[s]
        np.multiply(level(h, w), np.float32(1.0 / 255.0), out=dst, casting="unsafe")
        res.append(dst)
    return res


def area_pyramid(
    raw: np.ndarray, height: int, width: int, num_scales: int, out=None, flip: bool = False
) -> list[np.ndarray]:
    """Area-resize one raw frame to every scale (each level from the raw frame).

    Args:
      raw: (h, w, 3) uint8 RGB image at its native size.
      height, width: scale-0 size (H, W).
      num_scales: number of scales.
      out: optional preallocated float32 destinations, one per scale.
      flip: mirror the columns (``u -> W_s − 1 − u``).
    Returns:
      ``num_scales`` float32 arrays, scale s of shape (H/2^s, W/2^s, 3), values in [0, 1].
    """

    def level(h: int, w: int) -> np.ndarray:
        same = raw.shape[:2] == (h, w)
        img = raw if same else cv2.resize(raw, (w, h), interpolation=cv2.INTER_AREA)
        return img[:, ::-1] if flip else img

    return _unit_pyramid(level, height, width, num_scales, out)


def lanczos_pyramid(
    raw: np.ndarray, height: int, width: int, num_scales: int, out=None, flip: bool = False
) -> list[np.ndarray]:
    """The reference loader's pyramid: PIL's antialiased Lanczos-3, scale s made from scale s−1.

    ``I_0 = lanczos(raw, H, W)``, ``I_s = lanczos(I_{s−1}, H/2^s, W/2^s)``, each an 8-bit image
    (torchvision's ``Resize(..., interpolation=ANTIALIAS)`` on PIL images, applied in a chain);
    the flip is applied to the raw frame first, as the reference's ``get_color`` does.

    Args / returns: as :func:`area_pyramid`.
    """
    chain = [Image.fromarray(np.ascontiguousarray(raw[:, ::-1] if flip else raw))]

    def level(h: int, w: int) -> np.ndarray:
        if chain[-1].size != (w, h):
            chain.append(chain[-1].resize((w, h), Image.Resampling.LANCZOS))
        return np.asarray(chain[-1])

    return _unit_pyramid(level, height, width, num_scales, out)


RESIZE_FILTERS = {"area": area_pyramid, "lanczos": lanczos_pyramid}


def resize_pyramid(
    raw: np.ndarray,
    height: int,
    width: int,
    num_scales: int,
    out: list[np.ndarray] | None = None,
    flip: bool = False,
    resize_filter: str = "area",
) -> list[np.ndarray]:
    """:func:`area_pyramid` or :func:`lanczos_pyramid` by name (a key of ``RESIZE_FILTERS``)."""
    try:
        make = RESIZE_FILTERS[resize_filter]
    except KeyError:
        raise ValueError(
            f"resize filter {resize_filter!r} is not one of {', '.join(RESIZE_FILTERS)}"
        ) from None
    return make(raw, height, width, num_scales, out=out, flip=flip)


# --------------------------------------------------------------------------------------------
# Colour jitter


@dataclass(frozen=True)
class Jitter:
    """One draw of colour-jitter parameters, shared by all frames of a sample.

    ``order`` is a permutation of (0 brightness, 1 contrast, 2 saturation, 3 hue); the factors
    are multiplicative for the first three and a hue shift in turns for the last.
    """

    order: tuple[int, ...]
    brightness: float
    contrast: float
    saturation: float
    hue: float


def sample_jitter(
    rng: np.random.Generator,
    brightness: float = BRIGHTNESS,
    contrast: float = CONTRAST,
    saturation: float = SATURATION,
    hue: float = HUE,
) -> Jitter:
    """Draw parameters as torchvision's ``ColorJitter.get_params``: factors uniform in
    ``[1−b, 1+b]`` etc., hue uniform in ``[−h, h]``, and a random order of the four."""
    order = tuple(int(i) for i in rng.permutation(4))
    b = float(rng.uniform(max(0.0, 1 - brightness), 1 + brightness))
    c = float(rng.uniform(max(0.0, 1 - contrast), 1 + contrast))
    s = float(rng.uniform(max(0.0, 1 - saturation), 1 + saturation))
    h = float(rng.uniform(-hue, hue))
    return Jitter(order, b, c, s, h)


_LUMA = (0.299, 0.587, 0.114)


def _gray(img: np.ndarray) -> np.ndarray:
    """ITU-R 601 luma ``0.299 R + 0.587 G + 0.114 B`` of (H, W, 3) float32 -> (H, W, 1)."""
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)[..., None]


def apply_jitter(img: np.ndarray, p: Jitter) -> np.ndarray:
    """Apply a :class:`Jitter` to one float32 RGB image in [0, 1] (H, W, 3).

    brightness: ``x·b``; contrast: ``c·x + (1−c)·mean(gray(x))``; saturation:
    ``s·x + (1−s)·gray(x)``; hue: rotate H of HSV by ``h`` turns. Each step clips to [0, 1]
    (torchvision semantics).
    """
    out = np.ascontiguousarray(img, dtype=np.float32)
    for op in p.order:
        if op == 0:
            out = out * np.float32(p.brightness)
        elif op == 1:
            m = cv2.mean(out)
            mean = np.float32(sum(w * c for w, c in zip(_LUMA, m[:3])))
            out = out * np.float32(p.contrast) + np.float32(1 - p.contrast) * mean
        elif op == 2:
            out = out * np.float32(p.saturation) + np.float32(1 - p.saturation) * _gray(out)
        else:
            if p.hue == 0.0:
                continue
            h, sat, val = cv2.split(cv2.cvtColor(out, cv2.COLOR_RGB2HSV))  # H in [0, 360)
            h += np.float32(360.0 * p.hue)
            h[h < 0] += np.float32(360.0)
            h[h >= 360] -= np.float32(360.0)
            out = cv2.cvtColor(cv2.merge([h, sat, val]), cv2.COLOR_HSV2RGB)
        np.clip(out, 0.0, 1.0, out=out)
    return out


# --------------------------------------------------------------------------------------------
# Geometry that follows the images


def scaled_intrinsics(
    K_norm: np.ndarray, height: int, width: int, num_scales: int, flip: bool = False
) -> list[np.ndarray]:
    """Normalised K -> pixels of each scale: ``K_s[0] = K_n[0]·W_s``, ``K_s[1] = K_n[1]·H_s``.

    With ``flip``, ``c_x`` becomes ``W_s − 1 − c_x`` (module docstring).

    Args:
      K_norm: (4, 4) normalised intrinsics (fx/W, fy/H, cx/W, cy/H).
    Returns:
      ``num_scales`` (4, 4) float32 matrices.
    """
    out = []
    for s in range(num_scales):
        h, w = scale_shape(height, width, s)
        K = np.array(K_norm, dtype=np.float64).copy()
        K[0, :] *= w
        K[1, :] *= h
        if flip:
            K[0, 2] = (w - 1) - K[0, 2]
        out.append(K.astype(np.float32))
    return out


def stereo_transform(side: str | None, flip: bool, enabled: bool = True) -> np.ndarray:
    """Monodepth2's ``stereo_T``: identity with ``T[0, 3] = side_sign · baseline_sign · 0.1``,
    side_sign −1 for 'l' and +1 for 'r', baseline_sign −1 when flipped. Identity when
    ``enabled`` is false (no 's' frame)."""
    T = np.eye(4, dtype=np.float32)
    if enabled:
        side_sign = -1.0 if side == "l" else 1.0
        baseline_sign = -1.0 if flip else 1.0
        T[0, 3] = side_sign * baseline_sign * 0.1
    return T


# --------------------------------------------------------------------------------------------
# Loader


class SampleSource(Protocol):
    """What :class:`Loader` needs from a dataset."""

    skip_bad: bool

    def __len__(self) -> int: ...

    def __getitem__(self, index: int, rng: np.random.Generator | None = None) -> dict: ...


class BadSampleError(ValueError):
    """A sample that cannot be built (corrupt image etc); ``path`` names the file."""

    def __init__(self, message: str, path: str):
        super().__init__(message)
        self.path = path


def sample_rng(seed: int, epoch: int, index: int, attempt: int = 0) -> np.random.Generator:
    """The Generator for one sample's augmentation: ``default_rng([seed, epoch, index, attempt])``."""
    return np.random.default_rng([int(seed), int(epoch), int(index), int(attempt)])


def epoch_order(n: int, seed: int, epoch: int, shuffle: bool) -> np.ndarray:
    """The dataset indices in the order epoch ``epoch`` visits them."""
    if not shuffle:
        return np.arange(n, dtype=np.int64)
    return np.random.default_rng([int(seed), int(epoch)]).permutation(n).astype(np.int64)


def collate(samples: list[dict]) -> dict[str, np.ndarray]:
    """Stack a list of sample dicts key by key (batch axis first)."""
    keys = samples[0].keys()
    out = {}
    for k in keys:
        try:
            out[k] = np.stack([s[k] for s in samples])
        except ValueError as e:
            shapes = sorted({np.shape(s[k]) for s in samples})
            raise ValueError(f"cannot batch key {k!r}: samples have shapes {shapes}") from e
    return out


def pad_batch(size: int, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    """Each (m, …) array, m ≤ size, padded to (size, …) with copies of its last item, so that one
    compiled batch size serves every batch of a pass; the caller keeps the first m results."""
    return tuple(
        np.concatenate([a, np.repeat(a[-1:], size - len(a), 0)]) if len(a) < size else a
        for a in arrays
    )


class _BatchBuilder:
    """Batch arrays filled in place by the workers (each copies its own sample into its slot)."""

    def __init__(self, size: int):
        self.size = size
        self.batch: dict[str, np.ndarray] | None = None
        self._lock = threading.Lock()

    def put(self, slot: int, sample: dict) -> None:
        with self._lock:
            if self.batch is None:
                self.batch = {
                    k: np.empty((self.size,) + np.shape(v), np.asarray(v).dtype)
                    for k, v in sample.items()
                }
        for k, v in sample.items():
            dst = self.batch.get(k)
            if dst is None or dst.shape[1:] != np.shape(v):
                raise ValueError(
                    f"cannot batch key {k!r}: sample shape {np.shape(v)} differs from "
                    f"{None if dst is None else dst.shape[1:]}"
                )
            dst[slot] = v


class Loader:
    """Batches of a dataset, deterministic per (seed, epoch), sharded across hosts.

    The global batch of step k holds positions ``[k·B·P, (k+1)·B·P)`` of the epoch order
    (B = ``batch_size`` per host, P = ``process_count``); host p takes its slice
    ``[p·B, (p+1)·B)`` of it. ``len(loader)`` is the number of steps per epoch; iteration starts
    at ``start_step`` (for resuming mid-epoch with the same data order).

    With ``dataset.skip_bad`` true, a sample whose image is corrupt is replaced by the next
    position of the epoch order (wrapping around); ``skipped`` counts those and ``bad_files``
    names them. Otherwise the error propagates naming the file.
    """

    def __init__(
        self,
        dataset: SampleSource,
        batch_size: int,
        shuffle: bool,
        seed: int,
        epoch: int = 0,
        num_workers: int = 2,
        drop_last: bool = True,
        process_index: int = 0,
        process_count: int = 1,
        prefetch: int = 2,
        start_step: int = 0,
    ):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if not 0 <= process_index < process_count:
            raise ValueError(
                f"process_index must be in [0, process_count={process_count}), got {process_index}"
            )
        if num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {num_workers}")
        self.dataset = dataset
        self.batch_size = int(batch_size)
        self.shuffle = bool(shuffle)
        self.seed = int(seed)
        self.epoch = int(epoch)
        self.num_workers = int(num_workers)
        self.drop_last = bool(drop_last)
        self.process_index = int(process_index)
        self.process_count = int(process_count)
        self.prefetch = max(1, int(prefetch))
        self.start_step = int(start_step)
        self.skipped = 0
        self.bad_files: list[str] = []
        self._lock = threading.Lock()
        if len(self) == 0:
            raise ValueError(
                f"dataset of {len(dataset)} samples gives no batch of {batch_size} per host "
                f"x {process_count} hosts with drop_last={drop_last}"
            )
        if not 0 <= self.start_step <= len(self):
            raise ValueError(f"start_step must be in [0, {len(self)}], got {start_step}")

    @property
    def global_batch_size(self) -> int:
        return self.batch_size * self.process_count

    def __len__(self) -> int:
        n = len(self.dataset)
        g = self.global_batch_size
        return n // g if self.drop_last else math.ceil(n / g)

    def set_epoch(self, epoch: int, start_step: int = 0) -> None:
        """Select the epoch (and step within it) the next iteration produces."""
        self.epoch = int(epoch)
        self.start_step = int(start_step)

    def step_indices(self, step: int) -> np.ndarray:
        """Dataset indices of this host's part of global batch ``step``."""
        order = epoch_order(len(self.dataset), self.seed, self.epoch, self.shuffle)
        return self._host_slice(order, step)

    def _host_slice(self, order: np.ndarray, step: int) -> np.ndarray:
        g = self.global_batch_size
        glob = order[step * g : (step + 1) * g]
        per = math.ceil(len(glob) / self.process_count)
        return glob[self.process_index * per : (self.process_index + 1) * per]

    def _load_into(
        self, order: np.ndarray, position: int, builder: "_BatchBuilder", slot: int
    ) -> None:
        builder.put(slot, self._load(order, position))

    def _load(self, order: np.ndarray, position: int) -> dict:
        n = len(order)
        index = int(order[position])
        for attempt in range(n):
            idx = int(order[(position + attempt) % n])
            try:
                return self.dataset.__getitem__(
                    idx, sample_rng(self.seed, self.epoch, index, attempt)
                )
            except BadSampleError as e:
                if not getattr(self.dataset, "skip_bad", False):
                    raise
                with self._lock:
                    self.skipped += 1
                    if e.path not in self.bad_files:
                        self.bad_files.append(e.path)
        raise ValueError(
            f"every sample of the dataset is bad; first bad file: {self.bad_files[:1]}"
        )

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        order = epoch_order(len(self.dataset), self.seed, self.epoch, self.shuffle)
        g = self.global_batch_size
        steps = range(self.start_step, len(self))

        def positions(step: int) -> list[int]:
            start = step * g
            glob = list(range(start, min(start + g, len(order))))
            per = math.ceil(len(glob) / self.process_count)
            return glob[self.process_index * per : (self.process_index + 1) * per]

        if self.num_workers == 0:
            for step in steps:
                yield collate([self._load(order, p) for p in positions(step)])
            return

        pool = cf.ThreadPoolExecutor(max_workers=self.num_workers, thread_name_prefix="dnet-data")
        pending: collections.deque[tuple[_BatchBuilder, list[cf.Future]]] = collections.deque()

        def submit(step: int) -> None:
            pos = positions(step)
            builder = _BatchBuilder(len(pos))
            pending.append(
                (
                    builder,
                    [pool.submit(self._load_into, order, p, builder, i) for i, p in enumerate(pos)],
                )
            )

        step_iter = iter(steps)
        try:
            for step in step_iter:
                submit(step)
                if len(pending) > self.prefetch:
                    break
            while pending:
                builder, futures = pending.popleft()
                for f in futures:
                    f.result()  # re-raises a worker's error
                nxt = next(step_iter, None)
                if nxt is not None:
                    submit(nxt)
                yield builder.batch
        finally:
            for _, futures in pending:
                for f in futures:
                    f.cancel()
            pool.shutdown(wait=True, cancel_futures=True)

    def describe(self) -> dict[str, Any]:
        """Plain-data summary (for logs)."""
        return dict(
            samples=len(self.dataset),
            batch_size=self.batch_size,
            process_index=self.process_index,
            process_count=self.process_count,
            steps_per_epoch=len(self),
            num_workers=self.num_workers,
            prefetch=self.prefetch,
            seed=self.seed,
            epoch=self.epoch,
        )
