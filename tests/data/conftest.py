"""Fixtures of the data tests: small synthetic sets, each made once per test run."""

import pytest

from dnet_jax.data import synthetic_kitti


@pytest.fixture(scope="session")
def synthetic_set(tmp_path_factory):
    """``synthetic_set(seed, **kw)``: the root of a synthetic set of 2 drives of 5 frames at
    64x192 (``kw`` overrides these or adds :func:`synthetic_kitti.generate` arguments), made on the
    first call with these arguments; tests must not modify it."""
    made = {}

    def make(seed: int, **kw):
        args = {**dict(drives=2, frames=5, height=64, width=192, workers=1), **kw, "seed": seed}
        key = tuple(sorted(args.items()))
        if key not in made:
            made[key] = synthetic_kitti.generate(tmp_path_factory.mktemp("syn"), **args)
        return made[key]

    return make
