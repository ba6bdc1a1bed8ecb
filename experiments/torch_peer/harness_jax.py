"""The dnet_jax halves of the differential harness (modes ``jax-steps`` and ``jax-loader`` of
``experiments.torch_peer.harness``, run under the jax interpreter): the flax -> torch weight
mapping and its round-trip check, the batches, the auto-mask noise, dnet_jax's production step
and its loader samples. jax and dnet_jax are imported inside the functions only.
"""

from __future__ import annotations

import gc
import json
import resource
import time
from pathlib import Path

import numpy as np

from experiments.torch_peer.harness import FRAMES, SCALES, BatchFile, _send, _wait_go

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
    """The dnet_jax half of ``steps`` (see ``harness``'s docstring); talks over stdin/stdout."""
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


# ============================================================================ jax side: loader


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
