"""Run one model over an evaluation split and return its per-frame records (used by every table script).

    split = Split.from_args(args)                  # --data_path, --eval_split, --splits_dir, …
    model = resolve_model(args.load_weights_folder, DEFAULT_WEIGHTS, dcp=True, label="DNet")
    results = run_model(split, model, ("gt", "dgc"), out_dir)   # {scaling: evaluate() result}

A model is a weights folder, an external ``.npy`` of disparities (``--ext_disp_to_eval``), or —
when the default weights (``experiments/results/learn_synthetic/weights``, written by
``learn_synthetic.py``) are absent — random weights, with a printed warning. The network runs
once (``python -m dnet_jax.evaluate --no_eval``); its disparities are saved to
``<out_dir>/disps_<label>.npy`` and scored under each scaling by ``dnet_jax.evaluate`` with
``--ext_disp_to_eval``, which writes ``metrics.json`` and ``per_frame.csv`` to
``<out_dir>/eval_<label>_<scaling>[_object]``. The default split is the synthetic test drive
(``$DNET_JAX_DATA``, generated on first use); ``--data_path KITTI --eval_split eigen
--splits_dir splits`` runs the paper's protocol.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import io
import json
import math
import sys
import tempfile
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from dnet_jax.evaluation.results import json_safe

EXPERIMENTS = Path(__file__).resolve().parent
DEFAULT_WEIGHTS = EXPERIMENTS / "results" / "learn_synthetic" / "weights"
DEFAULT_BASELINE_WEIGHTS = EXPERIMENTS / "results" / "learn_synthetic" / "weights_baseline"
SPLITS = ("synthetic", "eigen", "eigen_benchmark")


class ExperimentError(ValueError):
    """Bad input to an experiment script: one line naming the flag, file or value."""


def results_dir(script: str) -> Path:
    """``experiments/results/<script>``: the default ``--out_dir`` of a script."""
    return EXPERIMENTS / "results" / script


# ----------------------------------------------------------------------------------------------
# The split and the model


@dataclasses.dataclass(frozen=True)
class Split:
    """Which frames to score and how (the ``dnet_jax.evaluate`` flags the experiments share)."""

    eval_split: str = "synthetic"
    data_path: str = ""
    splits_dir: str = ""
    png: bool = False
    height: int = 0
    width: int = 0
    batch_size: int = 8
    cam_height: float = 1.65
    dgc_intrinsics: str = "average"
    dgc_method: str = "paper"
    post_process: bool = False
    object_mask_dir: str = ""
    save_pred_disps: bool = False
    quiet: bool = False

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "Split":
        split = cls(
            **{
                f.name: getattr(args, f.name)
                for f in dataclasses.fields(cls)
                if hasattr(args, f.name)
            }
        )
        if not split.is_synthetic and not split.data_path:
            raise ExperimentError(
                f"--eval_split {split.eval_split} needs --data_path (the KITTI raw root)"
            )
        if split.batch_size < 1:
            raise ExperimentError(f"--batch_size {split.batch_size} must be >= 1")
        return split

    @property
    def is_synthetic(self) -> bool:
        return self.eval_split == "synthetic"

    def describe(self) -> str:
        if self.data_path:
            data = self.data_path
        else:
            from dnet_jax.config import DEFAULT_DATA_ROOT

            data = f"{DEFAULT_DATA_ROOT} (the default synthetic set)"
        return (
            f"{self.eval_split} split of {data}"
            + (" (SYNTHETIC)" if self.is_synthetic else "")
            + (f", {self.dgc_method} DGC" if self.dgc_method != "paper" else "")
        )


@dataclasses.dataclass(frozen=True)
class Model:
    """A source of disparities: a weights folder, an external .npy, or random weights (both None)."""

    label: str
    weights: Path | None = None
    ext_disp: Path | None = None
    dcp: bool = True

    @property
    def source(self) -> str:
        if self.ext_disp is not None:
            return f"external disparities {self.ext_disp}"
        return (
            str(self.weights)
            if self.weights is not None
            else f"random weights ({'DCP' if self.dcp else 'baseline'})"
        )


def add_split_args(p: argparse.ArgumentParser, out_default: Path) -> None:
    """The split / protocol flags every experiment script takes (names as ``dnet_jax.evaluate``)."""
    p.add_argument(
        "--data_path",
        default="",
        help="dataset root: KITTI raw, or the synthetic set "
        "(default: $DNET_JAX_DATA or ~/.cache/dnet_jax/synthetic, generated when absent)",
    )
    p.add_argument(
        "--eval_split", default="synthetic", choices=SPLITS, help="split to evaluate (paper: eigen)"
    )
    p.add_argument(
        "--splits_dir",
        default="",
        help="folder of split files and gt_depths.npz "
        "(default: <data_path>/splits for synthetic, else ./splits)",
    )
    p.add_argument("--png", action="store_true", help="read png images instead of jpg")
    p.add_argument(
        "--height", type=int, default=0, help="network input height (default: the weights')"
    )
    p.add_argument(
        "--width", type=int, default=0, help="network input width (default: the weights')"
    )
    p.add_argument("--batch_size", type=int, default=8)
    p.add_argument(
        "--cam_height", type=float, default=1.65, help="camera height h_R (metres) for DGC"
    )
    p.add_argument(
        "--dgc_intrinsics",
        default="average",
        choices=("average", "calib"),
        help="K given to DGC (see python -m dnet_jax.evaluate --help)",
    )
    p.add_argument(
        "--dgc_method",
        default="paper",
        choices=("paper", "robust"),
        help="DGC's ground: the paper's normals within 5 degrees, or the robust fitted plane; "
        "run a script once with each to set them side by side",
    )
    p.add_argument("--post_process", action="store_true", help="flip post-processing")
    p.add_argument(
        "--save_pred_disps",
        action="store_true",
        help="keep the network's disparities as <out_dir>/disps_<model>.npy (to re-score them)",
    )
    p.add_argument(
        "--out_dir", type=Path, default=out_default, help=f"output folder (default: {out_default})"
    )
    p.add_argument("--quiet", action="store_true", help="print only the final table")


def resolve_model(
    path: str | Path | None,
    default: Path,
    *,
    dcp: bool,
    label: str,
    ext_disp: str | Path | None = None,
    flag: str = "--load_weights_folder",
) -> Model:
    """``Model`` for a weights flag: an explicit path must exist; the default may be absent, in
    which case random weights are used and a warning is printed."""
    if ext_disp:
        ext = Path(ext_disp).expanduser()
        if not ext.is_file():
            raise ExperimentError(f"--ext_disp_to_eval {ext} does not exist")
        return Model(label, ext_disp=ext, dcp=dcp)
    if path:
        p = Path(path).expanduser()
        if not p.exists():
            raise ExperimentError(f"{flag} {p} does not exist")
        return Model(label, weights=p, dcp=dcp)
    if default.exists():
        return Model(label, weights=default, dcp=dcp)
    print(
        f"WARNING: {flag}: {default} is absent (run experiments/learn_synthetic.py to train it); "
        f"using RANDOM {'DCP' if dcp else 'baseline'} weights: the numbers below mean nothing",
        file=sys.stderr,
    )
    return Model(label, dcp=dcp)


def random_weights(num_layers: int = 18, dcp: bool = True, seed: int = 0) -> dict:
    """He-normal random DepthNet variables (BN: mean 0, var 1), in the ``load_weights`` layout.

    Filled from the abstract shapes with numpy, so no ``init`` compile is needed.
    """
    import jax
    import jax.numpy as jnp

    from dnet_jax.models import DepthNet

    abstract = jax.eval_shape(
        DepthNet(num_layers, dcp).init, jax.random.PRNGKey(0), jnp.zeros((1, 64, 64, 3))
    )
    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        name = jax.tree_util.keystr(path)
        if "var" in name or "scale" in name:
            return np.ones(leaf.shape, np.float32)
        if "kernel" in name:
            return (
                rng.standard_normal(leaf.shape) * math.sqrt(2.0 / np.prod(leaf.shape[:-1]))
            ).astype(np.float32)
        return np.zeros(leaf.shape, np.float32)

    depth = jax.tree_util.tree_map_with_path(fill, abstract)
    return {
        "depth": depth,
        "pose": None,
        "meta": {
            "num_layers": num_layers,
            "dcp": dcp,
            "height": None,
            "width": None,
            "use_stereo": False,
            "pose": None,
            "source": "random",
        },
    }


# ----------------------------------------------------------------------------------------------
# Running dnet_jax.evaluate


def _eval_config(split: Split, **kw):
    from dnet_jax.evaluate import EvalConfig

    return EvalConfig(
        eval_split=split.eval_split,
        data_path=split.data_path,
        splits_dir=split.splits_dir,
        png=split.png,
        height=split.height,
        width=split.width,
        batch_size=split.batch_size,
        cam_height=split.cam_height,
        dgc_intrinsics=split.dgc_intrinsics,
        dgc_method=split.dgc_method,
        post_process=split.post_process,
        object_mask_dir=split.object_mask_dir,
        **kw,
    )


def _evaluate(cfg, quiet: bool) -> dict:
    from dnet_jax.evaluate import evaluate

    log = (lambda s: None) if quiet else print
    if not quiet:
        return evaluate(cfg, log=log)
    with contextlib.redirect_stdout(io.StringIO()):
        return evaluate(cfg, log=log)


def predict(split: Split, model: Model, work_dir: Path) -> Path:
    """The model's disparities on the split, as ``<work_dir>/disps_<label>.npy`` (N, h, w)."""
    if model.ext_disp is not None:
        return model.ext_disp
    work_dir.mkdir(parents=True, exist_ok=True)
    out = work_dir / f"disps_{model.label}.npy"
    with contextlib.ExitStack() as stack:
        weights = model.weights
        if weights is None:
            from dnet_jax.weights.store import save_weights

            weights = Path(stack.enter_context(tempfile.TemporaryDirectory())) / "random_weights"
            save_weights(weights, random_weights(dcp=model.dcp))
        if not split.quiet:
            print(f"-> {model.label}: predicting with {model.source}")
        res = _evaluate(
            _eval_config(split, load_weights_folder=str(weights), no_eval=True, quiet=split.quiet),
            split.quiet,
        )
    np.save(out, res["pred_disps"])
    return out


