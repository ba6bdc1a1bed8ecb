"""The networks' input size rule: H and W positive multiples of 32 (the encoder halves the image
five times, and the decoder's skips must line up)."""

from __future__ import annotations

SIZE_MULTIPLE = 32


def size_error(name: str, value: int) -> str | None:
    """``"<name> <value> is not a positive multiple of 32 (nearest: lo or hi)"``, or None if valid."""
    if value > 0 and value % SIZE_MULTIPLE == 0:
        return None
    lo = max(SIZE_MULTIPLE, value // SIZE_MULTIPLE * SIZE_MULTIPLE)
    near = f"{lo} or {lo + SIZE_MULTIPLE}" if lo < value else f"{lo}"
    return f"{name} {value} is not a positive multiple of {SIZE_MULTIPLE} (nearest: {near})"


def check_size(height: int, width: int) -> None:
    """Raise ValueError naming the nearest valid sizes when H or W is not a multiple of 32."""
    msg = "; ".join(m for n, v in (("height", height), ("width", width)) if (m := size_error(n, v)))
    if msg:
        raise ValueError(f"image size {height}x{width}: {msg}")
