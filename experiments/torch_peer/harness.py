"""Differential harness: dnet_jax's trainer and loader against the PyTorch peer (``dnet_torch.py``).

Two processes, so that the jax and torch environments never mix: this file runs under the torch
interpreter for the user-facing modes and starts itself under the jax interpreter (``--jax_python``,
with the repository root on ``PYTHONPATH``) for the dnet_jax side; the two exchange ``.npz`` files
and, step by step, a memory-mapped file of dnet_jax's parameters.

Modes (torch interpreter):

``steps``
    dnet_jax's production step (``train_step.compile_train_step`` on a 1-device mesh, the Adam of
    ``train_state.make_optimizer``) and the peer's ``train_step`` start from the same weights
    (``Networks(cfg).init``, mapped to the peer's state dicts; the mapping is checked by converting
    it back with ``dnet_jax.convert``) and train on the same batches (``--steps`` batches of
    dnet_jax's loader on the synthetic set, saved once to ``batches.npz`` and read by both sides).
    The auto-mask tie-breaking noise is dnet_jax's own draw of each step (``fold_in(PRNGKey(seed),
    step)``, split per scale, as ``losses.total_loss`` does), handed to the peer as arrays
    (``--noise zero`` turns it off on both sides instead). Before the first step it compares the
    forward pass, the loss per scale and the gradient of every tensor; after every step, the loss
    and the distance between the two parameter sets. Prints one line per step and a summary, and
    writes the whole record as JSON (``--out``). With ``--f64`` a float64 copy of the peer trains
    alongside, as the float-drift yardstick: the distance of each float32 trainer from it.
``loader``
    dnet_jax's loader output for a few split lines against a loader written as the reference's is:
    PIL's antialiased Lanczos resize (scale 0 from the raw frame, scale s from scale s−1) and
    torchvision's colour jitter with dnet_jax's ``Jitter`` draw, applied in the same order with
    ``torchvision.transforms.functional`` on the PIL images. Prints and writes per scale the mean
    and max abs difference in 1/255 units, for the plain colours, the augmented ones and the
    jitter alone.

``jax-steps`` and ``jax-loader`` are the dnet_jax halves, started by the modes above.
"""

from __future__ import annotations

import argparse
import copy
import gc
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
SCALES = (0, 1, 2, 3)
FRAMES = (0, -1, 1)
PROTOCOL = "HARNESS "
JAX_SIDE = "experiments.torch_peer.harness"  # this module, run by the jax interpreter in REPO
SINGLE_THREAD_ENV = {
    "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "JAX_PLATFORMS": "cpu",
}


def default_jax_python() -> str:
    """``$DNET_JAX_PYTHON``, else the repository's ``.venv``, else this interpreter."""
    env = os.environ.get("DNET_JAX_PYTHON")
    if env:
        return env
    cand = REPO / ".venv" / "bin" / "python"
    return str(cand) if cand.is_file() else sys.executable


# ============================================================================ flax <-> torch names


def _torch_module(name: str) -> str:
    """One flax encoder module name -> its torchvision name (``layer1_0`` -> ``layer1.0``)."""
    if name.startswith("layer") and "_" in name:
        stage, block = name[5:].split("_")
        return f"layer{stage}.{block}"
    return {"downsample_conv": "downsample.0", "downsample_bn": "downsample.1"}.get(name, name)


def _decoder_module(name: str) -> str:
    """Depth decoder flax name -> ``decoder.K…`` (creation order, see dnet_torch.DepthDecoder)."""
    kind, *idx = name.split("_")
    if kind == "upconv":
        i, j = int(idx[0]), int(idx[1])
        return f"decoder.{2 * (4 - i) + j}.conv.conv"
    s = int(idx[0])
    return f"decoder.{10 + 2 * s if kind == 'dcpconv' else 11 + 2 * s}.conv"


POSE_DECODER = {"squeeze": "net.0", "pose_0": "net.1", "pose_1": "net.2", "pose_2": "net.3"}
LEAF = {
    "kernel": "weight",
    "scale": "weight",
    "bias": "bias",
    "mean": "running_mean",
    "var": "running_var",
}


def _walk(tree: dict, path: tuple = ()):
    for k, v in tree.items():
        if isinstance(v, dict):
            yield from _walk(v, path + (k,))
        else:
            yield path + (k,), v


def torch_leaves(variables: dict):
    """Yield ``(peer state-dict key, array)`` for dnet_jax variables ``{'params', 'batch_stats'}``.

    Conv kernels HWIO -> OIHW; BatchNorm scale/bias/mean/var -> weight/bias/running_mean/
    running_var; prefixes ``depth_encoder.encoder.``, ``depth_decoder.``,
    ``pose_encoder.encoder.``, ``pose_decoder.``.
    """
    for col in ("params", "batch_stats"):
        for path, value in _walk(variables.get(col, {})):
            net, part, *modules, leaf = path
            if part == "encoder":
                name = f"{net}_encoder.encoder." + ".".join(_torch_module(m) for m in modules)
            elif net == "depth":
                name = "depth_decoder." + _decoder_module(modules[0])
            else:
                name = "pose_decoder." + POSE_DECODER[modules[0]]
            a = np.asarray(value)
            if leaf == "kernel" and a.ndim == 4:
                a = a.transpose(3, 2, 0, 1)
            yield f"{name}.{LEAF[leaf]}", a


def flax_to_torch(variables: dict) -> dict[str, np.ndarray]:
    """dnet_jax variables -> the peer's ``DNetPeer`` state dict (see :func:`torch_leaves`)."""
    return {k: np.ascontiguousarray(a, dtype=np.float32) for k, a in torch_leaves(variables)}


def _strip(state: dict, prefix: str, new_prefix: str = "") -> dict:
    return {new_prefix + k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}


def check_round_trip(variables: dict, torch_state: dict) -> dict:
    """Convert ``torch_state`` back with dnet_jax.convert and compare with ``variables`` exactly."""
    import jax
    from dnet_jax.weights import from_torch

    depth = from_torch.depth_variables(
        _strip(torch_state, "depth_encoder.", ""),
        _strip(torch_state, "depth_decoder.", ""),
        18,
        True,
    )
    pose, pose_cfg = from_torch.pose_variables(
        _strip(torch_state, "pose_decoder.", ""), _strip(torch_state, "pose_encoder.", "")
    )
    want = {
        "depth": {
            "params": variables["params"]["depth"],
            "batch_stats": variables["batch_stats"]["depth"],
        },
        "pose": {
            "params": variables["params"]["pose"],
            "batch_stats": variables["batch_stats"]["pose"],
        },
    }
    got = {"depth": depth, "pose": pose}
    leaves_w = jax.tree_util.tree_leaves_with_path(want)
    leaves_g = dict(jax.tree_util.tree_leaves_with_path(got))
    worst = 0.0
    for k, v in leaves_w:
        worst = max(worst, float(np.max(np.abs(np.asarray(v) - np.asarray(leaves_g[k])))))
    return {
        "leaves": len(leaves_w),
        "same_tree": len(leaves_w) == len(leaves_g),
        "max_abs_diff": worst,
        "pose_config": pose_cfg,
    }


