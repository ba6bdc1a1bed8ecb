"""KITTI raw and odometry datasets, calibration files and velodyne -> depth map.

Layout (as the official archives unzip; the synthetic dataset writes the same)::

    <root>/<date>/calib_cam_to_cam.txt, calib_velo_to_cam.txt
    <root>/<date>/<date>_drive_XXXX_sync/image_0{2,3}/data/%010d.{jpg,png}
    <root>/<date>/<date>_drive_XXXX_sync/velodyne_points/data/%010d.bin
    <root>/sequences/%02d/image_{2,3}/%06d.png, calib.txt          (odometry)

A split line ``folder frame side`` (``side`` l = image_02, r = image_03) gives one sample made of
the frames ``frame + i`` for every integer i of ``frame_ids`` and, for ``'s'``, the same frame
from the other camera. Image extensions match case-insensitively and .jpg/.jpeg interchangeably.

Sample dict (numpy; F = len(frame_ids), frames in frame_ids order; float32 unless noted):
  ``color_aug`` (F, H, W, 3) jittered network input in [0, 1];
  ``color_{s}`` (F, H/2^s, W/2^s, 3) unaugmented, resized by ``resize_filter`` (``area``: cv2
  INTER_AREA from the raw frame; ``lanczos``: PIL's Lanczos chained over the scales, as the
  reference);
  ``K_{s}`` (4, 4) intrinsics in pixels of scale s, flip-adjusted (see ``pipeline``);
  ``stereo_T`` (4, 4) (identity without 's');
  ``depth_gt`` (Hg, Wg), 0 = no data, only with ``load_depth``; ``index`` int64.

``depth_gt`` convention: a drive with a ``truth/`` folder (the synthetic dataset) gives its exact
dense depth at the native size (sky = 0). Otherwise the velodyne scan is projected with
:func:`generate_depth_map` at the native size and resized nearest-neighbour to ``gt_shape``
(default Monodepth2's 375x1242, so batches stack across dates). Flipped with the images.

Missing files (checked once at construction by :meth:`KITTIDataset.check_files`): a split line
whose target frame, stereo partner or depth file is absent raises one ``FileNotFoundError``
giving the count and the first paths, or with ``skip_bad`` is dropped and counted in
``dataset.report``. A line that only lacks a neighbour frame (−1/+1 at a sequence end) is
always dropped, with a warning, and counted in ``report.missing_neighbours``.
Corrupt or truncated images raise :class:`CorruptImageError` naming the file when loaded; with
``skip_bad`` the :class:`~dnet_jax.data.pipeline.Loader` replaces such samples and counts them.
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

from dnet_jax.data.pipeline import (
    MONODEPTH2_K,
    RESIZE_FILTERS,
    BadSampleError,
    Jitter,
    apply_jitter,
    resize_pyramid,
    sample_jitter,
    scaled_intrinsics,
    stereo_transform,
)

SIDE_TO_CAM = {"l": 2, "r": 3, "2": 2, "3": 3}
OTHER_SIDE = {"l": "r", "r": "l", "2": "3", "3": "2"}
FULL_RES_SHAPE = (375, 1242)  # Monodepth2's (H, W) for KITTI ground truth
_JPEG_EXTS = (".jpg", ".jpeg")
_IMREAD_RGB = getattr(cv2, "IMREAD_COLOR_RGB", None)  # decode straight to RGB (OpenCV >= 4.10)


class CorruptImageError(BadSampleError):
    """An image file that exists but does not decode completely."""


class MissingFrameError(BadSampleError):
    """A frame that vanished after the dataset checked its files."""


# --------------------------------------------------------------------------------------------
# Calibration


def read_calib_file(path: str | os.PathLike) -> dict[str, np.ndarray | str]:
    """Parse a KITTI calibration file (``key: v1 v2 ...`` per line).

    Numeric values become float64 arrays; non-numeric values (``calib_time: 09-Jan-2012
    13:57:47``) are kept as stripped strings; blank lines are skipped.

    Raises:
      FileNotFoundError: naming the file when it is absent.
      ValueError: naming the file and line for a line without ``:``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"calibration file {path} does not exist")
    out: dict[str, np.ndarray | str] = {}
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            line = line.strip()
            if not line:
                continue
            if ":" not in line:
                raise ValueError(f"{path}:{lineno}: expected 'key: values', got {line!r}")
            key, value = line.split(":", 1)
            try:
                out[key.strip()] = np.array([float(x) for x in value.split()], dtype=np.float64)
            except ValueError:
                out[key.strip()] = value.strip()
    return out


def write_calib_file(
    path: str | os.PathLike, entries: dict[str, np.ndarray | str | Sequence[float]]
) -> None:
    """Write ``entries`` in KITTI's format (numbers as ``%e``, strings verbatim)."""
    lines = []
    for key, value in entries.items():
        if isinstance(value, str):
            lines.append(f"{key}: {value}")
        else:
            lines.append(f"{key}: " + " ".join(f"{float(v):.6e}" for v in np.ravel(value)))
    Path(path).write_text("\n".join(lines) + "\n")


def calib_matrix(
    calib: dict, key: str, shape: tuple[int, ...], source: str | os.PathLike
) -> np.ndarray:
    """``calib[key]`` reshaped to ``shape``, with one clear error when absent or mis-sized."""
    if key not in calib:
        raise ValueError(f"{source}: no {key!r} entry (have {sorted(calib)})")
    v = calib[key]
    if isinstance(v, str) or v.size != int(np.prod(shape)):
        raise ValueError(f"{source}: {key!r} must hold {int(np.prod(shape))} numbers, got {v!r}")
    return v.reshape(shape)


