"""Weights loaded for a command line: every failure one line naming the file.

``load_weights_checked(path)`` is :func:`dnet_jax.weights.store.load_weights` whose errors (a
missing folder, a truncated or corrupt checkpoint, another architecture) become one
``WeightsLoadError`` line naming ``path`` and the flag it came from; the training, evaluation,
inference and export commands all load through it.
"""

from __future__ import annotations

import sys
from pathlib import Path

from dnet_jax.weights.store import load_weights


class WeightsLoadError(ValueError):
    """Weights that cannot be loaded (truncated, corrupt, another architecture); one line naming them."""


def first_line(exc: BaseException) -> str:
    """``Type: first line`` of an exception (orbax / tensorstore messages run to pages)."""
    text = str(exc).strip()
    text = text.splitlines()[0] if text else ""
    for tail in (" See full TensorStore details", " [tensorstore_spec="):  # pages of JSON spec
        text = text.split(tail)[0]
    return f"{type(exc).__name__}: {text}".rstrip(": ")


def _drop_abandoned_read_errors(unraisable) -> None:
    exc = unraisable.exc_value
    if isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed":
        return
    _previous_unraisablehook(unraisable)


_previous_unraisablehook = sys.unraisablehook


def silence_abandoned_reads() -> None:
    """After a restore failed, tensorstore still completes the reads orbax abandoned; their
    callbacks find orbax's event loop closed and print ``RuntimeError: Event loop is closed``
    tracebacks (through ``sys.unraisablehook``) after the one-line error. Drop exactly those."""
    if sys.unraisablehook is not _drop_abandoned_read_errors:
        global _previous_unraisablehook
        _previous_unraisablehook = sys.unraisablehook
        sys.unraisablehook = _drop_abandoned_read_errors


def load_weights_checked(path, *args, flag: str = "--load_weights_folder", **kwargs) -> dict:
    """``weights.load_weights`` whose every failure is a one-line ``WeightsLoadError`` naming
    ``path`` (``FileNotFoundError`` stays itself): what the command lines call."""
    try:
        return load_weights(path, *args, **kwargs)
    except FileNotFoundError as e:
        raise FileNotFoundError(first_line(e).split(": ", 1)[-1]) from None
    except Exception as e:  # noqa: BLE001 - tensorstore raises bare Exception on corrupt data
        silence_abandoned_reads()
        msg = first_line(e)
        p = Path(path).expanduser()
        names = {str(path), str(p), str(p.absolute()), str(p.resolve())}
        if isinstance(e, ValueError) and any(n in msg for n in names):
            msg = msg.split(": ", 1)[-1]  # already names the checkpoint (e.g. another architecture)
        else:
            msg = f"{flag} {path}: cannot read the checkpoint (truncated or corrupt?): {msg}"
        raise WeightsLoadError(msg) from None