# ============================================================================ jax side: steps


def _send(msg: dict) -> None:
    sys.stdout.write(PROTOCOL + json.dumps(msg) + "\n")
    sys.stdout.flush()


def _wait_go() -> bool:
    line = sys.stdin.readline()
    return line.strip() == "go"


def _harness_config(args):
    from dnet_jax.config import DEFAULT_DATA_ROOT, Config

    root = Path(args.data_path).expanduser() if args.data_path else DEFAULT_DATA_ROOT
    cfg = Config(
        data_path=str(root),
        dataset="synthetic",
        height=args.height,
        width=args.width,
        batch_size=args.batch_size,
        frame_ids=FRAMES,
        seed=args.seed,
        learning_rate=args.lr,
        weights_init="scratch",
        num_workers=0,
        automask_warmup_steps=args.automask_warmup_steps,
    ).validate()
    return cfg, root


class BatchFile:
    """``batches.npz``: one entry per array and step (``color_aug_007``), read a step at a time.

    ``meta`` (JSON) records the harness settings and the array names.
    """

    def __init__(self, path: Path):
        self.z = np.load(path)
        self.meta = json.loads(str(self.z["meta"]))

    def __len__(self) -> int:
        return int(self.meta["steps"])

    def __getitem__(self, k: int) -> dict[str, np.ndarray]:
        return {n: self.z[f"{n}_{k:03d}"] for n in self.meta["names"]}

    @staticmethod
    def write(path: Path, meta: dict, batches: list[dict]) -> None:
        names = sorted(batches[0])
        arrays = {f"{n}_{k:03d}": b[n] for k, b in enumerate(batches) for n in names}
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, meta=json.dumps({**meta, "names": names}), **arrays)
        tmp.replace(path)


def _load_or_make_batches(cfg, root: Path, n: int, path: Path) -> BatchFile:
    """``n`` batches of dnet_jax's training loader, saved once to ``path`` and read back from it."""
    from dnet_jax.training import start as dtrain
    from dnet_jax.data import synthetic_kitti
    from dnet_jax.data.pipeline import Loader
    from dnet_jax.training.step import device_batch

    meta = {
        "height": cfg.height,
        "width": cfg.width,
        "batch_size": cfg.batch_size,
        "steps": n,
        "seed": cfg.seed,
        "root": str(root),
    }
    if path.is_file():
        bf = BatchFile(path)
        if {k: bf.meta.get(k) for k in meta} == meta:
            return bf
    synthetic_kitti.ensure_dataset(root)
    train_set, _ = dtrain.build_datasets(cfg)
    batches: list[dict] = []
    epoch = 0
    while len(batches) < n:
        loader = Loader(
            train_set,
            batch_size=cfg.batch_size,
            shuffle=True,
            seed=cfg.seed,
            epoch=epoch,
            num_workers=0,
            drop_last=True,
        )
        for b in loader:
            batches.append(device_batch(b))
            if len(batches) == n:
                break
        epoch += 1
    BatchFile.write(path, meta, batches)
    del batches
    return BatchFile(path)


def automask_noise(key, batch_size: int, height: int, width: int, n_sources: int = 2):
    """The noise ``losses.total_loss`` adds to the identity errors for step key ``key``: per scale
    i, ``normal(split(key, 4)[i], (B, H_s, W_s, n)) · AUTOMASK_NOISE`` (float32, NHWC)."""
    import jax
    import jax.numpy as jnp
    from dnet_jax import losses

    keys = jax.random.split(key, len(SCALES))
    return [
        np.asarray(
            jax.random.normal(
                keys[i], (batch_size, height >> s, width >> s, n_sources), jnp.float32
            )
            * losses.AUTOMASK_NOISE
        )
        for i, s in enumerate(SCALES)
    ]


def check_noise_reproduction() -> float:
    """Max abs difference between ``losses.min_reprojection``'s minimum and the minimum taken with
    :func:`automask_noise`'s construction, on random errors (0 when the draw is reproduced)."""
    import jax
    import jax.numpy as jnp
    from dnet_jax import losses

    key = jax.random.PRNGKey(123)
    k1, k2, k3 = jax.random.split(key, 3)
    reproj = jax.random.uniform(k1, (2, 8, 12, 2))
    ident = reproj + 1e-6 * jax.random.normal(k2, (2, 8, 12, 2))
    got, _, _ = losses.min_reprojection(reproj, ident, k3)
    noise = jax.random.normal(k3, ident.shape, jnp.float32) * losses.AUTOMASK_NOISE
    want = jnp.min(jnp.concatenate([ident + noise, reproj], -1), -1, keepdims=True)
    return float(jnp.max(jnp.abs(got - want)))


