"""The paper's tables and figures, the benchmarks and the training studies.

Each module is a script run from the repository root: ``python -m experiments.<name> --help``.
This package imports nothing, so that ``experiments.torch_peer`` runs under a torch interpreter.
"""
