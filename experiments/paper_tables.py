"""The numbers DNet (Xue et al., IROS 2020) reports, and a side-by-side text table to print ours beside them.

All paper values are on the KITTI Eigen split (697 images), copied from the paper's tables:
``ABSOLUTE`` (Table "Quantitative results", with Monodepth2 for reference), ``ABLATION`` (Table
"Ablation study", GT scaling), ``OBJECT`` (object-level ablation, GT scaling), ``DGC_BETTER``
(fraction of frames where DGC beats GT scaling), ``SPEED_MS`` (RTX 2080 Ti) and the 1.03 %
ground-ratio threshold of the robustness figure.
"""

from __future__ import annotations

from typing import Mapping, Sequence

METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
HEADERS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "d<1.25", "d<1.25^2", "d<1.25^3")

ABSOLUTE = {
    ("Monodepth2", "GT"): (0.115, 0.903, 4.863, 0.193, 0.877, 0.959, 0.981),
    ("DNet", "GT"): (0.113, 0.864, 4.812, 0.191, 0.877, 0.960, 0.981),
    ("DNet", "DGC"): (0.118, 0.925, 4.918, 0.199, 0.862, 0.953, 0.979),
}
ABLATION = {
    "baseline": (0.117, 0.894, 4.899, 0.195, 0.871, 0.958, 0.981),
    "dcp": (0.113, 0.864, 4.812, 0.191, 0.877, 0.960, 0.981),
}
OBJECT = {
    "baseline": (0.227, 3.680, 8.430, 0.327, 0.690, 0.857, 0.924),
    "dcp": (0.202, 2.817, 7.941, 0.310, 0.725, 0.875, 0.932),
}
DGC_BETTER = {"abs_rel": 0.452, "sq_rel": 0.385, "rmse": 0.393, "rmse_log": 0.317}
SPEED_MS = {"inference": 50.0, "dgc": 4.1}
SPEED_HARDWARE = "NVIDIA RTX 2080 Ti, Intel Xeon 8163"
GROUND_RATIO_THRESHOLD = 0.0103
PAPER_DATA = "KITTI Eigen split, 697 frames"


def as_dict(values: Sequence[float]) -> dict[str, float]:
    """A 7-tuple in ``METRICS`` order -> {name: value}."""
    return dict(zip(METRICS, values))


def format_table(
    rows: Sequence[tuple[str, Mapping[str, float] | Sequence[float]]],
    columns: Sequence[str] = METRICS,
    headers: Sequence[str] | None = None,
) -> str:
    """Rows ``(label, metrics)`` as aligned text; a metric missing or None prints ``-``."""
    headers = list(headers or [HEADERS[METRICS.index(c)] if c in METRICS else c for c in columns])
    width = max([len(r[0]) for r in rows] + [6])
    lines = [" " * width + " | " + " | ".join(f"{h:>9}" for h in headers)]
    for label, vals in rows:
        if not isinstance(vals, Mapping):
            vals = as_dict(vals)
        cells = []
        for c in columns:
            v = vals.get(c)
            cells.append(f"{'-':>9}" if v is None else f"{v:9.3f}")
        lines.append(f"{label:<{width}} | " + " | ".join(cells))
    return "\n".join(lines)