def jax_steps(args) -> int:
    """The dnet_jax half of ``steps`` (see the module docstring); talks over stdin/stdout."""
    import jax
    import jax.numpy as jnp
    from dnet_jax import losses
    from dnet_jax.training import step as train_step
    from dnet_jax.data import split_files
    from dnet_jax.models.networks import Networks
    from dnet_jax.training.state import create_state, make_optimizer

    work = Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    if args.noise == "zero":
        losses.AUTOMASK_NOISE = 0.0  # read when the loss is traced: no noise in the compiled step
    cfg, root = _harness_config(args)
    batches = _load_or_make_batches(cfg, root, args.steps, work / "batches.npz")
    b, h, w = cfg.batch_size, cfg.height, cfg.width

    nets = Networks(cfg.model)
    variables = jax.tree_util.tree_map(np.asarray, nets.init(jax.random.PRNGKey(cfg.seed)))
    torch_init = flax_to_torch(variables)
    np.savez(work / "init_torch.npz", **torch_init)
    round_trip = check_round_trip(variables, torch_init)

    n_train = len(split_files.read_split(cfg.resolved_splits_dir, cfg.resolved_split, "train"))
    steps_per_epoch = max(1, n_train // cfg.batch_size)  # as train.py; lr decays after 15 epochs
    tx = make_optimizer(cfg, steps_per_epoch)
    mesh = train_step.make_mesh(jax.devices()[:1])
    state = train_step.replicate(create_state(variables, tx, cfg.seed), mesh)
    step_fn = train_step.compile_train_step(cfg, nets, tx, mesh)

    def batch_at(k):
        return train_step.shard_batch(batches[k], mesh)

    # ---- step-0 diagnostics: forward pass, loss per scale, gradients of the production objective
    warm = cfg.resolved_automask_warmup_steps
    on0 = None if warm <= 0 else jnp.asarray(0 >= warm)

    def diag(params, stats, batch, key, on):
        def fn(p):
            return train_step.objective(cfg, nets, p, stats, batch, key, True, on)

        (loss, (aux, _)), grads = jax.value_and_grad(fn, has_aux=True)(params)
        disps, poses, _ = nets.forward(params, stats, batch, True)
        # the loss's own gradient with respect to its inputs (disparities, pose matrices)
        colors = {s: batch[f"color_{s}"] for s in SCALES}
        ks = {s: batch[f"K_{s}"] for s in SCALES}

        def lfn(d, p):
            return losses.total_loss(
                dict(zip(SCALES, d)),
                colors,
                p,
                ks,
                key,
                train_step.loss_config(cfg),
                automask_on=on,
            )[0]

        g_disp, g_pose = jax.grad(lfn, argnums=(0, 1))(disps, poses)
        return loss, aux, grads, disps, poses, g_disp, g_pose

    key0 = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), 0)
    t0 = time.perf_counter()
    loss0, aux0, grads0, disps0, poses0, g_disp0, g_pose0 = jax.jit(diag)(
        state.params, state.batch_stats, batch_at(0), key0, on0
    )
    np.savez(
        work / "jax_step0.npz",
        poses=np.asarray(poses0),
        automask_0=np.asarray(aux0["automask"]),
        **{f"disp_{s}": np.asarray(d) for s, d in zip(SCALES, disps0)},
        **{f"loss_grad_disp_{s}": np.asarray(d) for s, d in zip(SCALES, g_disp0)},
        loss_grad_poses=np.asarray(g_pose0),
        **{f"grad/{k}": v for k, v in torch_leaves({"params": jax.device_get(grads0)})},
    )
    diag0 = {
        "diag_s": time.perf_counter() - t0,
        "loss0": float(loss0),
        "per_scale0": np.asarray(aux0["per_scale"]).tolist(),
        "photometric0": np.asarray(aux0["photometric"]).tolist(),
        "smoothness0": np.asarray(aux0["smoothness"]).tolist(),
    }
    del loss0, aux0, grads0, disps0, poses0, g_disp0, g_pose0, torch_init
    jax.clear_caches()  # the diagnostic's executable; the step compiles on its first call
    gc.collect()

    # ---- fixed layout of the per-step exchange files
    manifest = [(k, list(v.shape)) for k, v in torch_leaves(variables)]
    offsets, o = {}, 0
    for k, shape in manifest:
        offsets[k] = (o, int(np.prod(shape)))
        o += offsets[k][1]
    del variables
    params_mm = np.memmap(work / "jax_params.f32", np.float32, "w+", shape=(o,))
    noise_shapes = [(b, h >> s, w >> s, 2) for s in SCALES]
    noise_mm = np.memmap(
        work / "noise.f32", np.float32, "w+", shape=(sum(int(np.prod(s)) for s in noise_shapes),)
    )
    _send(
        {
            "ready": True,
            "manifest": manifest,
            "noise_shapes": noise_shapes,
            "round_trip": round_trip,
            "noise_reproduction_max_abs": check_noise_reproduction(),
            **diag0,
            "automask_warmup_steps": warm,
            "noise": args.noise,
            "jax": jax.__version__,
            "device": str(jax.devices()[0]),
            "mesh_devices": int(mesh.devices.size),
        }
    )
    if not _wait_go():
        return 0
    for k in range(args.steps):
        key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), k)
        if args.noise == "jax":
            noise_mm[:] = np.concatenate([a.ravel() for a in automask_noise(key, b, h, w)])
        else:
            noise_mm[:] = 0.0
        noise_mm.flush()
        t = time.perf_counter()
        state, m = step_fn(state, batch_at(k), key)
        loss = float(m["loss"])
        dt = time.perf_counter() - t
        host = jax.device_get({"params": state.params, "batch_stats": state.batch_stats})
        for name, a in torch_leaves(host):
            o, n = offsets[name]
            params_mm[o : o + n] = a.ravel()
        params_mm.flush()
        del host
        _send(
            {
                "step": k + 1,
                "loss": loss,
                "finite": bool(m["finite"]),
                "step_s": dt,
                "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                "per_scale": np.asarray(m["per_scale"]).tolist(),
                "photometric": np.asarray(m["photometric"]).tolist(),
                "smoothness": np.asarray(m["smoothness"]).tolist(),
            }
        )
        if not _wait_go():
            return 0
    return 0


# ============================================================================ torch side: steps


def _torch_batch(batch: dict, dtype):
    """One batch of batches.npz (NHWC, frames in 0, -1, 1 order) as the peer's NCHW dicts."""
    import torch

    def t(a):
        return torch.from_numpy(np.ascontiguousarray(a)).permute(0, 3, 1, 2).to(dtype).contiguous()

    colors = {(f, s): t(batch[f"color_{s}"][:, i]) for i, f in enumerate(FRAMES) for s in SCALES}
    inputs = {f: t(batch["color_aug"][:, i]) for i, f in enumerate(FRAMES)}
    K = {s: torch.from_numpy(batch[f"K_{s}"]).to(dtype) for s in SCALES}
    return colors, inputs, K


def _read_noise(mm: np.memmap, shapes, dtype):
    import torch

    out, o = {}, 0
    for s, shape in zip(SCALES, shapes):
        n = int(np.prod(shape))
        out[s] = torch.from_numpy(np.array(mm[o : o + n]).reshape(shape)).permute(0, 3, 1, 2)
        out[s] = out[s].to(dtype).contiguous()
        o += n
    return out


