"""Why monocular training from scratch needs the auto-mask warm-up, on rendered driving frames.

A depth net starts near a uniform disparity and a pose net near zero motion. There, with
auto-masking's identity candidates in the per-pixel minimum, a small camera motion in *any*
direction lowers DNet's loss: pixels the warp makes worse fall back on an identity candidate at no
cost, pixels it makes better count. A sideways translation lowers it most, and a pose net trained
from scratch locks on it. Without the identity candidates the forward motion of the rendered
camera lowers the loss most, and a motion the scene contradicts raises it. ``--automask_warmup_steps``
trains the first steps that way (``tests/training/test_train_step.py`` checks the step's wiring).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from dnet_jax import losses
from dnet_jax.data import kitti
from dnet_jax.data import synthetic_kitti as S
from experiments.automask_landscape import directional_loss

H, W = 64, 192
DIRECTIONS = {
    "forward": (0, 0, -1),
    "backward": (0, 0, 1),
    "sideways": (1, 0, 0),
    "other side": (-1, 0, 0),
    "up": (0, 1, 0),
}


@pytest.fixture(scope="module")
def landscape(tmp_path_factory):
    """DNet's loss at uniform disparity 0.5 (depth 0.2) for |t| = 0.002 along each direction, with
    and without the identity candidates, over 8 triplets of a rendered drive (no traffic jam)."""
    root = S.generate(
        tmp_path_factory.mktemp("syn"), drives=3, frames=10, height=H, width=W, seed=1, workers=1
    )
    jam = {d["folder"] for d in S.read_marker(root)["drives_info"] if d["jam"]}
    folder = next(S.drive_folder(d) for d in range(3) if S.drive_folder(d) not in jam)
    lines = [f"{folder} {f} l" for f in range(1, 9)]
    ds = kitti.KITTIRAWDataset(
        str(root), lines, H, W, frame_ids=(0, -1, 1), num_scales=4, load_depth=False
    )
    samples = [ds.get(i) for i in range(len(ds))]
    batch = {
        k: jnp.asarray(np.stack([s[k] for s in samples]))
        for k in samples[0]
        if k.startswith(("color_", "K_"))
    }
    loss = directional_loss(batch, 0.5, losses.LossConfig(frame_ids=(0, -1, 1)))

    still = float(loss(jnp.zeros(3), True))
    out = {}
    for name, d in DIRECTIONS.items():
        t = 0.002 * jnp.asarray(d, jnp.float32)
        out[name] = (float(loss(t, True)), float(loss(t, False)))
    return still, out


def test_with_identity_candidates_any_small_motion_lowers_the_loss(landscape):
    still, out = landscape
    for name, (masked, _) in out.items():
        assert masked < still, (name, masked, still)
    # ... and a sideways translation lowers it more than the true, forward one
    assert out["sideways"][0] < out["forward"][0], out


def test_without_them_the_true_motion_lowers_it_most(landscape):
    still, out = landscape
    assert out["forward"][1] < still, out
    for name in ("backward", "sideways", "other side", "up"):
        assert out[name][1] > out["forward"][1], (name, out)
    assert out["up"][1] > still, out  # a motion the scene contradicts now costs
