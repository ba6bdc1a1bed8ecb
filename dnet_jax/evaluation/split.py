"""One evaluation split: its lines, images, ground-truth depth, calibrated K and object masks.

:class:`EvalSplit` resolves the dataset root and the split file once; every other piece is read
from disk the first time it is asked for and kept (file layouts: ``docs/evaluation.md``).
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from dnet_jax.config import resolve_data_path
from dnet_jax.data import gt_depths, kitti, split_files, synthetic_kitti
from dnet_jax.data.calibration import calib_matrix, read_calib_file
from dnet_jax.data.images import read_image
from dnet_jax.evaluation.kitti_benchmark import BenchmarkImages
from dnet_jax.evaluation.config import SYNTHETIC_SPLITS, EvalError

ODOM_SPLITS = ("odom_9", "odom_10")


def read_split_lines(path: Path) -> list[str]:
    """The lines of a split file, each ``folder frame [side]`` (benchmark: ``image N``)."""
    if not path.is_file():
        raise EvalError(
            f"split file {path} does not exist (check --splits_dir / --eval_split; KITTI "
            f"splits: python -m dnet_jax.splits --download {path.parent.parent})"
        )
    lines = split_files.readlines(path)
    for i, line in enumerate(lines, 1):
        parts = line.split()
        if len(parts) < 2 or not parts[1].lstrip("-").isdigit():
            raise EvalError(f"{path}: line {i} {line!r}: expected 'folder frame [side]'")
    return lines


def load_gt_depths(path: Path) -> list[np.ndarray]:
    """Monodepth2's ``gt_depths.npz`` (key ``data``): N float32 (H_i, W_i) maps, 0 = no data."""
    if not path.is_file():
        raise EvalError(
            f"ground-truth file {path} does not exist (export it with "
            f"`python -m dnet_jax.export_gt`)"
        )
    try:
        with np.load(path, fix_imports=True, encoding="latin1", allow_pickle=True) as z:
            data = z["data"]
    except Exception as exc:  # noqa: BLE001 - any unreadable file is one bad-input message
        raise EvalError(
            f"ground-truth file {path} is unreadable ({type(exc).__name__}: {exc})"
        ) from None
    return [np.asarray(d, np.float32) for d in data]


def load_object_mask(mask_dir: Path, folder: str, frame: int) -> np.ndarray:
    """``<mask_dir>/<folder>/<frame:010d>.npy`` (the reference's layout) or ``.png`` (non-zero =
    object) as a boolean (H, W) mask."""
    base = mask_dir / folder / f"{int(frame):010d}"
    if base.with_suffix(".npy").is_file():
        return np.load(base.with_suffix(".npy")).astype(bool)
    if base.with_suffix(".png").is_file():
        return cv2.imread(str(base.with_suffix(".png")), cv2.IMREAD_UNCHANGED) > 0
    raise EvalError(f"object mask {base}.npy does not exist (check --object_mask_dir)")


def calib_intrinsics(
    root: Path, lines: Sequence[str], gt_shapes, odometry: bool = False
) -> np.ndarray:
    """Each line's calibrated K at its ground-truth size (H_i, W_i), (N, 3, 3).

    KITTI raw: ``P_rect_0c`` of ``<date>/calib_cam_to_cam.txt`` in pixels of ``S_rect_0c``;
    odometry: ``Pc`` of ``sequences/XX/calib.txt`` in pixels of the image (c = 2 for side l,
    3 for r). Rows 0 and 1 are scaled by W_i/w and H_i/h.
    """
    cache: dict = {}
    Ks = []
    for line, (gh, gw) in zip(lines, gt_shapes):
        folder, frame, side = kitti.parse_split_line(line)
        cam = kitti.SIDE_TO_CAM[side or "l"]
        key = (folder.split("/")[0] if not odometry else folder, cam)
        if key not in cache:
            if odometry:
                seq = root / "sequences" / f"{int(folder):02d}"
                path = seq / "calib.txt"
                P = calib_matrix(read_calib_file(path), f"P{cam}", (3, 4), path)
                h, w = read_image(seq / f"image_{cam}" / f"{frame:06d}.png").shape[:2]
            else:
                path = root / key[0] / "calib_cam_to_cam.txt"
                calib = read_calib_file(path)
                P = calib_matrix(calib, f"P_rect_0{cam}", (3, 4), path)
                s_key = f"S_rect_0{cam}" if f"S_rect_0{cam}" in calib else "S_rect_02"
                w, h = calib_matrix(calib, s_key, (2,), path)
            cache[key] = (np.asarray(P, np.float64)[:3, :3], float(h), float(w))
        K3, h, w = cache[key]
        K = K3.copy()
        K[0] *= gw / w
        K[1] *= gh / h
        Ks.append(K)
    return np.stack(Ks)