def _distance(a_of: dict, b_of: dict, keys) -> dict:
    """Max abs and relative L2 distance ``‖a − b‖ / ‖b‖`` over ``keys``, and the worst tensor."""
    sq_d = sq_b = 0.0
    worst_rel = ("", 0.0, 0.0)
    worst_abs = ("", 0.0)
    shares = []
    for k in keys:
        a = np.asarray(a_of[k], np.float64)
        bb = np.asarray(b_of[k], np.float64)
        d = a - bb
        dd, nb = float(np.sum(d * d)), float(np.sum(bb * bb))
        sq_d += dd
        sq_b += nb
        shares.append((k, dd))
        mx = float(np.max(np.abs(d))) if d.size else 0.0
        rel = (dd**0.5) / (nb**0.5) if nb > 0 else (0.0 if dd == 0 else float("inf"))
        if rel > worst_rel[1]:
            worst_rel = (k, rel, mx)
        if mx > worst_abs[1]:
            worst_abs = (k, mx)
    top = sorted(shares, key=lambda x: -x[1])[:3]
    return {
        "rel_l2": (sq_d**0.5) / (sq_b**0.5),
        "max_abs": worst_abs[1],
        "top_share": [{"tensor": k, "share": v / max(sq_d, 1e-300)} for k, v in top],
        "max_abs_tensor": worst_abs[0],
        "worst_tensor": worst_rel[0],
        "worst_tensor_rel_l2": worst_rel[1],
        "worst_tensor_max_abs": worst_rel[2],
    }


def _peer_arrays(model, keys) -> dict:
    """Views (no copies) of the peer's parameters / buffers ``keys``."""
    sd = model.state_dict()
    return {k: sd[k].detach().numpy() for k in keys}


def _jax_arrays(mm: np.memmap, manifest) -> dict:
    """Views of dnet_jax's parameters in the memory-mapped exchange file."""
    out, o = {}, 0
    for name, shape in manifest:
        n = int(np.prod(shape))
        out[name] = mm[o : o + n].reshape(shape)
        o += n
    return out


