"""Architecture check of the torch peer: load the reference fixture checkpoints strictly and compare.

Loads shared/fixtures/dnet_reference/{encoder,depth}.pth into dnet_torch.ResnetEncoder /
DepthDecoder with strict=True, runs them in eval mode on expected.npz's image and prints JSON with
the max abs difference of each encoder feature and each disparity scale vs the stored ones.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from experiments.torch_peer import dnet_torch

DEFAULT_DIR = Path(__file__).resolve().parents[3] / "shared" / "fixtures" / "dnet_reference"
ENCODER_EXTRAS = ("height", "width", "use_stereo")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--fixtures", default=str(DEFAULT_DIR))
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    folder = Path(args.fixtures)

    enc_sd = torch.load(folder / "encoder.pth", map_location="cpu")
    extras = {k: enc_sd.pop(k) for k in ENCODER_EXTRAS if k in enc_sd}
    dec_sd = torch.load(folder / "depth.pth", map_location="cpu")
    encoder, decoder = dnet_torch.ResnetEncoder(1), dnet_torch.DepthDecoder()
    encoder.load_state_dict(enc_sd, strict=True)
    decoder.load_state_dict(dec_sd, strict=True)
    encoder.eval(), decoder.eval()

    exp = np.load(folder / "expected.npz")
    x = torch.from_numpy(exp["image"]).permute(2, 0, 1)[None].contiguous()  # HWC -> 1CHW
    with torch.no_grad():
        feats = encoder(x)
        disps = decoder(feats)
    out = {
        "torch_version": torch.__version__,
        "strict_load": True,
        "encoder_extras": {k: (v.item() if hasattr(v, "item") else v) for k, v in extras.items()},
        "input_shape": list(x.shape),
    }
    for i, f in enumerate(feats):
        want = exp[f"feature_{i}"]
        got = f[0].permute(1, 2, 0).numpy()
        assert got.shape == want.shape, (i, got.shape, want.shape)
        out[f"feature_{i}_max_abs_diff"] = float(np.abs(got - want).max())
    for s in dnet_torch.SCALES:
        want = exp[f"disp_{s}"]
        got = disps[s][0, 0].numpy()
        assert got.shape == want.shape, (s, got.shape, want.shape)
        out[f"disp_{s}_max_abs_diff"] = float(np.abs(got - want).max())
    out["disp_max_abs_diff"] = max(out[f"disp_{s}_max_abs_diff"] for s in dnet_torch.SCALES)
    out["pass_1e-4"] = bool(out["disp_max_abs_diff"] <= 1e-4)
    print(json.dumps(out, indent=1))
    return 0 if out["pass_1e-4"] else 1


if __name__ == "__main__":
    sys.exit(main())
