"""Exact selection without sorting: the lower median and weighted quantiles by radix selection.

Per frame (batched over a leading axis), the smallest key ``x`` with ``Σ_{key <= x} w > target``
is found in two counting passes over the float32 bit patterns, each a 16-bit scatter-add
histogram: the high halves, then the low halves of the keys in the crossing bin (docs/dgc.md).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import lax

_RADIX_BITS = 16
_RADIX_BINS = 1 << _RADIX_BITS
_SIGN = np.uint32(0x80000000)


def order_key(x):
    """float32 -> uint32 with the same order (−0 just below +0): flip all bits of negatives,
    set the sign bit of non-negatives."""
    bits = lax.bitcast_convert_type(x.astype(jnp.float32), jnp.uint32)
    return jnp.where(bits >= _SIGN, ~bits, bits | _SIGN)


def from_order_key(key):
    """The inverse of ``order_key``: uint32 -> float32."""
    bits = jnp.where(key >= _SIGN, key & np.uint32(0x7FFFFFFF), ~key)
    return lax.bitcast_convert_type(bits, jnp.float32)


def lower_median_rank(n):
    """The 0-based rank ``(n − 1) // 2`` of the lower median among n values (0 for n = 0)."""
    return jnp.maximum(n - 1, 0) // 2


def _pick(a, i):
    """``a[b, i[b]]`` for a (B, n, …) and i (B,)."""
    return jnp.take_along_axis(a, i.reshape((-1,) + (1,) * (a.ndim - 1)), axis=1)[:, 0]


def _crossing(hist, target):
    """Per frame, the first bin whose inclusive cumulative weight exceeds ``target``.

    hist (B, 65536), target (B,). Two levels (256 rows × 256) keep every cumulative sum short
    (XLA's CPU cumsum of 65536 entries alone costs ~0.5 ms).
    Returns ``(bin (B,), weight strictly before that bin (B,))``.
    """
    b = hist.shape[0]
    rows = hist.reshape(b, 256, _RADIX_BINS // 256)
    row_tot = jnp.sum(rows, axis=2)
    row_cum = lax.associative_scan(jnp.add, row_tot, axis=1)
    r = jnp.minimum(jnp.sum(row_cum <= target[:, None], axis=1), 255)
    before_r = _pick(row_cum - row_tot, r)
    row = _pick(rows, r)
    col_cum = lax.associative_scan(jnp.add, row, axis=1) + before_r[:, None]
    c = jnp.minimum(jnp.sum(col_cum <= target[:, None], axis=1), rows.shape[2] - 1)
    return r * rows.shape[2] + c, _pick(col_cum - row, c)


def _histogram(chunks, digit, weighted, b):
    """(B, 65536) Σ weight per 16-bit digit over the valid entries of the chunks
    ``(key (B, …), valid (B, …), weight (B, …) | None)``. One flat scatter-add per chunk with
    frame offsets (a vmapped scatter would build (N, 2) index arrays)."""
    offset = (jnp.arange(b, dtype=jnp.int32) * _RADIX_BINS)[:, None]
    if not weighted:
        hist = jnp.zeros(b * _RADIX_BINS, jnp.int32)
        for key, valid, _ in chunks:
            idx = digit(key.reshape(b, -1)).astype(jnp.int32) + offset
            idx = jnp.where(valid.reshape(b, -1), idx, b * _RADIX_BINS)
            hist = hist.at[idx.ravel()].add(1, mode="drop")
    else:
        hist = jnp.zeros(b * _RADIX_BINS, jnp.float32)
        for key, valid, w in chunks:
            idx = digit(key.reshape(b, -1)).astype(jnp.int32) + offset
            upd = jnp.where(valid, w, 0.0).reshape(b, -1)
            hist = hist.at[idx.ravel()].add(upd.ravel(), mode="drop")
    return hist.reshape(b, _RADIX_BINS)


def select_key(chunks, target_of_total, weighted=False):
    """Per frame, the smallest key ``x`` with ``Σ_{valid, key <= x} weight > target``.

    chunks: ``[(key uint32 (B, …), valid bool (B, …), weight (B, …) | None), …]``; the weight is
    1 unless ``weighted``; ``target = target_of_total(Σ weight)``.
    Returns ``(key (B,), total weight (B,))``.
    """
    b = chunks[0][0].shape[0]

    def hi(k):
        return k >> _RADIX_BITS

    def lo(k):
        return k & np.uint32(_RADIX_BINS - 1)

    hist1 = _histogram(chunks, hi, weighted, b)
    total = jnp.sum(hist1, axis=1)
    target = target_of_total(total)
    b1, before1 = _crossing(hist1, target)
    b1u = b1.astype(jnp.uint32)
    in_b1 = [(k, v & (hi(k) == b1u.reshape((b,) + (1,) * (k.ndim - 1))), w) for k, v, w in chunks]
    b2, _ = _crossing(_histogram(in_b1, lo, weighted, b), target - before1)
    return (b1u << _RADIX_BITS) | b2.astype(jnp.uint32), total


def masked_lower_median(values, mask):
    """Exact lower median of ``values[mask]`` over the last axis (torch.median's convention):
    the element of 0-based rank ``(n − 1) // 2`` among the n selected values, found by two
    counting passes (radix selection), not by sorting.

    Args:
      values: (..., N) float32; mask: (..., N) bool.
    Returns:
      ``(median (...), n (...))``; median is 0.0 where n == 0.
    """
    values, mask = jnp.asarray(values), jnp.asarray(mask)
    lead = values.shape[:-1]
    flat = values.reshape(-1, values.shape[-1])
    key, n = select_key(
        [(order_key(flat), mask.reshape(-1, mask.shape[-1]), None)], lower_median_rank
    )
    med = jnp.where(n > 0, from_order_key(key), 0.0)
    return med.reshape(lead).astype(values.dtype), n.reshape(lead)


def weighted_quantile(values, weights, q):
    """Weighted ``q``-quantile over the last axis: the smallest value v with
    ``Σ_{x <= v} w > q · Σ w`` (w >= 0), by the same two radix passes (no sort).

    values, weights: (..., N); q: scalar in [0, 1). Returns (...); 0.0 where Σ w == 0.
    """
    values = jnp.asarray(values)
    lead = values.shape[:-1]
    values = values.reshape(-1, values.shape[-1])
    weights = jnp.asarray(weights, jnp.float32).reshape(values.shape)
    key, total = select_key(
        [(order_key(values), weights > 0, weights)], lambda t: q * t, weighted=True
    )
    return jnp.where(total > 0, from_order_key(key), 0.0).reshape(lead)