def _rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def run_steps(args) -> int:
    """The ``steps`` mode (see the module docstring)."""
    import torch

    torch.set_num_threads(args.threads)
    from experiments.torch_peer import dnet_torch  # imports torch: only this (torch) side needs it

    work = Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONPATH=str(REPO), **SINGLE_THREAD_ENV)
    cmd = [
        args.jax_python,
        "-m",
        JAX_SIDE,
        "jax-steps",
        "--workdir",
        str(work),
        "--steps",
        str(args.steps),
        "--height",
        str(args.height),
        "--width",
        str(args.width),
        "--batch_size",
        str(args.batch_size),
        "--seed",
        str(args.seed),
        "--lr",
        str(args.lr),
        "--automask_warmup_steps",
        str(args.automask_warmup_steps),
        "--noise",
        args.noise,
    ]
    if args.data_path:
        cmd += ["--data_path", args.data_path]
    t_start = time.perf_counter()
    child = subprocess.Popen(
        cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd=str(REPO)
    )

    def receive() -> dict:
        while True:
            line = child.stdout.readline()
            if not line:
                raise RuntimeError(f"the jax side ended (exit {child.wait()}) before answering")
            if line.startswith(PROTOCOL):
                return json.loads(line[len(PROTOCOL) :])

    def go() -> None:
        child.stdin.write("go\n")
        child.stdin.flush()

    try:
        ready = receive()
        manifest = [(k, tuple(s)) for k, s in ready["manifest"]]
        batches = BatchFile(work / "batches.npz")
        with np.load(work / "init_torch.npz") as z:
            init = {k: torch.from_numpy(z[k]) for k in z.files}
        step0 = np.load(work / "jax_step0.npz")

        model = dnet_torch.DNetPeer().train()
        missing, unexpected = model.load_state_dict(init, strict=False)
        bad_missing = [k for k in missing if ".fc." not in k and "num_batches_tracked" not in k]
        if bad_missing or unexpected:
            raise RuntimeError(
                f"state dict mismatch: missing {bad_missing[:5]}, unexpected {unexpected[:5]}"
            )
        opt = dnet_torch.make_optimizer(model, args.lr, (0.9, 0.999), 1e-8)
        model64 = opt64 = None
        if args.f64:
            model64 = copy.deepcopy(model).double()
            init64 = copy.deepcopy(model64)
            opt64 = dnet_torch.make_optimizer(model64, args.lr, (0.9, 0.999), 1e-8)
        param_keys = [k for k, _ in model.named_parameters() if k in init]
        stat_keys = {s: [k for k in init if k.endswith(s)] for s in ("running_mean", "running_var")}
        del init
        shapes = ready["noise_shapes"]
        noise_mm = np.memmap(work / "noise.f32", np.float32, "r")
        params_mm = np.memmap(work / "jax_params.f32", np.float32, "r")

        # ---- forward pass at the initial weights (on a copy: train-mode BN updates its stats)
        colors, inputs, K = _torch_batch(batches[0], torch.float32)
        with torch.no_grad():
            disps, poses = copy.deepcopy(model)(colors, inputs)
        forward = {
            f"disp_{s}_max_abs": float(
                np.max(np.abs(disps[s].permute(0, 2, 3, 1).numpy() - step0[f"disp_{s}"]))
            )
            for s in SCALES
        }
        tp = torch.stack([poses[f] for f in (-1, 1)], 1).numpy()
        forward["pose_max_abs"] = float(np.max(np.abs(tp - step0["poses"])))
        forward["pose_translation_rel"] = _rel(tp[..., :3, 3], step0["poses"][..., :3, 3])
        go()

        records, diag = (
            [],
            {
                "forward": forward,
                "jax": {
                    k: ready[k] for k in ("loss0", "per_scale0", "photometric0", "smoothness0")
                },
            },
        )
        print(
            json.dumps(
                {
                    "round_trip": ready["round_trip"],
                    "noise_reproduction_max_abs": ready["noise_reproduction_max_abs"],
                    "forward": forward,
                }
            ),
            flush=True,
        )
        print(
            f"{'step':>4} {'loss_jax':>10} {'loss_torch':>10} {'|dloss|':>9} {'rel_l2':>9} "
            f"{'max_abs':>9}  worst tensor",
            flush=True,
        )
        for k in range(args.steps):
            msg = receive()
            on = k >= args.automask_warmup_steps
            batch = batches[k]
            colors, inputs, K = _torch_batch(batch, torch.float32)
            noise = _read_noise(noise_mm, shapes, torch.float32)
            t = time.perf_counter()
            loss_t, terms = dnet_torch.train_step(
                model, opt, colors, K, inputs, noise, on, return_terms=True
            )
            dt = time.perf_counter() - t
            if k == 0:
                diag.update(_step0_diag(model, terms, step0, ready, param_keys))
                jax_g = {
                    n: step0[f"loss_grad_{n}"] for n in [f"disp_{s}" for s in SCALES] + ["poses"]
                }
                t32 = loss_input_grads(batch, step0, noise, on, torch.float32, dnet_torch)
                t64 = None
                if args.f64:
                    n64 = _read_noise(noise_mm, shapes, torch.float64)
                    t64 = loss_input_grads(batch, step0, n64, on, torch.float64, dnet_torch)
                diag["loss_input_grads"] = compare_loss_input_grads(jax_g, t32, t64)
            jax_now = _jax_arrays(params_mm, manifest)
            peer_now = _peer_arrays(model, param_keys)
            rec = {
                "step": k + 1,
                "loss_jax": msg["loss"],
                "loss_torch": float(loss_t),
                "abs_dloss": abs(msg["loss"] - float(loss_t)),
                "per_scale_jax": msg["per_scale"],
                "per_scale_torch": [float(x) for x in terms["per_scale"]],
                "params": _distance(jax_now, peer_now, param_keys),
                "bn_running_mean": _distance(
                    jax_now,
                    _peer_arrays(model, stat_keys["running_mean"]),
                    stat_keys["running_mean"],
                )["rel_l2"],
                "bn_running_var": _distance(
                    jax_now, _peer_arrays(model, stat_keys["running_var"]), stat_keys["running_var"]
                )["rel_l2"],
                "step_s_jax": msg["step_s"],
                "step_s_torch": dt,
            }
            if model64 is not None:
                c64, i64, k64 = _torch_batch(batch, torch.float64)
                n64 = _read_noise(noise_mm, shapes, torch.float64)
                loss64, terms64 = dnet_torch.train_step(
                    model64, opt64, c64, k64, i64, n64, on, return_terms=True
                )
                if k == 0:
                    diag["f64"] = _step0_f64(model, model64, terms, terms64, step0, param_keys)
                    diag["f64"].update(
                        _forced_branch_grads(
                            init64, batch, n64, on, terms, model, param_keys, dnet_torch
                        )
                    )
                    del init64
                ref = _peer_arrays(model64, param_keys)
                d_t64 = _distance(peer_now, ref, param_keys)
                d_j64 = _distance(jax_now, ref, param_keys)
                rec["loss_f64"] = float(loss64)
                rec["torch_vs_f64"] = d_t64["rel_l2"]
                rec["jax_vs_f64"] = d_j64["rel_l2"]
                if k + 1 in (1, 10, 50):
                    rec["f64_detail"] = {"torch_vs_f64": d_t64, "jax_vs_f64": d_j64}
            rec["max_rss_mb_torch"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            rec["max_rss_mb_jax"] = msg["max_rss_mb"]
            if k == 0:
                step0.close()
                step0 = None
            records.append(rec)
            p = rec["params"]
            extra = (
                f"  f64: torch {rec['torch_vs_f64']:.2e} jax {rec['jax_vs_f64']:.2e}"
                if model64 is not None
                else ""
            )
            print(
                f"{k + 1:>4} {rec['loss_jax']:>10.6f} {rec['loss_torch']:>10.6f} "
                f"{rec['abs_dloss']:>9.2e} {p['rel_l2']:>9.2e} {p['max_abs']:>9.2e}  "
                f"{p['worst_tensor']} ({p['worst_tensor_rel_l2']:.1e}){extra}",
                flush=True,
            )
            go()
    finally:
        if child.poll() is None:
            try:
                child.stdin.close()
            except OSError:
                pass
            try:
                child.wait(timeout=60)
            except subprocess.TimeoutExpired:
                child.kill()

    parted = next((r["step"] for r in records if r["params"]["rel_l2"] > args.part_threshold), None)
    drift = {}
    if args.f64:
        for r in records:
            r["ratio_jax_over_torch_vs_f64"] = r["jax_vs_f64"] / max(r["torch_vs_f64"], 1e-30)
            r["ratio_jax_torch_over_torch_f64"] = r["params"]["rel_l2"] / max(
                r["torch_vs_f64"], 1e-30
            )
        beyond = [
            r["step"] for r in records if r["ratio_jax_over_torch_vs_f64"] > args.drift_factor
        ]
        torch_crossed = next(
            (r["step"] for r in records if r["torch_vs_f64"] > args.part_threshold), None
        )
        drift = {
            "drift_factor": args.drift_factor,
            "steps_beyond_drift": beyond,
            "first_step_beyond_drift": beyond[0] if beyond else None,
            "torch_vs_f64_first_step_beyond_threshold": torch_crossed,
            "ratio_jax_over_torch_vs_f64_max_from_step_2": max(
                (r["ratio_jax_over_torch_vs_f64"] for r in records[1:]), default=None
            ),
        }
    at = {
        str(s): {
            "loss_jax": records[s - 1]["loss_jax"],
            "loss_torch": records[s - 1]["loss_torch"],
            "abs_dloss": records[s - 1]["abs_dloss"],
            **records[s - 1]["params"],
            **(
                {
                    k: records[s - 1][k]
                    for k in (
                        "torch_vs_f64",
                        "jax_vs_f64",
                        "loss_f64",
                        "ratio_jax_over_torch_vs_f64",
                        "ratio_jax_torch_over_torch_f64",
                    )
                }
                if args.f64
                else {}
            ),
        }
        for s in (1, 10, 50)
        if s <= len(records)
    }
    summary = {
        "mode": "steps",
        "steps": args.steps,
        "height": args.height,
        "width": args.width,
        "batch_size": args.batch_size,
        "seed": args.seed,
        "lr": args.lr,
        "adam": {"betas": [0.9, 0.999], "eps": 1e-8},
        "automask_warmup_steps": args.automask_warmup_steps,
        "noise": args.noise,
        "part_threshold_rel_l2": args.part_threshold,
        "first_step_beyond_threshold": parted,
        **drift,
        "at_steps": at,
        "round_trip": ready["round_trip"],
        "noise_reproduction_max_abs": ready["noise_reproduction_max_abs"],
        "step0": diag,
        "jax": ready["jax"],
        "jax_device": ready["device"],
        "mesh_devices": ready["mesh_devices"],
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "wall_s": time.perf_counter() - t_start,
        "records": records,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=1))
    print(
        json.dumps(
            {
                "first_step_beyond_threshold": parted,
                "threshold_rel_l2": args.part_threshold,
                **drift,
                "at_steps": at,
            },
            indent=1,
        )
    )
    print(f"wrote {out}")
    return 0


