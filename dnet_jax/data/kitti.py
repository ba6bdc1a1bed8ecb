"""KITTI raw and odometry datasets (calibration: :mod:`~dnet_jax.data.calibration`, velodyne
depth maps: :mod:`~dnet_jax.data.velodyne`, image files: :mod:`~dnet_jax.data.images`).

A split line ``folder frame side`` (l = image_02, r = image_03) gives one sample of the frames
``frame + i``, i in ``frame_ids`` (``'s'``: the other camera). Sample dict (numpy, F frames):
``color_aug`` (F, H, W, 3), ``color_{s}`` (F, H/2^s, W/2^s, 3), ``K_{s}`` (4, 4),
``stereo_T`` (4, 4), ``depth_gt`` (Hg, Wg) with ``load_depth`` (0 = no data), ``index`` int64,
and with ``dynamic_mask_dir`` ``static_{s}`` (H/2^s, W/2^s, 1), the target frame's static weight
(:mod:`~dnet_jax.data.dynamic_masks`).
Missing files are checked once by :meth:`KITTIDataset.check_files` (raise, or drop with
``skip_bad``). Directory layout, ``depth_gt`` sources, missing and corrupt files: docs/data.md.
"""

from __future__ import annotations

import os
import threading
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from dnet_jax.camera import normalised_intrinsics
from dnet_jax.data.calibration import (
    calib_matrix,
    odom_velo_to_image,
    read_calib_file,
    velo_to_image,
)
from dnet_jax.data import dynamic_masks
from dnet_jax.data.images import CorruptImageError, DirIndex, MissingFrameError, read_image
from dnet_jax.data.pipeline import (
    MONODEPTH2_K,
    RESIZE_FILTERS,
    Jitter,
    apply_jitter,
    resize_pyramid,
    sample_jitter,
    scaled_intrinsics,
    stereo_transform,
)
from dnet_jax.data.velodyne import load_velodyne_points, project_velodyne

SIDE_TO_CAM = {"l": 2, "r": 3, "2": 2, "3": 3}
OTHER_SIDE = {"l": "r", "r": "l", "2": "3", "3": "2"}
FULL_RES_SHAPE = (375, 1242)  # Monodepth2's (H, W) for KITTI ground truth


# --------------------------------------------------------------------------------------------
# Split lines and file checks


def parse_split_line(line: str) -> tuple[str, int, str | None]:
    """``"folder frame side"`` -> (folder, int frame, side); ``"folder frame"`` gives side None.

    Raises:
      ValueError: naming the line when it has no integer frame or an unknown side.
    """
    parts = line.split()
    if len(parts) not in (2, 3):
        raise ValueError(f"split line {line!r}: expected 'folder frame [side]'")
    try:
        frame = int(parts[1])
    except ValueError:
        raise ValueError(f"split line {line!r}: frame {parts[1]!r} is not an integer") from None
    side = parts[2] if len(parts) == 3 else None
    if side is not None and side not in SIDE_TO_CAM:
        raise ValueError(f"split line {line!r}: side must be one of l, r, 2, 3, got {side!r}")
    return parts[0], frame, side


@dataclass
class FileReport:
    """What :meth:`KITTIDataset.check_files` found.

    ``missing``: (line, path) for lines whose target frame, stereo partner or depth is absent;
    ``missing_neighbours``: (line, path) for lines that only lack a temporal neighbour;
    ``kept``: indices of the usable lines.
    """

    root: str
    n_lines: int
    kept: list[int] = field(default_factory=list)
    missing: list[tuple[str, str]] = field(default_factory=list)
    missing_neighbours: list[tuple[str, str]] = field(default_factory=list)

    @property
    def count(self) -> int:
        """Number of split lines with a missing target frame / partner / depth."""
        return len(self.missing)

    def first(self, n: int = 5) -> list[str]:
        return [p for _, p in self.missing[:n]]

    def __str__(self) -> str:
        parts = []
        if self.missing:
            parts.append(
                f"{len(self.missing)} of {self.n_lines} split lines reference missing files under "
                f"{self.root}; first: " + ", ".join(self.first(3))
            )
        if self.missing_neighbours:
            parts.append(
                f"{len(self.missing_neighbours)} lines lack a neighbour frame (sequence end) and "
                f"are dropped; first: " + ", ".join(p for _, p in self.missing_neighbours[:3])
            )
        return "; ".join(parts) if parts else f"all {self.n_lines} split lines have their files"


