"""The package's layout rules: no module of the package, of the tests or of ``experiments/``
over 600 lines; ``main()`` only in the top-level command modules, each at most 150 lines;
``tests/`` mirrors the package's subpackages, both ways."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PKG = REPO / "dnet_jax"
COMMANDS = {"train", "evaluate", "evaluate_pose", "predict", "convert", "bench", "export",
            "synthetic", "splits", "export_gt"}  # fmt: skip


def _defines_main(path: Path) -> bool:
    tree = ast.parse(path.read_text(), str(path))
    return any(isinstance(n, ast.FunctionDef) and n.name == "main" for n in tree.body)


def test_no_module_over_600_lines():
    files = [
        *PKG.rglob("*.py"),
        *(REPO / "tests").rglob("*.py"),
        *(REPO / "experiments").rglob("*.py"),
    ]
    long = {str(p.relative_to(REPO)): n for p in files
            if (n := len(p.read_text().splitlines())) > 600}  # fmt: skip
    assert not long, long


def test_main_only_in_the_command_modules_and_they_are_short():
    with_main = {p for p in PKG.rglob("*.py") if _defines_main(p)}
    assert {p.relative_to(PKG).with_suffix("").as_posix() for p in with_main} == COMMANDS
    for name in COMMANDS:
        lines = len((PKG / f"{name}.py").read_text().splitlines())
        assert lines <= 150, (name, lines)


def test_tests_mirror_the_subpackages():
    subpackages = {p.parent.name for p in PKG.glob("*/__init__.py")}
    test_dirs = {
        p.name for p in (REPO / "tests").iterdir() if p.is_dir() and p.name != "__pycache__"
    }
    assert test_dirs - {"experiments"} <= subpackages, test_dirs - subpackages
    assert subpackages <= test_dirs, f"subpackages without a test folder: {subpackages - test_dirs}"