def velo_to_image(calib_dir: str | os.PathLike, cam: int = 2) -> tuple[np.ndarray, tuple[int, int]]:
    """KITTI raw projection from velodyne to camera ``cam``'s rectified image.

    ``P_velo→im = P_rect_0c · R_rect_00 · [R | T]`` (3x4, R_rect_00 and [R|T] padded to 4x4),
    and the image shape ``(H, W)`` from ``S_rect_02`` (as the reference does for both cameras).
    """
    calib_dir = Path(calib_dir)
    c2c_path = calib_dir / "calib_cam_to_cam.txt"
    v2c_path = calib_dir / "calib_velo_to_cam.txt"
    cam2cam = read_calib_file(c2c_path)
    velo2cam = read_calib_file(v2c_path)
    V = np.eye(4)
    V[:3, :3] = calib_matrix(velo2cam, "R", (3, 3), v2c_path)
    V[:3, 3] = calib_matrix(velo2cam, "T", (3,), v2c_path)
    R_rect = np.eye(4)
    R_rect[:3, :3] = calib_matrix(cam2cam, "R_rect_00", (3, 3), c2c_path)
    P_rect = calib_matrix(cam2cam, f"P_rect_0{cam}", (3, 4), c2c_path)
    w, h = calib_matrix(cam2cam, "S_rect_02", (2,), c2c_path)
    return P_rect @ R_rect @ V, (int(h), int(w))


def load_velodyne_points(path: str | os.PathLike) -> np.ndarray:
    """A KITTI ``.bin`` scan as (N, 4) float32 (x, y, z, reflectance) in the velodyne frame."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"velodyne file {path} does not exist")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 4:
        raise ValueError(f"velodyne file {path} holds {raw.size} floats, not a multiple of 4")
    return raw.reshape(-1, 4)


def project_velodyne(
    points: np.ndarray, P_velo2im: np.ndarray, im_shape: tuple[int, int], vel_depth: bool = False
) -> np.ndarray:
    """Sparse depth map of a scan: ``generate_depth_map`` semantics.

    Keep points with x ≥ 0; ``(u, v, z) = P·[x y z 1]``, divide by z; pixel
    ``(round(u) − 1, round(v) − 1)`` (the devkit's 1-based convention); keep pixels inside the
    image; depth = z (or the velodyne x with ``vel_depth``); where points share a pixel the
    smallest depth wins; negative depths become 0.

    Returns:
      (H, W) float32 depth, 0 where no point landed.
    """
    pts = np.asarray(points, dtype=np.float64)
    pts = pts[pts[:, 0] >= 0]
    hom = np.concatenate([pts[:, :3], np.ones((len(pts), 1))], axis=1)
    im = hom @ np.asarray(P_velo2im, dtype=np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = im[:, :2] / im[:, 2:3]
    depth = pts[:, 0] if vel_depth else im[:, 2]
    u = np.round(uv[:, 0]) - 1
    v = np.round(uv[:, 1]) - 1
    h, w = im_shape
    ok = (u >= 0) & (v >= 0) & (u < w) & (v < h)
    u, v, depth = u[ok].astype(np.int64), v[ok].astype(np.int64), depth[ok]
    out = np.full(h * w, np.inf)
    np.minimum.at(out, v * w + u, depth)
    out[~np.isfinite(out)] = 0.0
    out[out < 0] = 0.0
    return out.reshape(h, w).astype(np.float32)


def generate_depth_map(
    calib_dir: str | os.PathLike,
    velo_filename: str | os.PathLike,
    cam: int = 2,
    vel_depth: bool = False,
) -> np.ndarray:
    """Project one velodyne scan into camera ``cam`` of the drive's date folder ``calib_dir``.

    Returns:
      (H, W) float32 depth at the size given by ``S_rect_02``, 0 = no data.
    """
    P, shape = velo_to_image(calib_dir, cam)
    return project_velodyne(load_velodyne_points(velo_filename), P, shape, vel_depth)


def odom_velo_to_image(calib_path: str | os.PathLike, cam: int = 2) -> np.ndarray:
    """KITTI odometry projection ``P_c · [Tr; 0 0 0 1]`` from ``sequences/XX/calib.txt``."""
    calib = read_calib_file(calib_path)
    Tr = np.eye(4)
    Tr[:3, :] = calib_matrix(calib, "Tr", (3, 4), calib_path)
    return calib_matrix(calib, f"P{cam}", (3, 4), calib_path) @ Tr


# --------------------------------------------------------------------------------------------
# Images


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


class _DirIndex:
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
    ):
        self.data_path = Path(data_path)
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
        self._files = _DirIndex()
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
        return _normalise(P[:3, :3], h, w)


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
        return _normalise(P[:3, :3], native_hw[0], native_hw[1])


def _normalise(K3: np.ndarray, height: float, width: float) -> np.ndarray:
    """Pixel K (3x3) of an image of ``height`` x ``width`` -> normalised (4, 4)."""
    K = np.eye(4)
    K[0, :3] = K3[0] / width
    K[1, :3] = K3[1] / height
    return K.astype(np.float32)
