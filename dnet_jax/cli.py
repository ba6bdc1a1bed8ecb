"""Command-line plumbing the entry points share: a parser whose usage errors are one line
(exit 2), built from the fields of a config dataclass, and one-line runtime errors (exit 2)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Callable


def help_text(text: str) -> str:
    """``text`` for argparse's ``help=``, which %-formats it: a literal % is written %%."""
    return text.replace("%", "%%")


class OneLineParser(argparse.ArgumentParser):
    """``argparse`` whose usage errors print one line and exit 2 (no usage block)."""

    def error(self, message):
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        sys.exit(2)


def parser_from_dataclass(
    cls, prog: str, description: str, help: dict, choices: dict | None = None
) -> argparse.ArgumentParser:
    """One ``--<field>`` per dataclass field: booleans are ``store_true`` flags, the rest take
    the field's type and default; ``help[name]`` documents each, ``choices[name]`` restricts it."""
    p = OneLineParser(prog=prog, description=description)
    choices = choices or {}
    for f in dataclasses.fields(cls):
        flag = "--" + f.name
        if isinstance(f.default, bool):
            p.add_argument(flag, action="store_true", help=help_text(help[f.name]))
        else:
            p.add_argument(
                flag,
                type=type(f.default),
                default=f.default,
                help=help_text(help[f.name]),
                choices=choices.get(f.name),
            )
    return p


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