def _step0_diag(model, terms, step0: dict, ready: dict, param_keys) -> dict:
    """Loss per scale, auto-mask agreement and gradient per tensor at step 0 (before any update)."""
    out = {
        "torch": {
            "per_scale0": [float(x) for x in terms["per_scale"]],
            "photometric0": [float(x) for x in terms["photometric"]],
            "smoothness0": [float(x) for x in terms["smoothness"]],
        }
    }
    mask_t = terms["automask_0"].permute(0, 2, 3, 1).numpy()
    out["automask_0_disagree_px"] = int(np.sum(mask_t != step0["automask_0"]))
    out["automask_0_px"] = int(mask_t.size)
    out["automask_0_share_kept_torch"] = float(mask_t.mean())
    out["photometric_rel"] = [
        abs(a - b) / abs(b) for a, b in zip(ready["photometric0"], out["torch"]["photometric0"])
    ]
    out["smoothness_rel"] = [
        abs(a - b) / abs(b) for a, b in zip(ready["smoothness0"], out["torch"]["smoothness0"])
    ]
    grads = _grads(model, param_keys)
    jg = {k: step0[f"grad/{k}"] for k in grads}
    per = sorted(((_rel(jg[k], grads[k]), k) for k in grads), reverse=True)
    out["grad"] = {
        **_distance(jg, grads, list(grads)),
        "worst5": [{"tensor": k, "rel_l2": r} for r, k in per[:5]],
        "median_tensor_rel_l2": float(np.median([r for r, _ in per])),
    }
    for net in ("depth", "pose"):
        sub = [k for k in grads if k.startswith(net)]
        out["grad"][f"{net}_rel_l2"] = _distance(jg, grads, sub)["rel_l2"]
    out["grad_no_grad_in_torch"] = [k for k in param_keys if k not in grads]
    return out


def torch_sum_ne(a, b) -> int:
    """Number of entries where two torch tensors differ."""
    return int((a != b).sum())


def _grads(model, keys) -> dict:
    return {
        k: p.grad.detach().double().numpy()
        for k, p in model.named_parameters()
        if k in keys and p.grad is not None
    }


def _step0_f64(model, model64, terms, terms64, step0: dict, param_keys) -> dict:
    """Step 0 against the float64 peer: how far each float32 trainer's auto-mask and gradients
    are from float64 arithmetic (the yardstick for float drift)."""
    m32 = terms["automask_0"].permute(0, 2, 3, 1).numpy()
    m64 = terms64["automask_0"].permute(0, 2, 3, 1).numpy()
    g32, g64 = _grads(model, param_keys), _grads(model64, param_keys)
    gj = {k: step0[f"grad/{k}"] for k in g64}
    keys = list(g64)
    per = [(k, _rel(gj[k], g64[k]), _rel(g32[k], g64[k])) for k in keys]
    per.sort(key=lambda x: x[1] / max(x[2], 1e-30), reverse=True)
    out = {
        "automask_0_disagree_px_torch_vs_f64": int(np.sum(m32 != m64)),
        "argmin_0_disagree_px_torch_vs_f64": int(
            torch_sum_ne(terms["index_0"], terms64["index_0"])
        ),
        "automask_0_disagree_px_jax_vs_f64": int(np.sum(step0["automask_0"] != m64)),
        "grad_rel_l2_torch_vs_f64": _distance(g32, g64, keys)["rel_l2"],
        "grad_rel_l2_jax_vs_f64": _distance(gj, g64, keys)["rel_l2"],
    }
    for net in ("depth", "pose"):
        sub = [k for k in keys if k.startswith(net)]
        out[f"grad_rel_l2_{net}_torch_vs_f64"] = _distance(g32, g64, sub)["rel_l2"]
        out[f"grad_rel_l2_{net}_jax_vs_f64"] = _distance(gj, g64, sub)["rel_l2"]
    out["grad_per_tensor"] = [
        {
            "tensor": k,
            "norm_f64": float(np.linalg.norm(g64[k])),
            "jax_vs_f64": a,
            "torch_vs_f64": b,
            "jax_vs_torch": _rel(gj[k], g32[k]),
        }
        for k, a, b in sorted(per)
    ]
    out["grad_tensors_jax_worse_than_torch"] = [
        {"tensor": k, "jax_vs_f64": a, "torch_vs_f64": b} for k, a, b in per[:5]
    ]
    out["grad_tensors_torch_worse_than_jax"] = [
        {"tensor": k, "jax_vs_f64": a, "torch_vs_f64": b} for k, a, b in per[::-1][:5]
    ]
    return out


def loss_input_grads(batch, step0, noise, on, dtype, dnet_torch) -> dict:
    """The peer loss's gradient with respect to its inputs, evaluated at dnet_jax's step-0
    disparities and poses: ``{"disp_s": (B,H,W,1), "poses": (B,2,4,4)}`` (NHWC, numpy)."""
    import torch

    colors, _, K = _torch_batch(batch, dtype)
    disps = {
        s: torch.from_numpy(step0[f"disp_{s}"]).permute(0, 3, 1, 2).to(dtype).requires_grad_()
        for s in SCALES
    }
    P = torch.from_numpy(step0["poses"]).to(dtype).requires_grad_()
    loss = dnet_torch.dnet_loss(
        disps, colors, {-1: P[:, 0], 1: P[:, 1]}, K, noise=noise, identity_on=on
    )
    loss.backward()
    out = {f"disp_{s}": disps[s].grad.permute(0, 2, 3, 1).double().numpy() for s in SCALES}
    out["poses"] = P.grad.double().numpy()
    return out


def compare_loss_input_grads(jax_g: dict, t32: dict, t64: dict | None) -> dict:
    """Relative L2 differences of the loss-input gradients, per input, for each pair."""
    out = {}
    for name, g32 in t32.items():
        row = {"jax_vs_torch": _rel(jax_g[name], g32)}
        if t64 is not None:
            row["jax_vs_f64"] = _rel(jax_g[name], t64[name])
            row["torch_vs_f64"] = _rel(g32, t64[name])
        out[name] = row
    return out


def _forced_branch_grads(model_init64, batch, noise64, on, terms32, model, param_keys, dnet_torch):
    """Gradients of a float64 copy of the initial peer that takes the float32 run's per-pixel
    minimum branch (``select``) at every scale, against the float32 gradients: what remains once
    the argmin flips at near-ties are taken out."""
    import torch

    colors, inputs, K = _torch_batch(batch, torch.float64)
    disps, poses = model_init64(colors, inputs)
    loss = dnet_torch.dnet_loss(
        disps, colors, poses, K, noise=noise64, identity_on=on, select=terms32["index"]
    )
    model_init64.zero_grad(set_to_none=True)
    loss.backward()
    g64, g32 = _grads(model_init64, param_keys), _grads(model, param_keys)
    keys = list(g64)
    out = {"grad_rel_l2_torch_vs_f64_same_branch": _distance(g32, g64, keys)["rel_l2"]}
    for net in ("depth", "pose"):
        sub = [k for k in keys if k.startswith(net)]
        out[f"grad_rel_l2_{net}_torch_vs_f64_same_branch"] = _distance(g32, g64, sub)["rel_l2"]
    return out


