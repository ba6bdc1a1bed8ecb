"""One typed, frozen training config; the CLI is built from its fields.

Flag names and defaults follow Monodepth2/DNet (``options.py``) so their users switch without
relearning. Flags new here are marked "new" in their help. ``Config.from_args(argv)`` parses and
validates; ``ConfigError`` carries one line that names the flag and the bad value.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path

from dnet_jax.cli import check_ranges, flag, parse_dataclass, parser_from_dataclass
from dnet_jax.data.split_files import resolve_splits_dir
from dnet_jax.camera import KITTI_CAMERA_HEIGHT
from dnet_jax.dgc.validity import DEFAULT_MIN_GROUND_RATIO
from dnet_jax.image_size import size_error
from dnet_jax.models.config import ModelConfig

DEFAULT_DATA_ROOT = Path(
    os.environ.get("DNET_JAX_DATA", Path.home() / ".cache" / "dnet_jax" / "synthetic")
)
IMAGENET_ENV = "DNET_JAX_IMAGENET_WEIGHTS"  # a local torchvision file, or a folder holding it
IMAGENET_CACHE_ENV = "DNET_JAX_IMAGENET_CACHE"  # where downloaded ImageNet files are kept
IMAGENET_URL_ENV = "DNET_JAX_IMAGENET_URL"  # where they are downloaded from
DEFAULT_IMAGENET_CACHE = Path.home() / ".cache" / "dnet_jax" / "imagenet"
MODEL_PARTS = ("encoder", "depth", "pose_encoder", "pose")
AUTOMASK_WARMUP_STEPS = 200  # the default auto-mask warm-up of monocular training


class ConfigError(ValueError):
    """A bad flag value; the message is one line naming the flag."""


def resolve_data_path(data_path: str) -> Path:
    """``--data_path``, else the synthetic set's default location (``$DNET_JAX_DATA``)."""
    return Path(data_path).expanduser() if data_path else DEFAULT_DATA_ROOT


# Named sets of flag values (``--preset NAME``); flags given on the command line win.
PRESETS = {
    "quickstart": dict(
        height=64, width=192, batch_size=4, steps=600, log_dir="runs", model_name="quickstart"
    ),
}


