"""The PyTorch peer of the DNet trainer (``README.md`` here); it imports no JAX.

Run from the repository root with a torch interpreter: ``python -m experiments.torch_peer.<name>``.
"""
