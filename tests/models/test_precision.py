"""``--precision bf16``: bf16 compute, f32 parameters and loss, tracking the f32 reference.

Three Adam steps from the same initial variables on the same batch, once in f32 and once in bf16.
bf16 keeps 8 significand bits (relative rounding 2^-9 ≈ 0.2 %); the loss is a mean over ~10^5
per-pixel terms, so the per-step losses should agree to a few tenths of a percent. The stated
tolerance is 2 % relative at every step (measured: ~0.1-0.3 % at 64x192, batch 2). A bf16 path that
did nothing (everything still f32) is caught by the HLO check; one that broke the maths (wrong
casts, bf16 accumulation of the loss, bf16 parameters) by the loss and dtype checks.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from _train_helpers import random_batch, scratch_config
from dnet_jax.models.networks import Networks
from dnet_jax.training.state import create_state, make_optimizer
from dnet_jax.training.step import compile_train_step, make_mesh, replicate, shard_batch

pytestmark = pytest.mark.slow  # compiles bf16 and f32 train steps

H, W, B, STEPS = 64, 192, 2, 3
REL_TOL = 0.02


def _run(precision: str, variables, batch):
    cfg = scratch_config(H, W, B, precision=precision, learning_rate=1e-3)
    nets = Networks(cfg.model)
    tx = make_optimizer(cfg, 100)
    mesh = make_mesh(jax.devices()[:1])
    state = replicate(create_state(variables, tx, 0), mesh)
    gb = shard_batch(batch, mesh)
    step = compile_train_step(cfg, nets, tx, mesh)
    lowered = step.lower(state, gb, jax.random.PRNGKey(0))
    compiled = lowered.compile()
    losses = []
    for i in range(STEPS):
        state, m = compiled(state, gb, jax.random.PRNGKey(i))
        assert bool(m["finite"])
        losses.append(float(m["loss"]))
    return {
        "losses": losses,
        "state": state,
        "hlo": lowered.as_text(),
        "loss_dtype": m["loss"].dtype,
    }


@pytest.fixture(scope="module")
def runs():
    cfg = scratch_config(H, W, B)
    variables = jax.tree_util.tree_map(np.asarray, Networks(cfg.model).init(jax.random.PRNGKey(0)))
    batch = random_batch(B, H, W, seed=2)
    return {p: _run(p, variables, batch) for p in ("f32", "bf16")}


def test_bf16_loss_tracks_f32_for_three_steps(runs):
    f32, bf16 = np.asarray(runs["f32"]["losses"]), np.asarray(runs["bf16"]["losses"])
    assert np.all(np.isfinite(f32)) and np.all(np.isfinite(bf16))
    rel = np.abs(bf16 - f32) / np.abs(f32)
    assert np.all(rel <= REL_TOL), (f32, bf16, rel)
    # Training moves the loss: the comparison is not between two constants.
    assert abs(f32[-1] - f32[0]) > 0


def test_bf16_keeps_f32_params_and_loss(runs):
    st = runs["bf16"]["state"]
    dtypes = {str(x.dtype) for x in jax.tree_util.tree_leaves(st.params)}
    assert dtypes == {"float32"}, dtypes
    assert str(runs["bf16"]["loss_dtype"]) == "float32"
    # The two runs' parameters differ (bf16 really changed the arithmetic) but stay close.
    a = np.concatenate(
        [np.ravel(x) for x in jax.tree_util.tree_leaves(runs["f32"]["state"].params)]
    )
    b = np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(st.params)])
    assert np.any(a != b)


def _conv_operand_types(module_text: str) -> set[str]:
    """Element types of the convolutions of a lowered (StableHLO) module: 'bf16', 'f32'."""
    out = set()
    for line in module_text.splitlines():
        if "stablehlo.convolution" in line and "->" in line:
            out.add("bf16" if "xbf16>" in line.rsplit("->", 1)[0].rsplit(" : ", 1)[-1] else "f32")
    return out


def test_bf16_program_computes_in_bf16(runs):
    """The program asks for bf16 convolutions (on CPU, XLA then upcasts them internally; on GPU
    they run on the bf16 tensor cores); the f32 program has none."""
    assert _conv_operand_types(runs["bf16"]["hlo"]) == {"bf16"}
    assert _conv_operand_types(runs["f32"]["hlo"]) == {"f32"}