# --------------------------------------------------------------------------------------------
# Datasets


class KITTIDataset:
    """Shared machinery of the raw and odometry datasets (see the module docstring)."""

    def __init__(
        self,
        data_path: str | os.PathLike,
        filenames: Sequence[str],
        height: int,
        width: int,
        frame_ids: Sequence[int | str] = (0, -1, 1),
        num_scales: int = 4,
        is_train: bool = False,
        img_ext: str = ".jpg",
        use_calib_intrinsics: bool = False,
        load_depth: bool = True,
        skip_bad: bool = False,
        *,
        depth_source: str = "auto",
        gt_shape: tuple[int, int] | None = FULL_RES_SHAPE,
        vel_depth: bool = False,
        resize_filter: str = "area",
        dynamic_mask_dir: str | os.PathLike | None = None,
    ):
        self.data_path = Path(data_path)
        self.dynamic_mask_dir = None if dynamic_mask_dir is None else Path(dynamic_mask_dir)
        if self.dynamic_mask_dir is not None and not self.dynamic_mask_dir.is_dir():
            raise FileNotFoundError(
                f"--dynamic_mask_dir {self.dynamic_mask_dir} is not a directory"
            )
        if not self.data_path.is_dir():
            raise FileNotFoundError(f"data_path {self.data_path} is not a directory")
        if height < 1 or width < 1 or num_scales < 1:
            raise ValueError(
                f"height, width, num_scales must be positive, got {height}, {width}, {num_scales}"
            )
        self.height, self.width, self.num_scales = int(height), int(width), int(num_scales)
        self.frame_ids = tuple(f if f == "s" else int(f) for f in frame_ids)
        if not self.frame_ids:
            raise ValueError("frame_ids is empty")
        bad_ids = [f for f in frame_ids if not (f == "s" or isinstance(f, (int, np.integer)))]
        if bad_ids:
            raise ValueError(f"frame_ids entries must be integers or 's', got {bad_ids}")
        self.is_train = bool(is_train)
        if not img_ext.startswith("."):
            img_ext = "." + img_ext
        self.img_ext = img_ext.lower()
        self.use_calib_intrinsics = bool(use_calib_intrinsics)
        self.load_depth = bool(load_depth)
        self.skip_bad = bool(skip_bad)
        if depth_source not in ("auto", "velodyne", "truth"):
            raise ValueError(f"depth_source must be auto, velodyne or truth, got {depth_source!r}")
        self.depth_source = depth_source
        self.gt_shape = None if gt_shape is None else (int(gt_shape[0]), int(gt_shape[1]))
        self.vel_depth = bool(vel_depth)
        if resize_filter not in RESIZE_FILTERS:
            raise ValueError(
                f"resize_filter must be one of {', '.join(RESIZE_FILTERS)}, got {resize_filter!r}"
            )
        self.resize_filter = resize_filter
        self._files = DirIndex()
        self._cache: dict = {}
        self._cache_lock = threading.Lock()

        parsed = [parse_split_line(str(ln)) for ln in filenames if str(ln).strip()]
        if "s" in self.frame_ids:
            nosides = [f"{f} {i}" for f, i, s in parsed if s is None]
            if nosides:
                raise ValueError(
                    f"frame_ids has 's' but split lines have no side, e.g. {nosides[0]!r}"
                )
        self.report = self.check_files(parsed)
        if self.report.missing and not self.skip_bad:
            raise FileNotFoundError(str(self.report) + " (pass skip_bad=True to drop those lines)")
        if self.report.missing or self.report.missing_neighbours:
            warnings.warn(f"{type(self).__name__}: {self.report}", stacklevel=2)
        self._lines = [parsed[i] for i in self.report.kept]
        self.filenames = [f"{f} {i} {s}" if s else f"{f} {i}" for f, i, s in self._lines]

    # ---- paths (subclasses) ----------------------------------------------------------------
    def image_path(self, folder: str, frame: int, side: str) -> str:
        raise NotImplementedError

    def depth_path(self, folder: str, frame: int, side: str) -> str:
        raise NotImplementedError

    def _native_K(self, folder: str, side: str, native_hw: tuple[int, int]) -> np.ndarray:
        raise NotImplementedError

    def _read_depth(self, folder: str, frame: int, side: str, path: str) -> np.ndarray:
        raise NotImplementedError

    def mask_path(self, folder: str, frame: int, side: str) -> Path:
        """The dynamic mask of a frame (:func:`dynamic_masks.mask_path`, ``folder`` as the split
        line gives it)."""
        return dynamic_masks.mask_path(self.dynamic_mask_dir, folder, frame, SIDE_TO_CAM[side])

    # ---- file checks ---------------------------------------------------------------------
    def _side(self, side: str | None) -> str:
        if side is None:
            raise ValueError("split lines for this dataset need a side (l or r)")
        return side

    def check_files(self, lines: Sequence[tuple[str, int, str | None]]) -> FileReport:
        """Check every file each line needs; see :class:`FileReport`."""
        report = FileReport(str(self.data_path), len(lines))
        for i, (folder, frame, side) in enumerate(lines):
            side = self._side(side)
            line = f"{folder} {frame} {side}"
            required = [self.image_path(folder, frame, side)]
            if "s" in self.frame_ids:
                required.append(self.image_path(folder, frame, OTHER_SIDE[side]))
            if self.load_depth:
                required.append(self.depth_path(folder, frame, side))
            if self.dynamic_mask_dir is not None:
                required.append(str(self.mask_path(folder, frame, side)))
            absent = next((p for p in required if self._files.resolve(p) is None), None)
            if absent is not None:
                report.missing.append((line, absent))
                continue
            neighbours = [
                self.image_path(folder, frame + f, side)
                for f in self.frame_ids
                if f != "s" and f != 0
            ]
            absent = next((p for p in neighbours if self._files.resolve(p) is None), None)
            if absent is not None:
                report.missing_neighbours.append((line, absent))
                continue
            report.kept.append(i)
        return report

    # ---- loading -------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._lines)

    def load_raw(self, folder: str, frame: int, side: str) -> np.ndarray:
        """The raw (h, w, 3) uint8 RGB frame."""
        p = self.image_path(folder, frame, side)
        real = self._files.resolve(p)
        if real is None:
            raise MissingFrameError(f"image {p} does not exist", p)
        return read_image(real)

    def _cached(self, key, fn):
        if key not in self._cache:
            value = fn()
            with self._cache_lock:
                self._cache[key] = value
        return self._cache[key]

    def normalised_K(self, folder: str, side: str, native_hw: tuple[int, int]) -> np.ndarray:
        """(4, 4) normalised intrinsics: Monodepth2's default, or the drive's P_rect divided by
        its native size with ``use_calib_intrinsics``."""
        if not self.use_calib_intrinsics:
            return MONODEPTH2_K
        return self._cached(("K", folder, side), lambda: self._native_K(folder, side, native_hw))

    def __getitem__(self, index: int, rng: np.random.Generator | None = None) -> dict:
        """Sample ``index``. In training mode, ``rng`` draws (in this order, as Monodepth2)
        whether to colour-augment (p = 0.5), whether to flip (p = 0.5) and the jitter
        parameters; ``rng=None`` or ``is_train=False`` gives the unaugmented sample."""
        do_aug = do_flip = False
        if self.is_train and rng is not None:
            do_aug = bool(rng.random() > 0.5)
            do_flip = bool(rng.random() > 0.5)
        jitter = sample_jitter(rng) if do_aug else None
        return self.get(index, flip=do_flip, jitter=jitter)

    def get(self, index: int, flip: bool = False, jitter: Jitter | None = None) -> dict:
        """Sample ``index`` with an explicit flip and jitter (None = no colour change)."""
        if not 0 <= index < len(self._lines):
            raise IndexError(f"index {index} out of range for {len(self._lines)} samples")
        folder, frame, side = self._lines[index]
        side = self._side(side)
        n = len(self.frame_ids)
        out: dict[str, np.ndarray] = {}
        for s in range(self.num_scales):
            h, w = self.height // 2**s, self.width // 2**s
            out[f"color_{s}"] = np.empty((n, h, w, 3), np.float32)
        native_hw = None
        for i, fid in enumerate(self.frame_ids):
            if fid == "s":
                raw = self.load_raw(folder, frame, OTHER_SIDE[side])
            else:
                raw = self.load_raw(folder, frame + fid, side)
                if fid == 0:
                    native_hw = raw.shape[:2]
            dst = [out[f"color_{s}"][i] for s in range(self.num_scales)]
            resize_pyramid(
                raw,
                self.height,
                self.width,
                self.num_scales,
                out=dst,
                flip=flip,
                resize_filter=self.resize_filter,
            )
        if native_hw is None:
            native_hw = raw.shape[:2]
        if jitter is None:
            out["color_aug"] = out["color_0"].copy()
        else:
            out["color_aug"] = np.stack([apply_jitter(f, jitter) for f in out["color_0"]])
        Ks = scaled_intrinsics(
            self.normalised_K(folder, side, native_hw),
            self.height,
            self.width,
            self.num_scales,
            flip,
        )
        for s, K in enumerate(Ks):
            out[f"K_{s}"] = K
        out["stereo_T"] = stereo_transform(side, flip, "s" in self.frame_ids)
        if self.dynamic_mask_dir is not None:
            p = str(self.mask_path(folder, frame, side))
            dynamic = dynamic_masks.read_mask(self._files.resolve(p) or p)
            if dynamic.shape != tuple(native_hw):
                raise CorruptImageError(
                    f"dynamic mask {p} is {dynamic.shape[0]}x{dynamic.shape[1]}, its image "
                    f"{native_hw[0]}x{native_hw[1]} (check --dynamic_mask_dir)",
                    p,
                )
            pyramid = dynamic_masks.static_pyramid(
                dynamic, self.height, self.width, self.num_scales, flip
            )
            for s, m in enumerate(pyramid):
                out[f"static_{s}"] = m
        if self.load_depth:
            p = self.depth_path(folder, frame, side)
            real = self._files.resolve(p)
            if real is None:
                raise MissingFrameError(f"depth file {p} does not exist", p)
            depth = self._read_depth(folder, frame, side, real)
            out["depth_gt"] = np.ascontiguousarray(
                depth[:, ::-1] if flip else depth, dtype=np.float32
            )
        out["index"] = np.int64(index)
        return out