@dataclasses.dataclass(frozen=True)
class Config:
    # --- data and run -------------------------------------------------------------------------
    data_path: str | None = flag(
        None,
        "dataset root (default: the synthetic set under $DNET_JAX_DATA or "
        "~/.cache/dnet_jax/synthetic, generated when absent)",
    )
    preset: str | None = flag(
        None,
        "quickstart: a short monocular run on the synthetic set, then its scores and images "
        "(dnet_jax.quickstart); flags given with it override its values",
        choices=list(PRESETS),
    )
    log_dir: str = flag(
        str(Path.home() / "tmp"), "log directory; runs go to <log_dir>/<model_name>"
    )
    model_name: str = flag("mdp", "the name of the folder to save the model in")
    split: str | None = flag(
        None,
        "training split (default: 'synthetic' for --dataset synthetic, else eigen_zhou)",
        choices=["eigen_zhou", "eigen_full", "odom", "benchmark", "synthetic"],
    )
    splits_dir: str | None = flag(
        None,
        "new: folder of split files (default: <data_path>/splits for synthetic, "
        "else ./splits as fetched by `python -m dnet_jax.splits --download`)",
    )
    dataset: str = flag(
        "synthetic", "dataset to train on", choices=["synthetic", "kitti", "kitti_odom"]
    )
    png: bool = flag(False, "if set, trains from raw KITTI png files (instead of jpgs)")
    height: int = flag(192, "input image height (multiple of 32)", ge=32)
    width: int = flag(640, "input image width (multiple of 32)", ge=32)
    use_calib_intrinsics: bool = flag(
        False, "new: use each drive's P_rect instead of the average KITTI K"
    )
    resize_filter: str | None = flag(
        None,
        "new: how frames are resized: area (cv2 INTER_AREA) or lanczos "
        "(PIL's antialiased Lanczos, each scale from the one above, as "
        "the reference's loader) (default: lanczos for --dataset kitti / "
        "kitti_odom, area for synthetic)",
        choices=["area", "lanczos"],
    )
    dynamic_mask_dir: str | None = flag(
        None,
        "new: folder of dynamic-object masks, <dir>/<folder>/image_0{2,3}/%010d.png (nonzero: a "
        "moving object's pixel); their pixels are left out of the photometric loss "
        "(dnet_jax.data.dynamic_masks; the synthetic set's: python -m experiments.dynamic_masks)",
    )
    # --- model --------------------------------------------------------------------------------
    num_layers: int = flag(18, "number of resnet layers", choices=[18, 34, 50, 101, 152])
    weights_init: str | None = flag(
        None,
        "pretrained (ImageNet encoders) or scratch (default: pretrained "
        "for --dataset kitti / kitti_odom, scratch for synthetic, so the "
        "default synthetic run needs no download)",
        choices=["pretrained", "scratch"],
    )
    imagenet_weights: str | None = flag(
        None,
        f"new: local torchvision resnet{{N}}-*.pth, or a folder "
        f"holding it, for pretrained (or ${IMAGENET_ENV}); without "
        f"one, torchvision's file is downloaded once into "
        f"${IMAGENET_CACHE_ENV} (default ~/.cache/dnet_jax/imagenet) "
        f"from ${IMAGENET_URL_ENV} (default "
        f"download.pytorch.org/models) and its sha256 checked; "
        f"offline, training stops with an error",
    )
    baseline_multiscale: bool = flag(
        False, "use Monodepth2's baseline multi-scale decoder instead of DCP"
    )
    pose_model_type: str = flag(
        "separate_resnet", "normal or shared", choices=["posecnn", "separate_resnet", "shared"]
    )
    pose_model_input: str = flag(
        "pairs", "how many images the pose network gets", choices=["pairs", "all"]
    )
    # --- loss ---------------------------------------------------------------------------------
    disparity_smoothness: float = flag(1e-3, "disparity smoothness weight λ", ge=0)
    scales: tuple = flag((0, 1, 2, 3), "scales used in the loss", nargs="+", type=int)
    min_depth: float = flag(0.1, "minimum depth", gt=0)
    max_depth: float = flag(100.0, "maximum depth", gt=0)
    frame_ids: tuple = flag((0, -1, 1), "frames to load", nargs="+", type=int)
    use_stereo: bool = flag(False, "if set, uses stereo pair for training")
    avg_reprojection: bool = flag(False, "if set, uses average reprojection loss")
    disable_automasking: bool = flag(False, "if set, doesn't do auto-masking")
    no_ssim: bool = flag(False, "if set, disables ssim in the loss")
    full_res_multiscale: bool = flag(
        False,
        "new: Monodepth2's loss on disparities upsampled to full "
        "resolution (default: DNet's per-scale loss weighted v_s=1/2^s)",
    )
    dgc_loss_weight: float = flag(0.0, "new: weight of the DGC metric-scale loss (0 = off)", ge=0)
    cam_height: float = flag(
        KITTI_CAMERA_HEIGHT, "new: real camera height h_R in metres, for the DGC loss", gt=0
    )
    dgc_loss_s_max_deg: float = flag(
        5.0,
        "new: ground-normal angle S_max (degrees) of the DGC loss's soft "
        "ground weight (DGC scale recovery keeps the paper's 5)",
        gt=0,
        lt=90,
    )
    dgc_loss_scale_only: bool = flag(
        False,
        "new: the DGC loss's gradient rescales each frame's whole depth "
        "map (not only its ground pixels)",
    )
    dgc_loss_min_ground_ratio: float = flag(
        DEFAULT_MIN_GROUND_RATIO,
        "new: a frame enters the DGC loss only when its soft ground ratio reaches this "
        "(default the paper's 1.03 %; docs/training.md says when to lower it)",
        ge=0,
        lt=1,
    )
    dgc_loss_target: str = flag(
        "scale",
        "new: what the DGC loss trains: 'scale', a learned metric scale s of the model "
        "(metric depth = s · D), or 'depth', the depth network itself (docs/training.md compares them)",
        choices=["scale", "depth"],
    )
    dgc_loss_method: str = flag(
        "robust",
        "new: the DGC loss's camera-height estimator h_est: 'robust' (the fitted ground plane "
        "of dgc_scale(method='robust'), mean N_g · P over its inliers) or 'paper' (a soft "
        "trimmed mean over the pixels whose normal is within --dgc_loss_s_max_deg of vertical)",
        choices=["robust", "paper"],
    )
    metric_scale_lr: float = flag(
        1e-2,
        "new: learning rate of the learned metric scale's log (--dgc_loss_target scale), "
        "following --learning_rate's schedule; Adam moves log s by about this much per step",
        gt=0,
    )
    automask_warmup_steps: int | None = flag(
        None,
        "new: the first N steps train without auto-masking's identity candidates, then with "
        f"them (0: auto-mask from step 0; default: {AUTOMASK_WARMUP_STEPS} for monocular "
        "training, 0 with --use_stereo; docs/training.md says why)",
        type=int,
        ge=0,
    )
    pose_translation_gain: float = flag(
        1.0,
        "new: the pose network's translation is multiplied by this (Monodepth2: 1; "
        "docs/training.md says when a larger gain helps)",
        gt=0,
    )
    pose_warmup_steps: int = flag(
        0,
        "new: for the first N steps only the pose network learns (depth "
        "frozen), e.g. after loading an M+S model's weights",
        ge=0,
    )
    # --- optimisation -------------------------------------------------------------------------
    batch_size: int = flag(12, "batch size (global, over all devices and hosts)", ge=1)
    learning_rate: float = flag(1e-4, "learning rate", gt=0)
    num_epochs: int = flag(20, "number of epochs", ge=1)
    scheduler_step_size: int = flag(15, "step size of the scheduler (epochs)", ge=1)
    steps: int | None = flag(
        None, "new: total optimisation steps, overriding --num_epochs", type=int, ge=1
    )
    seed: int = flag(
        0,
        "new: seed of every random choice (init, data order, augmentation, auto-mask noise)",
        ge=0,
    )
    precision: str = flag(
        "f32",
        "new: compute precision (bf16: bf16 compute, f32 params and loss)",
        choices=["f32", "bf16"],
    )
    conv_backend: str = flag(
        "xla",
        "new: convolutions by XLA or by oneDNN (CPU, one device; pip install 'dnet_jax[onednn]')",
        choices=["xla", "onednn"],
    )
    # --- loading, logging, workers ------------------------------------------------------------
    load_weights_folder: str | None = flag(
        None, "orbax checkpoint or folder of reference .pth files to load"
    )
    models_to_load: tuple = flag(MODEL_PARTS, "models to load", nargs="+")
    log_frequency: int = flag(
        250, "number of steps between each tensorboard log and validation", ge=1
    )
    save_frequency: int = flag(1, "number of epochs between each save", ge=1)
    save_step_frequency: int = flag(0, "new: also save every N steps (0 = off)", ge=0)
    keep_checkpoints: int = flag(3, "new: checkpoints kept (the last k)", ge=1)
    num_workers: int = flag(12, "number of dataloader workers (threads)", ge=0)
    no_progress: bool = flag(False, "new: disable the progress bar")
    # --- distributed --------------------------------------------------------------------------
    coordinator_address: str | None = flag(
        None, "new: host:port of process 0 for jax.distributed (multi-host)"
    )
    num_processes: int = flag(1, "new: number of processes for jax.distributed", ge=1)
    process_id: int = flag(0, "new: this process's id for jax.distributed", ge=0)

    # ------------------------------------------------------------------------------------------
    @property
    def log_path(self) -> Path:
        return Path(self.log_dir).expanduser() / self.model_name

    @property
    def dcp(self) -> bool:
        return not self.baseline_multiscale

    @property
    def num_scales(self) -> int:
        return len(self.scales)

    @property
    def resolved_split(self) -> str:
        if self.split:
            return self.split
        return {"synthetic": "synthetic", "kitti": "eigen_zhou", "kitti_odom": "odom"}[self.dataset]

    @property
    def resolved_weights_init(self) -> str:
        """``--weights_init``, or its default: pretrained for KITTI, scratch for synthetic."""
        if self.weights_init:
            return self.weights_init
        return "scratch" if self.dataset == "synthetic" else "pretrained"

    @property
    def resolved_resize_filter(self) -> str:
        """``--resize_filter``, or its default: lanczos (the reference's) for KITTI, area for
        the synthetic set (on which the learning figures were measured)."""
        if self.resize_filter:
            return self.resize_filter
        return "area" if self.dataset == "synthetic" else "lanczos"

    @property
    def learns_metric_scale(self) -> bool:
        """True when the model carries a learned metric scale s (``--dgc_loss_target scale`` with
        ``--dgc_loss_weight > 0``)."""
        return self.dgc_loss_weight > 0 and self.dgc_loss_target == "scale"

    @property
    def resolved_automask_warmup_steps(self) -> int:
        """``--automask_warmup_steps``, or its default: 200 for monocular training, 0 for M+S."""
        if self.automask_warmup_steps is not None:
            return self.automask_warmup_steps
        return 0 if self.use_stereo else AUTOMASK_WARMUP_STEPS

    @property
    def resolved_data_path(self) -> Path:
        return resolve_data_path(self.data_path)

    @property
    def resolved_splits_dir(self) -> Path:
        return resolve_splits_dir(
            self.splits_dir, self.dataset == "synthetic", self.resolved_data_path
        )

    @property
    def model(self) -> ModelConfig:
        """The networks' settings among these flags (what ``Networks`` takes)."""
        return ModelConfig(
            num_layers=self.num_layers,
            dcp=self.dcp,
            frame_ids=tuple(self.frame_ids),
            use_stereo=self.use_stereo,
            pose_model_type=self.pose_model_type,
            pose_model_input=self.pose_model_input,
            precision=self.precision,
            pose_translation_gain=self.pose_translation_gain,
            learns_metric_scale=self.learns_metric_scale,
            height=self.height,
            width=self.width,
        )

    @property
    def num_pose_frames(self) -> int:
        return self.model.num_pose_frames

    @property
    def loader_frame_ids(self) -> tuple:
        """Frames the data pipeline loads: ``frame_ids`` plus ``'s'`` with --use_stereo."""
        return self.model.loader_frame_ids

    def validate(self) -> "Config":
        """Raise ``ConfigError`` with one line naming the flag, or return self: every declared
        range (:func:`~dnet_jax.cli.check_ranges`), then the relations between flags."""
        check_ranges(self, ConfigError)
        if self.preset == "quickstart" and self.dataset != "synthetic":
            raise ConfigError(
                f"--preset quickstart trains and scores on the synthetic set, not --dataset "
                f"{self.dataset} (leave out --preset)"
            )
        for name in ("height", "width"):
            if msg := size_error(f"--{name}", getattr(self, name)):
                raise ConfigError(msg)
        if not self.frame_ids or self.frame_ids[0] != 0:
            raise ConfigError(
                f"--frame_ids {' '.join(map(str, self.frame_ids))} must start with 0 "
                "(the target frame)"
            )
        if len(set(self.frame_ids)) != len(self.frame_ids):
            raise ConfigError(f"--frame_ids {' '.join(map(str, self.frame_ids))} has duplicates")
        if len(self.frame_ids) == 1 and not self.use_stereo:
            raise ConfigError(
                "--frame_ids 0 without --use_stereo leaves no source frame to warp from"
            )
        if (
            not self.scales
            or any(s not in (0, 1, 2, 3) for s in self.scales)
            or 0 not in self.scales
        ):
            raise ConfigError(
                f"--scales {' '.join(map(str, self.scales))} must be a subset of 0 1 2 3 "
                "that includes 0"
            )
        if not 0 < self.min_depth < self.max_depth:
            raise ConfigError(
                f"--min_depth {self.min_depth} / --max_depth {self.max_depth}: need "
                "0 < min_depth < max_depth"
            )
        if self.pose_model_type == "shared" and self.pose_model_input == "all":
            raise ConfigError("--pose_model_type shared works with --pose_model_input pairs only")
        if not self.process_id < self.num_processes:
            raise ConfigError(
                f"--process_id {self.process_id} must be in [0, --num_processes "
                f"{self.num_processes})"
            )
        if (
            self.num_processes > 1
            and not self.coordinator_address
            and "SLURM_JOB_ID" not in os.environ
        ):
            raise ConfigError(
                "--num_processes > 1 needs --coordinator_address host:port (or SLURM)"
            )
        bad = [m for m in self.models_to_load if m not in MODEL_PARTS]
        if bad:
            raise ConfigError(f"--models_to_load {bad[0]!r} is not one of {' '.join(MODEL_PARTS)}")
        return self

    # ------------------------------------------------------------------------------------------
    @classmethod
    def parser(cls) -> argparse.ArgumentParser:
        return parser_from_dataclass(
            cls, "python -m dnet_jax.train", "Train DNet (self-supervised monocular depth)."
        )

    @classmethod
    def from_args(cls, argv=None) -> "Config":
        parser = cls.parser()
        preset = parser.parse_known_args(argv)[0].preset
        return parse_dataclass(cls, parser, argv, **PRESETS.get(preset, {})).validate()

    def replace(self, **kw) -> "Config":
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
