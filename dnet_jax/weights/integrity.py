"""Read-back check of an orbax (OCDBT) checkpoint item before orbax restores it.

Orbax restores the arrays of an item with many concurrent tensorstore reads inside its own event
loop. When one read fails (a truncated or corrupt data file) orbax raises and closes that loop,
while the reads it abandoned are still running; their completion callbacks then print
``RuntimeError: Event loop is closed`` tracebacks from tensorstore's threads, racing the one-line
error the command lines print. Reading every stored value once, synchronously and in order, finds
the same damage first, so a damaged checkpoint never reaches orbax.

Cost: one extra sequential read of the item (a ResNet-18 DepthNet is about 60 MB: well under a
second from the page cache).
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["verify_readable"]

MANIFEST = "manifest.ocdbt"


def verify_readable(item_dir: str | Path) -> None:
    """Raise ``ValueError("<item_dir>: ... (truncated or corrupt?)")`` unless every key of the OCDBT
    database rooted at ``item_dir`` reads back whole. Items not stored as OCDBT (no
    ``manifest.ocdbt``) are left to orbax."""
    import tensorstore as ts  # orbax's storage layer: loaded only when a checkpoint is checked

    item_dir = Path(item_dir).absolute()
    if not (item_dir / MANIFEST).is_file():
        return
    key = None
    try:
        kv = ts.KvStore.open({"driver": "ocdbt", "base": f"file://{item_dir}/"}).result()
        for key in kv.list().result():
            kv.read(key).result()
    except Exception as e:  # noqa: BLE001 - tensorstore raises ValueError/bare Exception on bad data
        what = f"value {key.decode(errors='replace')!r}" if key is not None else "its index"
        detail = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(
            f"{item_dir}: cannot read {what} (truncated or corrupt?): {detail}"
        ) from None