# ============================================================================ loader


def jax_loader(args) -> int:
    """The dnet_jax half of ``loader``: its samples for the chosen lines, plus raw frames."""
    from dnet_jax.config import DEFAULT_DATA_ROOT
    from dnet_jax.data import kitti, synthetic_kitti
    from dnet_jax.data.pipeline import apply_jitter, sample_jitter
    from experiments.datasets import triplets

    root = Path(args.data_path).expanduser() if args.data_path else DEFAULT_DATA_ROOT
    synthetic_kitti.ensure_dataset(root)
    ds = triplets(
        root,
        args.height,
        args.width,
        is_train=True,
        load_depth=False,
        resize_filter=args.resize_filter,
    )
    out, meta = {}, []
    for j, idx in enumerate(args.lines):
        jit = sample_jitter(np.random.default_rng([args.seed, idx]))
        flip = bool(j % 2)
        sample = ds.get(idx, flip=flip, jitter=jit)
        folder, frame, side = kitti.parse_split_line(ds.filenames[idx])
        for i, f in enumerate(FRAMES):
            out[f"raw_{j}_{i}"] = ds.load_raw(folder, frame + f, side)
        for s in SCALES:
            out[f"color_{j}_{s}"] = sample[f"color_{s}"]
            aug = (
                sample["color_aug"]
                if s == 0
                else np.stack([apply_jitter(c, jit) for c in sample[f"color_{s}"]])
            )
            out[f"aug_{j}_{s}"] = aug
        meta.append(
            {
                "index": idx,
                "line": ds.filenames[idx],
                "flip": flip,
                "order": list(jit.order),
                "brightness": jit.brightness,
                "contrast": jit.contrast,
                "saturation": jit.saturation,
                "hue": jit.hue,
            }
        )
    path = Path(args.workdir) / f"loader_{args.height}x{args.width}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, meta=json.dumps(meta), **out)
    _send({"path": str(path)})
    return 0


def _tv_jitter(img, p: dict, F):
    """torchvision's ColorJitter with fixed parameters: the four ops in ``p['order']``."""
    for op in p["order"]:
        if op == 0:
            img = F.adjust_brightness(img, p["brightness"])
        elif op == 1:
            img = F.adjust_contrast(img, p["contrast"])
        elif op == 2:
            img = F.adjust_saturation(img, p["saturation"])
        else:
            img = F.adjust_hue(img, p["hue"])
    return img


def reference_sample(raws: list, p: dict, height: int, width: int) -> dict:
    """The reference's colours for one sample: ``{('color'|'aug', s): (F, H_s, W_s, 3)}``.

    Each raw frame is flipped (if ``p['flip']``) as a PIL image, resized to scale 0 with Lanczos
    (``transforms.Resize``, PIL's antialiased filter), each further scale from the previous one;
    every scale is jittered with torchvision's functional ops on the PIL image, then
    ``to_tensor``.
    """
    import torchvision.transforms.functional as F
    from PIL import Image
    from torchvision import transforms

    out = {}
    lanczos = transforms.InterpolationMode.LANCZOS
    for raw in raws:
        first = Image.fromarray(raw)
        if p["flip"]:
            first = first.transpose(Image.FLIP_LEFT_RIGHT)
        img = first
        for s in SCALES:
            size = (height // 2**s, width // 2**s)
            img = transforms.Resize(size, interpolation=lanczos)(img)
            out.setdefault(("color", s), []).append(F.to_tensor(img).permute(1, 2, 0).numpy())
            out.setdefault(("aug", s), []).append(
                F.to_tensor(_tv_jitter(img, p, F)).permute(1, 2, 0).numpy()
            )
            direct = transforms.Resize(size, interpolation=lanczos)(first)
            out.setdefault(("lanczos_from_raw", s), []).append(
                F.to_tensor(direct).permute(1, 2, 0).numpy()
            )
    return {k: np.stack(v) for k, v in out.items()}


KINDS = ("color", "aug", "jitter_only", "filter_only", "chain_only", "pil_jitter")
LABELS = (
    "unaugmented",
    "augmented",
    "jitter alone",
    "vs lanczos from raw",
    "lanczos chain",
    "PIL vs float jitter",
)


def run_loader(args) -> int:
    """The ``loader`` mode (see the module docstring). Rows, per scale s, in 1/255 units:

    * unaugmented: dnet_jax's ``color_s`` vs the reference's Lanczos chain;
    * augmented: dnet_jax's jitter (``color_aug`` at s = 0; ``apply_jitter`` of ``color_s``
      for s > 0, which its loader does not make) vs torchvision's jitter of the PIL chain;
    * jitter alone: ``apply_jitter`` vs torchvision's functional ops on the same float image;
    * vs lanczos from raw: dnet_jax's ``color_s`` vs Lanczos straight from the raw frame;
    * lanczos chain: Lanczos from the raw frame vs the chain (what the chaining alone changes);
    * PIL vs float jitter: torchvision's jitter of the reference's PIL image vs the same ops on
      its float tensor (the PIL path's uint8 rounding, integer contrast mean and hue steps).
    """
    import torch
    import torchvision.transforms.functional as F

    torch.set_num_threads(args.threads)
    env = dict(os.environ, PYTHONPATH=str(REPO), **SINGLE_THREAD_ENV)
    results = {}
    for height, width in args.sizes:
        cmd = [
            args.jax_python,
            "-m",
            JAX_SIDE,
            "jax-loader",
            "--workdir",
            args.workdir,
            "--height",
            str(height),
            "--width",
            str(width),
            "--seed",
            str(args.seed),
            "--resize_filter",
            args.resize_filter,
            "--lines",
            *[str(i) for i in args.lines],
        ]
        if args.data_path:
            cmd += ["--data_path", args.data_path]
        res = subprocess.run(
            cmd, check=False, capture_output=True, text=True, env=env, cwd=str(REPO)
        )
        line = next((x for x in res.stdout.splitlines() if x.startswith(PROTOCOL)), None)
        if res.returncode or line is None:
            sys.stderr.write(res.stderr)
            raise RuntimeError(f"jax-loader failed (exit {res.returncode})")
        z = np.load(json.loads(line[len(PROTOCOL) :])["path"])
        meta = json.loads(str(z["meta"]))
        acc = {(kind, s): [] for kind in KINDS for s in SCALES}
        per_line = []
        for j, p in enumerate(meta):
            raws = [z[f"raw_{j}_{i}"] for i in range(len(FRAMES))]
            ref = reference_sample(raws, p, height, width)
            line_res = {"line": p["line"], "flip": p["flip"]}
            for s in SCALES:
                mine = z[f"color_{j}_{s}"]
                d_col = (mine - ref[("color", s)]) * 255
                d_aug = (z[f"aug_{j}_{s}"] - ref[("aug", s)]) * 255
                tv = np.stack(
                    [
                        _tv_jitter(torch.from_numpy(c).permute(2, 0, 1), p, F)
                        .permute(1, 2, 0)
                        .numpy()
                        for c in mine
                    ]
                )
                d_jit = (z[f"aug_{j}_{s}"] - tv) * 255
                d_filter = (mine - ref[("lanczos_from_raw", s)]) * 255
                d_chain = (ref[("lanczos_from_raw", s)] - ref[("color", s)]) * 255
                tv_ref = np.stack(
                    [
                        _tv_jitter(torch.from_numpy(c).permute(2, 0, 1), p, F)
                        .permute(1, 2, 0)
                        .numpy()
                        for c in ref[("color", s)]
                    ]
                )
                d_pil = (ref[("aug", s)] - tv_ref) * 255
                for kind, d in zip(KINDS, (d_col, d_aug, d_jit, d_filter, d_chain, d_pil)):
                    acc[(kind, s)].append(d)
                line_res[f"scale_{s}"] = {
                    "color_mean": float(np.abs(d_col).mean()),
                    "aug_mean": float(np.abs(d_aug).mean()),
                }
            per_line.append(line_res)
        table = {}
        for (kind, s), ds in acc.items():
            signed = np.concatenate([x.ravel() for x in ds])
            d = np.abs(signed)
            table.setdefault(kind, {})[f"scale_{s}"] = {
                "mean": float(d.mean()),
                "max": float(d.max()),
                "p99": float(np.quantile(d, 0.99)),
                "mean_signed": float(signed.mean()),
            }
        key = f"{height}x{width}"
        results[key] = {"per_scale": table, "lines": per_line, "jitter": meta}
        print(
            f"{key}, dnet_jax --resize_filter {args.resize_filter} (1/255 units; "
            f"{len(meta)} lines x 3 frames; mean / p99 / max)"
        )
        for kind, label in zip(KINDS, LABELS):
            row = "  ".join(
                f"s{s} {table[kind][f'scale_{s}']['mean']:.3f} / "
                f"{table[kind][f'scale_{s}']['p99']:.1f} / "
                f"{table[kind][f'scale_{s}']['max']:.1f}"
                for s in SCALES
            )
            print(f"  {label:<19} {row}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "mode": "loader",
                "seed": args.seed,
                "lines": args.lines,
                "resize_filter": args.resize_filter,
                "results": results,
            },
            indent=1,
        )
    )
    print(f"wrote {out}")
    return 0


