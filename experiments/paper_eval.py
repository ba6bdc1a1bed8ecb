"""Run one model over an evaluation split and return its per-frame records (used by every table script).

    split = Split.from_args(args)                  # --data_path, --eval_split, --splits_dir, …
    model = dnet_model(args)                       # --load_weights_folder or --ext_disp_to_eval
    results = run_model(split, model, ("gt", "dgc"), out_dir)   # {scaling: evaluate() result}

A model is a weights folder, an external ``.npy`` of disparities (``--ext_disp_to_eval``), or —
when the default weights (``experiments/results/learn_synthetic/weights``, written by
``python -m experiments.learn_synthetic``) are absent — random weights, with a printed warning.
The network runs once (``python -m dnet_jax.evaluate --no_eval``); its disparities are saved to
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
import sys
import tempfile
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from dnet_jax.evaluation.config import SYNTHETIC_SPLITS, EvalConfig
from dnet_jax.evaluation.results import json_safe
from dnet_jax.models import random_depth_variables

EXPERIMENTS = Path(__file__).resolve().parent
DEFAULT_WEIGHTS = EXPERIMENTS / "results" / "learn_synthetic" / "weights"
DEFAULT_BASELINE_WEIGHTS = EXPERIMENTS / "results" / "learn_synthetic" / "weights_baseline"
SPLITS = (*SYNTHETIC_SPLITS, "eigen", "eigen_benchmark")
DGC_METHODS = ("paper", "robust")


class ExperimentError(ValueError):
    """Bad input to an experiment script: one line naming the flag, file or value."""


def results_dir(script: str) -> Path:
    """``experiments/results/<script>``: the default ``--out_dir`` of a script."""
    return EXPERIMENTS / "results" / script


# ----------------------------------------------------------------------------------------------
# The split and the model


# Which frames to score and how: the ``dnet_jax.evaluate`` flags the experiments share, with
# EvalConfig's types and defaults.
SPLIT_FLAGS = ("eval_split", "data_path", "splits_dir", "png", "height", "width", "batch_size",
               "cam_height", "dgc_intrinsics", "dgc_method", "post_process", "object_mask_dir",
               "save_pred_disps", "quiet")  # fmt: skip


class _SplitMethods:
    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "Split":
        split = cls(
            **{
                f.name: getattr(args, f.name)
                for f in dataclasses.fields(cls)
                if hasattr(args, f.name)
            }
        )
        if isinstance(split.dgc_method, list):  # side by side: each run replaces it
            split = dataclasses.replace(split, dgc_method=split.dgc_method[0])
        if not split.is_synthetic and not split.data_path:
            raise ExperimentError(
                f"--eval_split {split.eval_split} needs --data_path (the KITTI raw root)"
            )
        if split.batch_size < 1:
            raise ExperimentError(f"--batch_size {split.batch_size} must be >= 1")
        return split

    @property
    def is_synthetic(self) -> bool:
        return self.eval_split in SYNTHETIC_SPLITS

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


Split = dataclasses.make_dataclass(
    "Split",
    [(f.name, f.type, f.default) for f in dataclasses.fields(EvalConfig) if f.name in SPLIT_FLAGS],
    bases=(_SplitMethods,),
    frozen=True,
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


def script_parser(name: str, description: str, side_by_side=False) -> argparse.ArgumentParser:
    """A script's parser with the split flags; ``--out_dir`` defaults to ``results_dir(name)``."""
    p = argparse.ArgumentParser(description=description)
    add_split_args(p, results_dir(name), side_by_side)
    return p


def add_model_args(p: argparse.ArgumentParser) -> None:
    """``--load_weights_folder`` / ``--ext_disp_to_eval``: the one DNet model a script scores."""
    p.add_argument(
        "--load_weights_folder", default="", help=f"the model (default: {DEFAULT_WEIGHTS})"
    )
    p.add_argument(
        "--ext_disp_to_eval",
        default="",
        help="score these (N, h, w) disparities instead of a model",
    )


