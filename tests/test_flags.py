"""The one flag mechanism (:mod:`dnet_jax.cli`): every command declares its flags as the fields of
one dataclass, every numeric flag carries its range (or its choices), "not given" is ``None`` and
nothing else, and a value outside a declared range is one line naming the flag (exit 2)."""

from __future__ import annotations

import dataclasses
import importlib
import math

import pytest

from dnet_jax.bench import BenchConfig
from dnet_jax.cli import check_ranges, flag, parse_dataclass, parser_from_dataclass
from dnet_jax.config import Config
from dnet_jax.convert import ConvertConfig
from dnet_jax.evaluation.config import EvalConfig, PoseEvalConfig
from dnet_jax.export import ExportConfig
from dnet_jax.export_gt import ExportGtConfig
from dnet_jax.inference.config import PredictConfig
from dnet_jax.splits import SplitsConfig
from dnet_jax.synthetic import SyntheticConfig

CONFIGS = [Config, EvalConfig, PoseEvalConfig, PredictConfig, ConvertConfig, ExportConfig,
           BenchConfig, SyntheticConfig, ExportGtConfig, SplitsConfig]  # fmt: skip
# numeric flags whose values are checked as a set by their config's validate() instead
CHECKED_AS_A_SET = {("Config", "frame_ids"), ("Config", "scales")}


def _numeric(f) -> bool:
    kind = f.metadata.get("type") or type(f.default)
    if isinstance(f.default, tuple) and f.default:
        kind = f.metadata.get("type") or type(f.default[0])
    return kind in (int, float) and not isinstance(f.default, bool)


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
def test_every_field_is_a_declared_flag_with_one_meaning_of_unset(cls):
    for f in dataclasses.fields(cls):
        m = f.metadata
        assert "help" in m and m["help"], f"{cls.__name__}.{f.name} has no help"
        assert f.default != "", f"{cls.__name__}.{f.name}: '' for 'not given' (use None)"
        if _numeric(f) and (cls.__name__, f.name) not in CHECKED_AS_A_SET:
            bounded = any(m.get(k) is not None for k in ("gt", "ge", "lt", "le"))
            assert bounded or m.get("choices"), f"{cls.__name__}.{f.name}: no range, no choices"


@dataclasses.dataclass(frozen=True)
class _Toy:
    rate: float = flag(1.0, "a rate", gt=0, le=10)
    size: int | None = flag(None, "a size", type=int, ge=1)
    sizes: tuple = flag((1, 2), "sizes", nargs="+", type=int, ge=1)
    mode: str = flag("a", "a mode", choices=("a", "b"))
    on: bool = flag(False, "a switch")


def test_parse_and_ranges_of_a_declared_dataclass():
    p = parser_from_dataclass(_Toy, "toy", "a toy")
    cfg = parse_dataclass(_Toy, p, ["--rate", "10", "--sizes", "3", "4", "--on"])
    assert cfg == _Toy(rate=10.0, size=None, sizes=(3, 4), mode="a", on=True)
    check_ranges(cfg)  # 10 is inside (0, 10]
    for bad, needle in [
        (_Toy(rate=0.0), "--rate 0.0 must be > 0 and <= 10"),
        (_Toy(rate=10.5), "--rate 10.5 must be > 0 and <= 10"),
        (_Toy(rate=math.nan), "--rate nan must be a finite number"),
        (_Toy(rate=math.inf), "--rate inf must be a finite number"),
        (_Toy(size=0), "--size 0 must be >= 1"),
        (_Toy(sizes=(2, 0)), "--sizes 0 must be >= 1"),
    ]:
        with pytest.raises(ValueError) as e:
            check_ranges(bad)
        assert str(e.value) == needle
    with pytest.raises(SystemExit):
        parse_dataclass(_Toy, p, ["--mode", "c"])


CLI_CASES = [
    ("train", ["--learning_rate", "nan"], "--learning_rate nan"),
    ("train", ["--dgc_loss_s_max_deg", "90"], "--dgc_loss_s_max_deg 90.0 must be > 0 and < 90"),
    ("train", ["--steps", "0"], "--steps 0 must be >= 1"),
    ("evaluate", ["--cam_height", "-1"], "--cam_height -1.0 must be > 0"),
    ("evaluate", ["--pred_depth_scale_factor", "inf"], "--pred_depth_scale_factor inf"),
    ("evaluate_pose", ["--track_length", "1"], "--track_length 1 must be >= 2"),
    ("predict", ["--image_path", "x.png", "--temporal_window", "0"], "--temporal_window 0"),
    ("export", ["--load_weights_folder", "w", "--out", "o", "--s_max_deg", "0"], "--s_max_deg 0"),
    ("bench", ["--dgc_loss_weight", "-1"], "--dgc_loss_weight -1.0 must be >= 0"),
    ("synthetic", ["--out", "o", "--grade_pct", "20"], "--grade_pct 20.0 must be >= 0 and <= 15"),
]


@pytest.mark.parametrize("command,argv,needle", CLI_CASES, ids=lambda c: str(c)[:40])
def test_a_value_outside_its_range_is_one_line_naming_the_flag(
    command, argv, needle, tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)  # nothing a command might write lands in the checkout
    code = importlib.import_module(f"dnet_jax.{command}").main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert needle in err and "Traceback" not in err, err


@pytest.mark.parametrize(
    "kw,needle",
    [
        (dict(s_max_deg=90.0), "s_max_deg 90.0 must be > 0 and < 90"),
        (dict(min_depth=0.0), "min_depth 0.0 must be > 0"),
        (dict(max_depth=math.nan), "max_depth nan must be a finite number"),
        (dict(min_ground_ratio=1.0), "min_ground_ratio 1.0 must be >= 0 and < 1"),
        (dict(min_depth=5.0, max_depth=1.0), "min_depth 5.0 must be < max_depth 1.0"),
    ],
)
def test_the_predictor_checks_its_options_against_the_flags_declarations(kw, needle):
    from dnet_jax.inference.predictor import Predictor

    with pytest.raises(ValueError) as e:
        Predictor({"params": {}, "batch_stats": {}}, **kw)
    assert str(e.value) == needle