def score(
    split: Split,
    disps: Path,
    scaling: str,
    out_dir: Path,
    *,
    eval_object: bool = False,
    report_dgc: bool = True,
) -> dict:
    """``dnet_jax.evaluate`` of saved disparities under one scaling; its result dict (with ``csv``)."""
    cfg = _eval_config(
        split,
        ext_disp_to_eval=str(disps),
        scaling=scaling,
        eval_object=eval_object,
        no_dgc_report=not report_dgc,
        out_dir=str(out_dir),
        quiet=split.quiet,
    )
    return _evaluate(cfg, split.quiet)


def run_model(
    split: Split,
    model: Model,
    scalings: Sequence[str],
    out_dir: Path,
    *,
    eval_object: bool = False,
    report_dgc: bool = True,
) -> dict[str, dict]:
    """Predict once, score under every scaling: ``{scaling: evaluate result}``.

    The disparities live in a temporary folder unless ``split.save_pred_disps``."""
    tag = "_object" if eval_object else ""
    with tempfile.TemporaryDirectory() as tmp:
        disps = predict(split, model, out_dir if split.save_pred_disps else Path(tmp))
        return {
            s: score(
                split,
                disps,
                s,
                out_dir / f"eval_{model.label}_{s}{tag}",
                eval_object=eval_object,
                report_dgc=report_dgc or s == "dgc",
            )
            for s in scalings
        }