class KITTIRAWDataset(KITTIDataset):
    """KITTI raw (``<date>/<drive>/image_0X/data/%010d``) -- also the synthetic dataset."""

    def image_path(self, folder: str, frame: int, side: str) -> str:
        return os.path.join(
            str(self.data_path),
            folder,
            f"image_0{SIDE_TO_CAM[side]}",
            "data",
            f"{frame:010d}{self.img_ext}",
        )

    def _uses_truth(self, folder: str) -> bool:
        if self.depth_source == "auto":
            return self._cached(
                ("truth", folder), lambda: (self.data_path / folder / "truth").is_dir()
            )
        return self.depth_source == "truth"

    def depth_path(self, folder: str, frame: int, side: str) -> str:
        if self._uses_truth(folder):
            return os.path.join(
                str(self.data_path),
                folder,
                "truth",
                f"image_0{SIDE_TO_CAM[side]}",
                f"{frame:010d}.npz",
            )
        return os.path.join(
            str(self.data_path), folder, "velodyne_points", "data", f"{frame:010d}.bin"
        )

    def calib_dir(self, folder: str) -> Path:
        return self.data_path / folder.split("/")[0]

    def _read_depth(self, folder: str, frame: int, side: str, path: str) -> np.ndarray:
        if path.endswith(".npz"):
            try:
                with np.load(path) as z:
                    return z["depth"].astype(np.float32)
            except Exception as e:  # zip/pickle errors of a damaged file
                raise CorruptImageError(f"truth file {path} could not be read: {e}", path) from None
        cam = SIDE_TO_CAM[side]
        P, shape = self._cached(
            ("P", folder.split("/")[0], cam), lambda: velo_to_image(self.calib_dir(folder), cam)
        )
        depth = project_velodyne(load_velodyne_points(path), P, shape, self.vel_depth)
        if self.gt_shape is not None and depth.shape != self.gt_shape:
            depth = cv2.resize(depth, self.gt_shape[::-1], interpolation=cv2.INTER_NEAREST_EXACT)
        return depth

    def _native_K(self, folder: str, side: str, native_hw: tuple[int, int]) -> np.ndarray:
        cam = SIDE_TO_CAM[side]
        path = self.calib_dir(folder) / "calib_cam_to_cam.txt"
        calib = read_calib_file(path)
        P = calib_matrix(calib, f"P_rect_0{cam}", (3, 4), path)
        key = f"S_rect_0{cam}"
        w, h = calib_matrix(calib, key, (2,), path) if key in calib else native_hw[::-1]
        return normalised_intrinsics(P[:3, :3], h, w)


