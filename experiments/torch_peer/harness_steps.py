"""The torch side of the harness's ``steps`` mode (see ``experiments.torch_peer.harness``):
``run_steps`` starts the dnet_jax half, trains the peer (and with ``--f64`` its float64 copy)
on the same batches and noise, and records the step-0 diagnostics, the gradients and the
parameter distances step by step.
"""

from __future__ import annotations

import copy
import json
import os
import platform
import resource
import subprocess
import time
from pathlib import Path

import numpy as np

from experiments.torch_peer.harness import (
    FRAMES,
    JAX_SIDE,
    PROTOCOL,
    REPO,
    SCALES,
    SINGLE_THREAD_ENV,
    BatchFile,
)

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
    """The ``steps`` mode (see ``harness``'s docstring)."""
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
