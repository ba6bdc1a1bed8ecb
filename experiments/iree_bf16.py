"""Does IREE reach this CPU's bf16 units where XLA:CPU does not? The depth net through IREE (JSON).

    python -m experiments.iree_bf16 export --dir D [--height 192 --width 640]   # the jax venv
    IREE_PY -m experiments.iree_bf16 run --dir D [--repeats 10] [--iree_flag F ...]  # IREE venv

``export`` writes the ResNet-18 DCP depth network (random weights, eval mode, batch 1) as
StableHLO (``jax.export``), once in f32 and once with bf16 compute, with the weights as
arguments (``weights.npz``), an input image and jax's own f32 and bf16 disparities and times.
``run`` (no jax needed; ``pip install iree-base-compiler iree-base-runtime``) compiles each for
the host CPU (``llvm-cpu``, ``--iree-llvmcpu-target-cpu=host``), times it and compares its
disp_0 with jax's f32 one. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from experiments.wall_clock import timed

VARIANTS = ("f32", "bf16")


def export(out: Path, height: int, width: int, repeats: int, weights_folder: str) -> dict:
    import jax
    import jax.numpy as jnp

    from dnet_jax.models import DepthNet, depth_forward, random_depth_variables

    image = np.random.default_rng(0).uniform(0, 1, (1, height, width, 3)).astype(np.float32)
    if weights_folder:  # e.g. ../shared/fixtures/dnet_reference: its weights and its image
        from dnet_jax.weights.from_torch import load_pth_folder

        w = load_pth_folder(weights_folder)
        net, variables = DepthNet(w["meta"]["num_layers"], w["meta"]["dcp"]), w["depth"]
        expected = Path(weights_folder) / "expected.npz"
        if expected.is_file():
            image = np.load(expected)["image"][None].astype(np.float32)
    else:
        net, variables = DepthNet(18, True), random_depth_variables(18, True, seed=0)
    leaves, tree = jax.tree_util.tree_flatten(variables)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "weights.npz", *[np.asarray(a, np.float32) for a in leaves])
    np.save(out / "image.npy", image)
    res = {"image": list(image.shape), "weights": weights_folder or "random", "variants": {}}
    for v in VARIANTS:
        dtype = jnp.bfloat16 if v == "bf16" else jnp.float32

        def fn(image, *leaves, dtype=dtype):
            var = jax.tree_util.tree_unflatten(tree, leaves)
            return depth_forward(net, var, image, dtype)[0][0]

        f = jax.jit(fn)
        disp = np.asarray(f(image, *leaves))
        np.save(out / f"disp_jax_{v}.npy", disp)
        exp = jax.export.export(f, platforms=("cpu",))(image, *leaves)
        (out / f"depth_{v}.mlir").write_text(exp.mlir_module())
        kept = sorted(exp.module_kept_var_idx)  # arguments the module still takes
        (out / f"kept_{v}.json").write_text(json.dumps(kept))
        t = timed(lambda: f(image, *leaves).block_until_ready(), repeats)
        res["variants"][v] = {"jax": t}
    f32 = np.load(out / "disp_jax_f32.npy")
    res["variants"]["bf16"]["jax_max_abs_vs_f32"] = float(
        np.abs(np.load(out / "disp_jax_bf16.npy") - f32).max()
    )
    return res


def run(d: Path, repeats: int, extra: list[str]) -> dict:
    import iree.compiler as ic
    import iree.runtime as rt

    weights = np.load(d / "weights.npz")
    leaves = [weights[f"arr_{i}"] for i in range(len(weights.files))]
    image = np.load(d / "image.npy")
    f32 = np.load(d / "disp_jax_f32.npy")
    res = {"iree_flags": ["--iree-llvmcpu-target-cpu=host", *extra], "variants": {}}
    for v in VARIANTS:
        t0 = time.perf_counter()
        vmfb = ic.compile_str(
            (d / f"depth_{v}.mlir").read_text(),
            target_backends=["llvm-cpu"],
            input_type="stablehlo",
            extra_args=["--iree-llvmcpu-target-cpu=host", *extra],
        )
        compile_s = time.perf_counter() - t0
        config = rt.Config("local-task")
        ctx = rt.SystemContext(config=config)
        ctx.add_vm_module(rt.VmModule.copy_buffer(ctx.instance, vmfb))
        main = ctx.modules.jit_fn.main  # jax.export names the module after the jitted function
        kept = json.loads((d / f"kept_{v}.json").read_text())
        args = [[image, *leaves][i] for i in kept]
        out = np.asarray(main(*args).to_host())
        rec = {"compile_s": round(compile_s, 1), **timed(lambda: main(*args).to_host(), repeats)}
        rec["max_abs_vs_jax_f32"] = float(np.abs(out.reshape(f32.shape) - f32).max())
        res["variants"][v] = rec
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("export", "run"))
    ap.add_argument("--dir", type=Path, required=True)
    ap.add_argument("--height", type=int, default=192)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--weights", default="", help="a .pth folder (default: random weights)")
    ap.add_argument("--iree_flag", action="append", default=[], help="extra compiler flag")
    a = ap.parse_args(argv)
    res = (
        export(a.dir, a.height, a.width, a.repeats, a.weights)
        if a.mode == "export"
        else run(a.dir, a.repeats, a.iree_flag)
    )
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
