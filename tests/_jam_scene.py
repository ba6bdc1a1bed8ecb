"""A jam that crowds the camera: frames with no road in view, for the tests of DGC's flags."""

from __future__ import annotations

import contextlib

import pytest

from dnet_jax.data.synthetic_kitti import scene


@contextlib.contextmanager
def crowding_jam():
    """While open, a jam drive's truck comes to 1-1.4 m (filling the frame) and is 25-40 m away
    about two frames later: faster than traffic drives, a scene for frames with and without
    road in view, not for training. The set must render in this process (``workers=1``)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(scene, "JAM_GAP_MIN", (1.0, 1.4))
        mp.setattr(scene, "JAM_GAP_MAX", (25.0, 40.0))
        mp.setattr(scene, "JAM_CLOSING", (20.0, 20.0))
        yield
