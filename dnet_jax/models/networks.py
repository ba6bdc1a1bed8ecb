"""The depth and pose networks of one training config, applied as pure functions of their variables.

``Networks(model, conv)`` holds the Flax modules of a :class:`ModelConfig` (a training run's
``Config.model``), their convolutions computed by ``conv`` (a
:class:`~dnet_jax.ops.conv.ConvBackend`, XLA by default); ``init(key)`` gives the variables pytree

    {'params':      {'depth': {'encoder', 'decoder'}, 'pose': {...}[, 'metric': {'log_s'}]},
     'batch_stats': {'depth': {'encoder'},            'pose': {...}}}

(``'metric'``: a learned metric scale s = exp(log_s)), and ``forward`` maps a batch to
disparities (scales 0..3) and target->source poses ``T_{t→t'}`` (B, F−1, 4, 4) in
``model.loader_frame_ids[1:]`` order (posecnn's with unscaled translations). Which frames the pose
net sees, inversions and stereo: docs/training.md.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dnet_jax.geometry import transformation_from_parameters
from dnet_jax.models import (
    PRECISIONS,
    DepthDecoder,
    DepthNet,
    PoseNet,
    ResnetEncoder,
    depth_forward,
    num_ch_enc,
)
from dnet_jax.models.config import ModelConfig
from dnet_jax.ops.conv import XLA, ConvBackend


class Networks:
    """Flax modules for ``model`` and the pure forward pass of the whole model."""

    def __init__(self, model: ModelConfig, conv: ConvBackend = XLA):
        if not isinstance(model, ModelConfig):
            raise TypeError(f"Networks takes a ModelConfig (a Config's .model), got {model!r:.80}")
        self.model, self.conv = model, conv
        self.encoder = ResnetEncoder(model.num_layers, 1, conv)
        self.decoder = DepthDecoder(num_ch_enc(model.num_layers), model.dcp, conv)
        self.depth_net = DepthNet(model.num_layers, model.dcp, conv)  # encoder + decoder, inference
        self.temporal = tuple(f for f in model.frame_ids if f != 0)
        self.pose = None
        if self.temporal:
            n = model.num_pose_frames
            frames_out = 2 if model.pose_model_type == "separate_resnet" and n == 2 else n - 1
            self.pose = PoseNet(model.pose_model_type, model.num_layers, n, frames_out, conv)
        self.compute_dtype = PRECISIONS[model.precision]

    # ------------------------------------------------------------------------------------------
    def init(self, key, height: int | None = None, width: int | None = None) -> dict:
        """Random variables (jit-compiled init; the size only shapes the trace, not the weights)."""
        h, w = height or min(self.model.height, 64), width or min(self.model.width, 64)
        return jax.jit(self._init, static_argnums=(1, 2))(key, h, w)

    def _init(self, key, h: int, w: int) -> dict:
        k_enc, k_dec, k_pose = jax.random.split(key, 3)
        x = jnp.zeros((1, h, w, 3), jnp.float32)
        enc = self.encoder.init(k_enc, x, train=False)
        feats = self.encoder.apply(enc, x, train=False)
        dec = self.decoder.init(k_dec, feats)
        params = {"depth": {"encoder": enc["params"], "decoder": dec["params"]}}
        stats = {"depth": {"encoder": enc["batch_stats"]}}
        if self.pose is not None:
            if self.model.pose_model_type == "shared":
                pin = [feats] * self.model.num_pose_frames
            else:
                pin = jnp.zeros((1, h, w, 3 * self.model.num_pose_frames), jnp.float32)
            pv = self.pose.init(k_pose, pin, train=False)
            params["pose"] = pv["params"]
            stats["pose"] = pv.get("batch_stats", {})
        else:
            params["pose"], stats["pose"] = {}, {}
        if self.model.learns_metric_scale:  # log s of the learned metric scale, s = 1 at init
            params["metric"] = {"log_s": jnp.zeros((), jnp.float32)}
        return {"params": params, "batch_stats": stats}

    # ------------------------------------------------------------------------------------------
    def _cast(self, tree):
        if self.compute_dtype == jnp.float32:
            return tree
        return jax.tree_util.tree_map(lambda a: a.astype(self.compute_dtype), tree)

    def _encode(self, params, stats, x, train):
        v = {
            "params": self._cast(params["depth"]["encoder"]),
            "batch_stats": stats["depth"]["encoder"],
        }
        if train:
            feats, upd = self.encoder.apply(v, x, train=True, mutable=["batch_stats"])
            return feats, upd["batch_stats"]
        return self.encoder.apply(v, x, train=False), stats["depth"]["encoder"]

    def _pose(self, params, stats, inputs, train):
        v = {"params": self._cast(params["pose"])}
        if stats["pose"]:
            v["batch_stats"] = stats["pose"]
        gain = self.model.pose_translation_gain  # --pose_translation_gain (1: Monodepth2)
        if train and stats["pose"]:
            (aa, t), upd = self.pose.apply(v, inputs, train=True, mutable=["batch_stats"])
            return aa, t * gain if gain != 1 else t, upd["batch_stats"]
        aa, t = self.pose.apply(v, inputs, train=train)
        return aa, t * gain if gain != 1 else t, stats["pose"]

    def depth(self, variables, image):
        """Disparities only (eval mode): image (B,H,W,3) in [0,1] -> 4 × (B,H/2^s,W/2^s,1) f32."""
        v = {
            "params": variables["params"]["depth"],
            "batch_stats": variables["batch_stats"]["depth"],
        }
        return depth_forward(self.depth_net, v, image, self.compute_dtype)[0]

    def forward(self, params, stats, batch, train: bool):
        """Whole-model forward pass.

        Args:
          params, stats: the 'params' / 'batch_stats' trees of ``init``.
          batch: dict with ``color_aug`` (B, F, H, W, 3) in ``loader_frame_ids`` order, and
            ``stereo_T`` (B, 4, 4) when 's' is loaded.
        Returns:
          ``(disps, poses, new_stats)``: disps a tuple of 4 (B, H/2^s, W/2^s, 1) float32;
          poses (B, F−1, 4, 4) float32 target->source; new_stats the updated batch statistics.
        """
        m = self.model
        frames = m.loader_frame_ids
        colors = batch["color_aug"].astype(self.compute_dtype)
        b = colors.shape[0]
        new_stats = {"depth": {}, "pose": stats["pose"]}
        by_frame = {f: colors[:, i] for i, f in enumerate(frames)}

        if m.pose_model_type == "shared" and self.temporal:
            # Monodepth2: every temporal frame goes through the depth encoder in one pass.
            tf = [f for f in frames if f != "s"]
            stacked = jnp.concatenate([by_frame[f] for f in tf], axis=0)
            all_feats, enc_stats = self._encode(params, stats, stacked, train)
            feats_of = {f: [x[i * b : (i + 1) * b] for x in all_feats] for i, f in enumerate(tf)}
            feats = feats_of[0]
        else:
            feats, enc_stats = self._encode(params, stats, by_frame[0], train)
        new_stats["depth"]["encoder"] = enc_stats
        disps = self.decoder.apply({"params": self._cast(params["depth"]["decoder"])}, feats)
        disps = tuple(d.astype(jnp.float32) for d in disps)

        poses = {}
        if self.temporal:
            pstats = stats
            if m.pose_model_input == "all":
                tf = [f for f in frames if f != "s"]
                inputs = (
                    [feats_of[f] for f in tf]
                    if m.pose_model_type == "shared"
                    else jnp.concatenate([by_frame[f] for f in tf], axis=-1)
                )
                aa, t, ps = self._pose(params, pstats, inputs, train)
                for i, f in enumerate(tf[1:]):
                    poses[f] = transformation_from_parameters(
                        aa[:, i].astype(jnp.float32), t[:, i].astype(jnp.float32)
                    )
                new_stats["pose"] = ps
            else:
                for f in self.temporal:
                    pair = (f, 0) if f < 0 else (0, f)
                    if m.pose_model_type == "shared":
                        inputs = [feats_of[pair[0]], feats_of[pair[1]]]
                    else:
                        inputs = jnp.concatenate([by_frame[pair[0]], by_frame[pair[1]]], axis=-1)
                    aa, t, ps = self._pose(params, pstats, inputs, train)
                    pstats = {"depth": stats["depth"], "pose": ps}
                    poses[f] = transformation_from_parameters(
                        aa[:, 0].astype(jnp.float32), t[:, 0].astype(jnp.float32), invert=f < 0
                    )
                new_stats["pose"] = pstats["pose"]
        if "s" in frames:
            poses["s"] = batch["stereo_T"].astype(jnp.float32)
        pose_stack = jnp.stack([poses[f] for f in frames[1:]], axis=1)
        return disps, pose_stack, new_stats
