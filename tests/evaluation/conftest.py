"""Fixtures of the evaluation tests: random network weights saved as a DNet checkpoint."""

import numpy as np
import pytest

POSE_META = {
    "pose_model_type": "separate_resnet",
    "num_layers": 18,
    "num_input_frames": 2,
    "num_frames_to_predict_for": 2,
}


def save_random_weights(path, with_pose: bool = False, metric_scale: float | None = None) -> dict:
    """Random DepthNet(18, dcp) weights (and a two-frame separate_resnet PoseNet) for 64x192
    saved at ``path``, with a learned ``metric_scale`` in the meta if given; returns the depth
    variables."""
    import jax.numpy as jnp

    from dnet_jax.models import DepthNet, PoseNet, random_variables
    from dnet_jax.weights.store import save_weights

    rng = np.random.default_rng(0)
    depth = random_variables(DepthNet(18, True), jnp.zeros((1, 64, 64, 3)), rng)
    pose = None
    if with_pose:
        pose = random_variables(
            PoseNet("separate_resnet", 18, 2, 2), jnp.zeros((1, 64, 64, 6)), rng
        )
    meta = {"num_layers": 18, "dcp": True, "height": 64, "width": 192, "use_stereo": False}
    if metric_scale is not None:
        meta["metric_scale"] = metric_scale
    save_weights(
        path,
        {"depth": depth, "pose": pose, "meta": {**meta, "pose": POSE_META if with_pose else None}},
    )
    return depth


@pytest.fixture(scope="module")
def random_weights_saver():
    """:func:`save_random_weights`."""
    return save_random_weights
