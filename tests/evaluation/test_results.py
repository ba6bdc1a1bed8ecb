"""dnet_jax.evaluation.results.json_safe: what reaches a JSON file, against values written out by
hand."""

import json
from pathlib import Path

import numpy as np

from dnet_jax.evaluation.results import json_safe


def test_json_safe_converts_numpy_nan_and_paths():
    raw = {
        "a": np.float32(0.5),
        "b": [np.int64(3), float("nan"), np.float64(np.inf)],
        "c": np.array([[1, 2], [3, 4]], np.int32),
        "d": (np.bool_(True), Path("/tmp/x")),
        7: {"nested": np.array([np.nan, 1.5])},
    }
    out = json_safe(raw)
    assert out == {
        "a": 0.5,
        "b": [3, None, None],
        "c": [[1, 2], [3, 4]],
        "d": [True, "/tmp/x"],
        "7": {"nested": [None, 1.5]},
    }
    assert json.loads(json.dumps(out, allow_nan=False)) == out  # strict JSON, no NaN token
    assert type(out["b"][0]) is int and type(out["d"][0]) is bool