# ============================================================================ CLI


def _size(text: str) -> tuple[int, int]:
    h, w = text.lower().split("x")
    return int(h), int(w)


def parser() -> argparse.ArgumentParser:
    """Command-line flags of every mode."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="mode", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--workdir",
        default="/tmp/dnet_harness",
        help="exchange folder (batches.npz, initial weights, per-step files)",
    )
    common.add_argument(
        "--data_path",
        default="",
        help="synthetic set root (default dnet_jax.config.DEFAULT_DATA_ROOT)",
    )
    common.add_argument("--seed", type=int, default=0)
    common.add_argument(
        "--resize_filter",
        choices=("area", "lanczos"),
        default="area",
        help="loader mode: dnet_jax's resize filter (lanczos is the reference's)",
    )
    step_flags = argparse.ArgumentParser(add_help=False)
    step_flags.add_argument("--steps", type=int, default=50)
    step_flags.add_argument("--height", type=int, default=64)
    step_flags.add_argument("--width", type=int, default=192)
    step_flags.add_argument("--batch_size", type=int, default=4)
    step_flags.add_argument("--lr", type=float, default=1e-4)
    step_flags.add_argument(
        "--automask_warmup_steps",
        type=int,
        default=0,
        help="dnet_jax's auto-mask warm-up, mirrored in the peer (default 0)",
    )
    step_flags.add_argument(
        "--noise",
        choices=("jax", "zero"),
        default="jax",
        help="auto-mask noise: dnet_jax's draw handed to both, or none",
    )
    p = sub.add_parser("steps", parents=[common, step_flags], help="train both, step by step")
    p.add_argument("--jax_python", default=default_jax_python())
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--f64", action="store_true", help="also train a float64 copy of the peer")
    p.add_argument(
        "--part_threshold",
        type=float,
        default=1e-3,
        help="relative L2 parameter distance counted as parting",
    )
    p.add_argument(
        "--drift_factor",
        type=float,
        default=2.0,
        help="with --f64: parting when dnet_jax is this many times further from the "
        "float64 peer than the float32 peer is",
    )
    p.add_argument("--out", default=str(HERE / "results" / "steps.json"))
    sub.add_parser("jax-steps", parents=[common, step_flags])
    p = sub.add_parser("loader", parents=[common], help="compare the loaders")
    p.add_argument("--jax_python", default=default_jax_python())
    p.add_argument("--threads", type=int, default=1)
    p.add_argument(
        "--lines",
        type=int,
        nargs="+",
        default=[0, 150, 300, 450],
        help="indices into the synthetic train split",
    )
    p.add_argument(
        "--sizes", type=_size, nargs="+", default=[(64, 192), (192, 640)], help="HxW of scale 0"
    )
    p.add_argument("--out", default=str(HERE / "results" / "loader.json"))
    p = sub.add_parser("jax-loader", parents=[common])
    p.add_argument("--height", type=int, default=64)
    p.add_argument("--width", type=int, default=192)
    p.add_argument("--lines", type=int, nargs="+", default=[0])
    return ap


def main(argv=None) -> int:
    """Dispatch to the mode named on the command line."""
    args = parser().parse_args(argv)
    return {
        "steps": run_steps,
        "jax-steps": jax_steps,
        "loader": run_loader,
        "jax-loader": jax_loader,
    }[args.mode](args)


if __name__ == "__main__":
    sys.exit(main())
