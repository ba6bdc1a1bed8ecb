"""Weights: the orbax store with checked loading, torch .pth reading and key mapping."""