@dataclasses.dataclass
class EvalSplit:
    """The test lines of split ``name`` under dataset ``root`` and the data they index."""

    name: str
    root: Path
    splits_dir: Path
    lines: list[str]
    _gt: list[np.ndarray] | None = dataclasses.field(default=None, init=False, repr=False)

    @classmethod
    def open(
        cls,
        eval_split: str,
        data_path: str,
        splits_dir: str,
        log: Callable[[str], None],
        name: str = "",
    ) -> "EvalSplit":
        """The split ``name`` (default ``eval_split``) of ``--data_path`` / ``--splits_dir``; the
        default synthetic set is generated first when absent."""
        root = resolve_data_path(data_path)
        is_synthetic = eval_split in SYNTHETIC_SPLITS
        if is_synthetic and not data_path:
            synthetic_kitti.prepare(root, default=True, log=log)
        folder = split_files.resolve_splits_dir(splits_dir, is_synthetic, root)
        name = name or eval_split
        return cls(name, root, folder, read_split_lines(split_files.eval_split_file(folder, name)))

    @property
    def synthetic(self) -> bool:
        """A split of the synthetic set (exact truth, vehicle masks, its own generation)."""
        return self.name in SYNTHETIC_SPLITS

    @property
    def odometry(self) -> bool:
        return self.name in ODOM_SPLITS

    @property
    def frames(self) -> list[tuple[str, int]]:
        """(folder, frame) of every line."""
        return [(ln.split()[0], int(ln.split()[1])) for ln in self.lines]

    def images(
        self,
        height: int,
        width: int,
        *,
        frame_ids: Sequence[int] = (0,),
        png: bool = False,
        resize_filter: str = "area",
        use_calib_intrinsics: bool = False,
    ):
        """The lines' images at (height, width): a KITTI raw / odometry dataset (samples
        ``color_0`` (len(frame_ids), H, W, 3), ``K_0``) or the benchmark's test images. Lines
        whose neighbour frames are missing are dropped."""
        if self.name == "benchmark":
            return BenchmarkImages(self.root, self.lines, height, width, resize_filter)
        cls = kitti.KITTIOdomDataset if self.odometry else kitti.KITTIRAWDataset
        png = png or self.odometry
        if self.synthetic and not png:
            png = bool((synthetic_kitti.read_marker(self.root) or {}).get("png", False))
        try:
            with warnings.catch_warnings():  # the last frame of a run has no +1 neighbour
                warnings.simplefilter("ignore")
                return cls(
                    str(self.root),
                    self.lines,
                    height,
                    width,
                    frame_ids=tuple(frame_ids),
                    num_scales=1,
                    is_train=False,
                    img_ext=".png" if png else ".jpg",
                    load_depth=False,
                    use_calib_intrinsics=use_calib_intrinsics,
                    resize_filter=resize_filter,
                )
        except (FileNotFoundError, ValueError) as exc:
            raise EvalError(str(exc).splitlines()[0]) from None

    @property
    def gt_path(self) -> Path:
        return self.splits_dir / self.name / "gt_depths.npz"

    def gt_depths(self, log: Callable[[str], None]) -> list[np.ndarray]:
        """The lines' ground-truth depth maps, read once; the synthetic split's are exported from
        its exact truth when ``gt_depths.npz`` is absent (read directly where it cannot be)."""
        if self._gt is None:
            self._gt = self._read_gt(log)
        return self._gt

    def _read_gt(self, log: Callable[[str], None]) -> list[np.ndarray]:
        if not self.synthetic or self.gt_path.is_file():
            return load_gt_depths(self.gt_path)
        try:
            path = gt_depths.export(self.root, self.name, self.splits_dir)
        except OSError:  # e.g. a read-only dataset: read the truth files directly
            return [self._synthetic_depth(line) for line in self.lines]
        log(f"-> Exported the synthetic truth to {path}")
        return load_gt_depths(path)

    def _synthetic_depth(self, line: str) -> np.ndarray:
        parts = line.split()
        side = parts[2] if len(parts) > 2 else "l"
        try:
            t = synthetic_kitti.load_truth(self.root, parts[0], int(parts[1]), side)
        except FileNotFoundError as exc:
            raise EvalError(str(exc)) from None
        return np.asarray(t["depth"], np.float32)

    def calib_intrinsics(self, gt_shapes) -> np.ndarray:
        """:func:`calib_intrinsics` of the lines; one-line error naming ``--dgc_intrinsics``."""
        try:
            return calib_intrinsics(self.root, self.lines, gt_shapes, self.odometry)
        except (FileNotFoundError, ValueError, KeyError) as exc:
            raise EvalError(f"--dgc_intrinsics calib: {exc}") from None

    def object_masks(self, mask_dir: str) -> list[np.ndarray]:
        """One boolean mask per line from ``mask_dir`` (:func:`load_object_mask`); without one,
        the synthetic set's vehicle masks."""
        if not mask_dir and not self.synthetic:
            raise EvalError("--eval_object needs --object_mask_dir for KITTI splits")
        masks = []
        for folder, frame in self.frames:
            if mask_dir:
                masks.append(load_object_mask(Path(mask_dir).expanduser(), folder, frame))
                continue
            try:
                masks.append(synthetic_kitti.load_object_mask(self.root, folder, frame) > 0)
            except FileNotFoundError as exc:
                raise EvalError(f"{exc} (--eval_object on the synthetic split)") from None
        return masks
