"""What a training run writes besides checkpoints: TensorBoard events and a JSONL metrics file.

Layout, as Monodepth2's: ``<log_path>/train`` and ``<log_path>/val`` event files, plus
``<log_path>/metrics.jsonl`` with one JSON object per logged step (read by the benchmarks).
Only process 0 writes; on other processes every method is a no-op.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np


def colormap_disparity(disp: np.ndarray) -> np.ndarray:
    """(H, W) disparity -> (H, W, 3) magma RGB in [0, 1], normalised to its 95th percentile."""
    import matplotlib  # only when an image is logged

    vmax = float(np.percentile(disp, 95)) or 1.0
    vmin = float(disp.min())
    x = np.clip((disp - vmin) / max(vmax - vmin, 1e-12), 0.0, 1.0)
    return matplotlib.colormaps["magma"](x)[..., :3].astype(np.float32)


class RunLog:
    def __init__(self, log_path: Path, enabled: bool = True):
        self.enabled = enabled
        self.log_path = Path(log_path)
        self.writers = {}
        self._jsonl = None
        if enabled:
            from tensorboardX import SummaryWriter  # only on the process that writes (0)

            self.writers = {m: SummaryWriter(str(self.log_path / m)) for m in ("train", "val")}
            self._jsonl = open(self.log_path / "metrics.jsonl", "a", buffering=1)

    def scalars(self, mode: str, step: int, values: dict) -> None:
        if not self.enabled:
            return
        for k, v in values.items():
            self.writers[mode].add_scalar(k, float(v), step)
        rec = {
            "mode": mode,
            "step": int(step),
            "time": time.time(),
            **{k: float(v) for k, v in values.items()},
        }
        self._jsonl.write(json.dumps(rec) + "\n")

    def images(
        self,
        mode: str,
        step: int,
        batch: dict,
        disp: np.ndarray,
        automask=None,
        max_images: int = 4,
    ) -> None:
        """Colour input, disparity (magma) and auto-mask of up to ``max_images`` samples."""
        if not self.enabled:
            return
        w = self.writers[mode]
        colors = np.asarray(batch["color_0"])[:, 0]
        for j in range(min(max_images, colors.shape[0])):
            w.add_image(f"color_0_0/{j}", colors[j], step, dataformats="HWC")
            w.add_image(
                f"disp_0/{j}",
                colormap_disparity(np.asarray(disp[j, ..., 0])),
                step,
                dataformats="HWC",
            )
            if automask is not None:
                w.add_image(
                    f"automask_0/{j}",
                    np.asarray(automask[j], np.float32)[..., :1],
                    step,
                    dataformats="HWC",
                )

    def flush(self) -> None:
        for w in self.writers.values():
            w.flush()

    def close(self) -> None:
        for w in self.writers.values():
            w.close()
        if self._jsonl:
            self._jsonl.close()
