"""The jam's vehicles under a static-world loss: their motion, and the depth a model gives them.

    python -m experiments.jam_motion [--load_weights_folder W | --ext_disp_to_eval D.npy |
        --exact] [--data_path DIR] [--eval_split synthetic] [--out_dir DIR]

Monodepth2's photometric loss assumes a static world. A vehicle whose rear is at true depth D
in the target frame t and at D + b in a source frame s, while the camera moves by a along its
optical axis, moves in the image as a static point at depth D' would, with
(D' − a) / D' = (D + b) / D, i.e.

    D' / D = −a / b      (b < 0: the gap closes; D' > D when it closes slower than the camera
                          drives, D' < D when faster, which traffic that never reverses cannot)

and b ≥ 0 (the gap opening) has no static explanation but a far one. Per frame of the split's
drives that have a jam (the truck and the van of ``scene.dynamic_boxes``, from the truth's
instance ids), over the vehicles' pixels: their cover of the frame, D (the median truth
depth), the model's depth there in metres (``1 / disp`` times the drive's scale: the median over
the drive of the per-frame ground-truth ratio median(D*) / median(D)), its ratio to D, and
D' / D for s = t − 1 and t + 1 (a from the truth poses, b from D at s). On exact depth
(``--exact``) the model's ratio is 1 on every frame.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from dnet_jax.data import synthetic_kitti
from dnet_jax.evaluation.disparity import load_ext_disps
from dnet_jax.evaluation.split import EvalSplit
from experiments import dgc_gap as GAP
from experiments import paper_eval as PE

NAME = "jam_motion"
MIN_PIXELS = 20  # a vehicle covering fewer pixels of a frame is not measured there


def static_equivalent(a: float, b: float) -> float:
    """D' / D = −a / b for a camera displacement ``a`` and a gap change ``b`` (inf if b = 0)."""
    return float("inf") if b == 0 else -a / b


def drive_records(split: EvalSplit, disps: list[np.ndarray], idx: list[int]) -> list[dict]:
    """The records of one drive's frames ``idx`` (indices into ``split.frames``, in order)."""
    folder = split.frames[idx[0]][0]
    info = synthetic_kitti.load_drive_info(split.root, folder)
    ids = synthetic_kitti.moving_instance_ids(info)
    if not ids:
        return []
    truth = [synthetic_kitti.load_truth(split.root, *split.frames[i]) for i in idx]
    depth = []
    for i, t in zip(idx, truth):
        h, w = t["depth"].shape
        depth.append(1.0 / cv2.resize(np.asarray(disps[i], np.float32), (w, h)))
    ratios = []
    for t, d in zip(truth, depth):
        ok = t["depth"] > 0
        ratios.append(np.median(t["depth"][ok]) / np.median(d[ok]))
    scale = float(np.median(ratios))
    on = [np.isin(t["instance"], ids) for t in truth]
    gap = [
        float(np.median(t["depth"][m])) if m.sum() >= MIN_PIXELS else None
        for t, m in zip(truth, on)
    ]
    cam_z = [float(t["pose"][2, 3]) for t in truth]
    out = []
    for k, (t, d, m) in enumerate(zip(truth, depth, on)):
        if gap[k] is None:
            continue
        pred = float(np.median(d[m])) * scale
        rec = dict(
            drive=folder,
            frame=int(split.frames[idx[k]][1]),
            cover=float(m.mean()),
            road_ratio=float(t["ground"].mean()),
            depth_true=gap[k],
            depth_pred=pred,
            pred_over_true=pred / gap[k],
            frame_scale_over_drive=float(ratios[k] / scale),
        )
        for name, s in (("prev", k - 1), ("next", k + 1)):
            ok = 0 <= s < len(idx) and gap[s] is not None
            a, b = (cam_z[s] - cam_z[k], gap[s] - gap[k]) if ok else (0.0, 0.0)
            rec[f"static_equivalent_{name}"] = static_equivalent(a, b) if ok else None
        out.append(rec)
    return out


def build_parser():
    p = PE.script_parser(NAME, __doc__.splitlines()[0])
    PE.add_model_args(p)
    p.add_argument("--exact", action="store_true", help="the truth's own depth (D* / 40)")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    split_args = PE.Split.from_args(args)
    if not split_args.is_synthetic:
        raise PE.ExperimentError(f"--eval_split {args.eval_split}: needs the synthetic set's truth")
    split = EvalSplit.open(args.eval_split, args.data_path, args.splits_dir, log=print)
    if args.exact:
        disps, source = GAP.exact_disparities(split), "exact depth"
    else:
        model = PE.dnet_model(args)
        disps, source = (
            list(load_ext_disps(PE.predict(split_args, model, args.out_dir))),
            model.source,
        )
    drives: dict[str, list[int]] = {}
    for i, (folder, _) in enumerate(split.frames):
        drives.setdefault(folder, []).append(i)
    records = [r for idx in drives.values() for r in drive_records(split, disps, idx)]
    print(f"{source} on {args.eval_split}: {len(records)} frames with a jam vehicle in view")
    print("drive frame cover road   D (m)  model (m)  model/D  D'/D prev  D'/D next")
    fmt = lambda v: "     -" if v is None else f"{v:6.2f}"  # noqa: E731
    for r in records:
        if r["cover"] >= 0.02:
            print(
                f"{r['drive'][-9:-5]} {r['frame']:5d} {r['cover']:5.2f} {r['road_ratio']:5.3f} "
                f"{r['depth_true']:6.2f} {r['depth_pred']:9.2f} {r['pred_over_true']:8.2f} "
                f"{fmt(r['static_equivalent_prev'])}    {fmt(r['static_equivalent_next'])}"
            )
    path = PE.write_json(
        Path(args.out_dir) / f"{NAME}.json",
        {"script": NAME, "data": split_args.describe(), "model": source, "per_frame": records},
    )
    print(f"-> Wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(PE.run_script(main))
