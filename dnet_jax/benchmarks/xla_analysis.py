"""What XLA says of a compiled executable: its flop count, its memory and a census of its HLO ops."""

from __future__ import annotations

import re

HLO_OPS = (
    "transpose",
    "pad",
    "concatenate",
    "copy",
    "reverse",
    "slice",
    "dynamic-slice",
    "dynamic-update-slice",
    "gather",
    "scatter",
    "sort",
    "convolution",
    "dot",
    "fusion",
)
MEMORY_FIELDS = (
    "argument_size_in_bytes",
    "output_size_in_bytes",
    "alias_size_in_bytes",
    "temp_size_in_bytes",
    "generated_code_size_in_bytes",
)


def flops_of(compiled) -> float:
    """XLA's cost-analysis flop count of a compiled executable (nan when unavailable)."""
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else {}
    return float((cost or {}).get("flops", float("nan")))


def mib(n_bytes: float) -> float:
    """``n_bytes`` in MiB, to 2 decimals."""
    return round(n_bytes / 2**20, 2)


def memory_of(compiled) -> dict:
    """``compiled.memory_analysis()`` in MiB.

    ``buffers_mib`` = arguments + outputs − aliased (donated) + temporaries: every buffer the
    executable holds at once in the worst case. ``xla_peak_mib`` is XLA's own ``peak_memory``
    (on CPU it reports only the arguments). ``peak_mib`` is the larger of the two.
    """
    m = compiled.memory_analysis()
    if m is None:
        return {}
    out = {f.replace("_size_in_bytes", "_mib"): mib(getattr(m, f, 0)) for f in MEMORY_FIELDS}
    buffers = (
        m.argument_size_in_bytes
        + m.output_size_in_bytes
        - m.alias_size_in_bytes
        + m.temp_size_in_bytes
    )
    xla_peak = getattr(m, "peak_memory_in_bytes", 0) or 0
    out.update(
        buffers_mib=mib(buffers), xla_peak_mib=mib(xla_peak), peak_mib=mib(max(buffers, xla_peak))
    )
    return out


def hlo_census(text: str) -> dict:
    """Counts of the ops in ``HLO_OPS`` in an HLO module's text.

    ``total`` counts every instruction; ``unfused`` only those outside fused computations (each
    one its own kernel: a standalone transpose / pad / concatenate / copy is a full pass over
    memory, while inside a loop fusion it is folded into the consumer's indexing).
    """
    total = {op: 0 for op in HLO_OPS}
    unfused = {op: 0 for op in HLO_OPS}
    pat = re.compile(
        r"=\s+[^=]*?\s("
        + "|".join(re.escape(o) for o in sorted(HLO_OPS, key=len, reverse=True))
        + r")\("
    )
    fused = False
    for line in text.splitlines():
        if line and not line[0].isspace() and line.rstrip().endswith("{"):
            name = line.split()[1] if line.startswith("ENTRY") else line.split()[0]
            fused = "fused" in name or "fusion" in name.split(".")[0]
            continue
        m = pat.search(line)
        if m:
            total[m.group(1)] += 1
            if not fused:
                unfused[m.group(1)] += 1
    return {
        "total": {k: v for k, v in total.items() if v},
        "unfused": {k: v for k, v in unfused.items() if v},
    }