def add_split_args(p: argparse.ArgumentParser, out_default: Path, side_by_side=False) -> None:
    """The split / protocol flags every experiment script takes (names as ``dnet_jax.evaluate``).

    ``side_by_side``: ``--dgc_method`` takes several methods (default both), for the scripts that
    set them side by side (``dgc_runs``)."""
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
        "--height", type=int, default=None, help="network input height (default: the weights')"
    )
    p.add_argument(
        "--width", type=int, default=None, help="network input width (default: the weights')"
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
        nargs="+" if side_by_side else None,
        default=list(DGC_METHODS) if side_by_side else "paper",
        choices=DGC_METHODS,
        help="DGC's ground: the paper's normals within 5 degrees, or the robust fitted plane"
        + (" (each given is run, side by side)" if side_by_side else ""),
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
        f"WARNING: {flag}: {default} is absent (run python -m experiments.learn_synthetic to train it); "
        f"using RANDOM {'DCP' if dcp else 'baseline'} weights: the numbers below mean nothing",
        file=sys.stderr,
    )
    return Model(label, dcp=dcp)


def dnet_model(args: argparse.Namespace) -> Model:
    """The DCP model of ``add_model_args``' flags, labelled ``dnet``."""
    return resolve_model(
        args.load_weights_folder,
        DEFAULT_WEIGHTS,
        dcp=True,
        label="dnet",
        ext_disp=args.ext_disp_to_eval,
    )


def random_weights(num_layers: int = 18, dcp: bool = True, seed: int = 0) -> dict:
    """:func:`dnet_jax.models.random_depth_variables` in the ``load_weights`` layout."""
    depth = random_depth_variables(num_layers, dcp, seed)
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


# the Split fields that are not dnet_jax.evaluate's
_NOT_EVAL = ("save_pred_disps", "quiet")


def _eval_config(split: Split, **kw):
    shared = {k: v for k, v in dataclasses.asdict(split).items() if k not in _NOT_EVAL}
    return EvalConfig(**shared, **kw)


def _evaluate(cfg, quiet: bool) -> dict:
    from dnet_jax.evaluation.depth import evaluate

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
    """Predict once, score under every scaling: ``{scaling: evaluate result}``. A scaling
    ``dgc:M`` is DGC with method M (``dgc_runs``).

    The disparities live in a temporary folder unless ``split.save_pred_disps``."""
    tag = "_object" if eval_object else ""
    with tempfile.TemporaryDirectory() as tmp:
        disps = predict(split, model, out_dir if split.save_pred_disps else Path(tmp))
        out = {}
        for s in scalings:
            scaling, _, method = s.partition(":")
            out[s] = score(
                dataclasses.replace(split, dgc_method=method) if method else split,
                disps,
                scaling,
                out_dir / f"eval_{model.label}_{s.replace(':', '_')}{tag}",
                eval_object=eval_object,
                report_dgc=report_dgc or scaling == "dgc",
            )
        return out


def dgc_runs(args: argparse.Namespace) -> tuple[str, ...]:
    """The scalings ``dgc:M`` of a side-by-side script's ``--dgc_method`` list."""
    return tuple(f"dgc:{m}" for m in dict.fromkeys(args.dgc_method))


def run_dnet(
    args: argparse.Namespace, scalings: Sequence[str] = ("gt", "dgc"), report_dgc: bool = False
) -> tuple[Split, Model, dict[str, dict]]:
    """The split and the DNet model of a script's flags (``add_model_args``), and ``run_model``'s
    results of it under ``scalings`` into ``args.out_dir``."""
    split = Split.from_args(args)
    model = dnet_model(args)
    return split, model, run_model(split, model, scalings, args.out_dir, report_dgc=report_dgc)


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


def gt_dgc_summaries(results: dict[str, dict]) -> dict[str, dict]:
    """``{"GT": summary, "DGC": summary}`` of ``run_model``'s ``gt`` and ``dgc`` results."""
    return {"GT": summary(results["gt"]), "DGC": summary(results["dgc"])}


def record(name: str, split: Split, model: Model, **fields) -> dict[str, Any]:
    """A script's JSON record: its name, the split, whether it is synthetic, the model, ``fields``."""
    return {
        "script": name,
        "data": split.describe(),
        "synthetic": split.is_synthetic,
        "model": model.source,
        **fields,
    }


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
