"""Training checkpoints: an orbax ``CheckpointManager`` under ``<log_dir>/<model_name>/models``.

Each step directory holds the ``TrainState`` (``state``) and a JSON ``meta`` item (the config, the
epoch, the data position). Orbax writes a step into a temporary directory and renames it only
when complete, so a process killed mid-save leaves the previous checkpoints readable; restore
walks back from the newest step until one loads, and says which it skipped.
"""
from __future__ import annotations

import sys
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp


class CheckpointError(RuntimeError):
    """A checkpoint directory that cannot be used; the message names it."""


class Checkpointer:
    def __init__(self, directory: Path, keep: int = 3):
        self.directory = Path(directory).expanduser().absolute()
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                               enable_async_checkpointing=False)
        self.manager = ocp.CheckpointManager(self.directory, options=options,
                                             item_names=("state", "meta"))

    def steps(self) -> list[int]:
        self.manager.reload()
        return sorted(self.manager.all_steps())

    def save(self, step: int, state, meta: dict) -> None:
        """Save ``state`` at ``step``; a failed save raises CheckpointError, older steps intact."""
        try:
            self.manager.save(int(step), args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)), force=True)
            self.manager.wait_until_finished()
        except Exception as e:  # disk full, permissions, ...: keep what is already on disk
            raise CheckpointError(f"saving checkpoint step {step} under {self.directory} failed: "
                                  f"{type(e).__name__}: {e}") from e

    def restore_latest(self, abstract_state):
        """``(state, meta, step)`` of the newest readable step, or ``None`` when there is none."""
        for step in reversed(self.steps()):
            try:
                out = self.manager.restore(step, args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract_state), meta=ocp.args.JsonRestore()))
                return out["state"], dict(out["meta"]), step
            except Exception as e:
                print(f"warning: checkpoint step {step} under {self.directory} is unreadable "
                      f"({type(e).__name__}); trying the previous one", file=sys.stderr)
        return None

    def close(self) -> None:
        self.manager.close()


def abstract_like(tree):
    """ShapeDtypeStructs (with shardings, when present) describing ``tree`` for restore."""
    def one(a):
        sharding = getattr(a, "sharding", None)
        return jax.ShapeDtypeStruct(np.shape(a), a.dtype, sharding=sharding)
    return jax.tree_util.tree_map(one, tree)