def summary(result: dict) -> dict[str, Any]:
    """The JSON-worthy part of an evaluate result: metrics, scale statistics, DGC summary, paths."""
    keep = (
        "metrics",
        "num_frames",
        "num_evaluated",
        "scaling",
        "scale_ratios",
        "gt_scale_ratios",
        "dgc",
    )
    out = {k: result.get(k) for k in keep}
    out["per_frame_csv"] = str(result.get("csv", ""))
    out["metrics_json"] = str(result.get("json", ""))
    return out


def read_per_frame(path: str | Path) -> list[dict[str, Any]]:
    """``per_frame.csv`` rows with numbers as float (empty cells -> nan), ``dgc_valid`` as bool."""
    rows = []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            row: dict[str, Any] = {}
            for k, v in r.items():
                if k == "name":
                    row[k] = v
                elif k == "dgc_valid":
                    row[k] = v.strip().lower() == "true"
                else:
                    row[k] = float(v) if v not in ("", None) else float("nan")
            rows.append(row)
    return rows


def write_json(path: Path, obj: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(json_safe(obj), indent=1))
    return path


def run_script(main_fn, argv=None) -> int:
    """Call ``main_fn(argv)``; a bad input (ValueError, OSError) prints one line and returns 2."""
    try:
        return main_fn(argv)
    except (ValueError, OSError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"{Path(sys.argv[0]).name}: error: {msg}", file=sys.stderr)
        return 2
