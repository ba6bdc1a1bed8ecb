"""The one way a command declares its flags, and the plumbing every entry point shares.

A command's flags are the fields of one frozen dataclass, each declared by :func:`flag` (default,
help, choices, range); :func:`parser_from_dataclass` builds its parser (usage errors one line,
exit 2), :func:`check_ranges` checks every declared range, and :func:`run_or_exit_2` turns a
runtime error into one line (exit 2). ``None`` is the one meaning of "not given"."""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Callable
from typing import Any


def help_text(text: str) -> str:
    """``text`` for argparse's ``help=``, which %-formats it: a literal % is written %%."""
    return text.replace("%", "%%")


class OneLineParser(argparse.ArgumentParser):
    """``argparse`` whose usage errors print one line and exit 2 (no usage block)."""

    def error(self, message):
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        sys.exit(2)


def flag(
    default,
    help: str,
    *,
    choices=None,
    nargs=None,
    type=None,
    gt=None,
    ge=None,
    lt=None,
    le=None,
    required: bool = False,
) -> Any:
    """A dataclass field that is a command's ``--<field>`` flag, declared in one place: its
    default, its help (what it does), its ``choices``, ``nargs`` (a list, kept as a tuple) and
    its range (``gt``/``ge``/``lt``/``le``: each value finite and > / >= / < / <= the bound,
    checked by :func:`check_ranges`). A default of ``None`` is the one meaning of "not given:
    the documented default" (give ``type`` for a number); a bool default is a switch."""
    meta = dict(help=help, choices=choices, nargs=nargs, type=type, required=required)
    meta.update(gt=gt, ge=ge, lt=lt, le=le)
    if isinstance(default, list):
        default = tuple(default)
    return dataclasses.field(default=default, metadata=meta)


def parser_from_dataclass(cls, prog: str, description: str) -> argparse.ArgumentParser:
    """One ``--<field>`` per :func:`flag` field of ``cls``: booleans are ``store_true`` switches,
    the rest take the declared type (else the default's) and default, choices and nargs."""
    p = OneLineParser(prog=prog, description=description)
    for f in dataclasses.fields(cls):
        m = f.metadata
        if "help" not in m:
            continue
        name, text = "--" + f.name, help_text(m["help"])
        if isinstance(f.default, bool):
            p.add_argument(name, action="store_true", help=text)
            continue
        kind = m["type"] or (str if f.default is None else type(f.default))
        if m["nargs"]:
            kind = m["type"] or str
        kw = dict(type=kind, default=f.default, help=text, choices=m["choices"], nargs=m["nargs"])
        if m["required"]:
            kw = {**kw, "required": True}
            kw.pop("default")
        p.add_argument(name, **kw)
    return p


def parse_dataclass(cls, parser: argparse.ArgumentParser, argv=None, **defaults):
    """``cls`` from the parsed flags (lists as tuples); ``defaults`` replace declared defaults."""
    if defaults:
        parser.set_defaults(**defaults)
    ns = parser.parse_args(argv)
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in vars(ns).items()})


_BOUNDS = (("gt", ">", lambda x, b: x > b), ("ge", ">=", lambda x, b: x >= b),
           ("lt", "<", lambda x, b: x < b), ("le", "<=", lambda x, b: x <= b))  # fmt: skip


def check_value(
    cls, name: str, value, error: type[Exception] = ValueError, label: str = ""
) -> None:
    """``value`` against the range declared for the field ``name`` of the dataclass ``cls``
    (each value of a tuple; ``None`` passes): finite and within it, else ``error`` with one line
    naming ``label`` (default ``--<name>``). The Python API checks its options with it, against
    the same declarations as the command's flags."""
    m = next(f for f in dataclasses.fields(cls) if f.name == name).metadata
    bounds = [(sym, b, ok) for key, sym, ok in _BOUNDS if (b := m.get(key)) is not None]
    if not bounds or value is None:
        return
    label = label or f"--{name}"
    for x in value if isinstance(value, tuple) else (value,):
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise error(f"{label} {x!r} must be a finite number")
        for sym, b, ok in bounds:
            if not ok(x, b):
                need = " and ".join(f"{s} {v:g}" for s, v, _ in bounds)
                raise error(f"{label} {x} must be {need}")


def check_ranges(obj, error: type[Exception] = ValueError) -> None:
    """Each numeric :func:`flag` field of the dataclass ``obj`` with a declared range: every
    value (of a tuple too) finite and within it, else ``error("--<flag> <value> must be …")``,
    one line naming the flag. ``None`` (not given) passes."""
    for f in dataclasses.fields(obj):
        check_value(type(obj), f.name, getattr(obj, f.name), error)


def run_or_exit_2(
    fn: Callable[[], int | None], errors=(ValueError, OSError), prog: str | None = None
) -> int:
    """``fn()``'s exit status (None → 0); an exception of ``errors`` is printed as the one line
    ``[<prog>: ]error: <its first line>`` on stderr, with no traceback, and gives status 2."""
    try:
        return fn() or 0
    except errors as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"{prog}: error: {msg}" if prog else f"error: {msg}", file=sys.stderr)
        return 2
