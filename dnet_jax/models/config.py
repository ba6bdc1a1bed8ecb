"""What :class:`~dnet_jax.models.networks.Networks` builds: the few settings of the networks
themselves, apart from the training config's data, loss and optimisation flags (which holds one
as ``Config.model``)."""

from __future__ import annotations

import dataclasses

from dnet_jax.models.pose import num_pose_frames

__all__ = ["ModelConfig"]


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The depth and pose networks and the frames they see.

    ``num_layers``: ResNet depth of the encoders; ``dcp``: DNet's DCP decoder (else Monodepth2's
    baseline); ``frame_ids``: the temporal frames, target 0 first, with ``use_stereo`` the
    stereo frame 's' too; ``pose_model_type`` / ``pose_model_input``: Monodepth2's pose variants
    (``separate_resnet`` | ``shared`` | ``posecnn``, ``pairs`` | ``all``); ``precision``: the
    compute dtype (``f32`` | ``bf16``); ``pose_translation_gain``: the pose translation's factor;
    ``learns_metric_scale``: a learned log s beside the weights; ``height`` × ``width``: the
    training size (the init traces at most 64 × 64 of it).
    """

    num_layers: int = 18
    dcp: bool = True
    frame_ids: tuple = (0, -1, 1)
    use_stereo: bool = False
    pose_model_type: str = "separate_resnet"
    pose_model_input: str = "pairs"
    precision: str = "f32"
    pose_translation_gain: float = 1.0
    learns_metric_scale: bool = False
    height: int = 192
    width: int = 640

    @property
    def num_pose_frames(self) -> int:
        """N frames the pose net sees at once: 2 for ``pairs``, all temporal ones for ``all``."""
        return num_pose_frames(self.pose_model_input, self.frame_ids)

    @property
    def loader_frame_ids(self) -> tuple:
        """Frames a batch holds: ``frame_ids`` plus ``'s'`` with ``use_stereo``."""
        return tuple(self.frame_ids) + (("s",) if self.use_stereo else ())

    def replace(self, **kw) -> "ModelConfig":
        return dataclasses.replace(self, **kw)
