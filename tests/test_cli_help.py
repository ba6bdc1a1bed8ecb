"""Every command's ``--help`` prints its usage and exits 0 (argparse %-formats help texts, so a
stray % in one flag's help breaks the whole page)."""

from __future__ import annotations

import importlib

import pytest

COMMANDS = [
    "train",
    "evaluate",
    "evaluate_pose",
    "predict",
    "convert",
    "bench",
    "export",
    "synthetic",
    "splits",
    "export_gt",
]


@pytest.mark.parametrize("command", COMMANDS)
def test_help_prints_usage_and_exits_0(command, capsys):
    main = importlib.import_module(f"dnet_jax.{command}").main
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage:") and "--help" in out, out[:200]