class KITTIOdomDataset(KITTIDataset):
    """KITTI odometry (``sequences/%02d/image_{2,3}/%06d``); split lines ``seq frame side``.

    Depth (``load_depth``) projects ``sequences/XX/velodyne/%06d.bin`` with ``calib.txt``'s
    ``P2``/``P3`` and ``Tr`` at the image's own size; the odometry archives ship no velodyne by
    default, so this dataset defaults to ``load_depth=False``.
    """

    def __init__(
        self,
        data_path,
        filenames,
        height,
        width,
        frame_ids=(0, -1, 1),
        num_scales=4,
        is_train=False,
        img_ext=".png",
        use_calib_intrinsics=False,
        load_depth=False,
        skip_bad=False,
        **kw,
    ):
        super().__init__(
            data_path,
            filenames,
            height,
            width,
            frame_ids,
            num_scales,
            is_train,
            img_ext,
            use_calib_intrinsics,
            load_depth,
            skip_bad,
            **kw,
        )

    def _seq_dir(self, folder: str) -> str:
        try:
            return os.path.join(str(self.data_path), "sequences", f"{int(folder):02d}")
        except ValueError:
            raise ValueError(
                f"odometry split folder must be a sequence number, got {folder!r}"
            ) from None

    def image_path(self, folder: str, frame: int, side: str) -> str:
        return os.path.join(
            self._seq_dir(folder), f"image_{SIDE_TO_CAM[side]}", f"{frame:06d}{self.img_ext}"
        )

    def depth_path(self, folder: str, frame: int, side: str) -> str:
        return os.path.join(self._seq_dir(folder), "velodyne", f"{frame:06d}.bin")

    def _read_depth(self, folder: str, frame: int, side: str, path: str) -> np.ndarray:
        cam = SIDE_TO_CAM[side]
        calib = os.path.join(self._seq_dir(folder), "calib.txt")
        P = self._cached(("P", folder, cam), lambda: odom_velo_to_image(calib, cam))
        h, w = self._cached(
            ("hw", folder, side), lambda: self.load_raw(folder, frame, side).shape[:2]
        )
        depth = project_velodyne(load_velodyne_points(path), P, (h, w), self.vel_depth)
        if self.gt_shape is not None and depth.shape != self.gt_shape:
            depth = cv2.resize(depth, self.gt_shape[::-1], interpolation=cv2.INTER_NEAREST_EXACT)
        return depth

    def _native_K(self, folder: str, side: str, native_hw: tuple[int, int]) -> np.ndarray:
        path = os.path.join(self._seq_dir(folder), "calib.txt")
        P = calib_matrix(read_calib_file(path), f"P{SIDE_TO_CAM[side]}", (3, 4), path)
        return normalised_intrinsics(P[:3, :3], native_hw[0], native_hw[1])
