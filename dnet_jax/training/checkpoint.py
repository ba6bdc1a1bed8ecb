"""Training checkpoints: an orbax ``CheckpointManager`` under ``<log_dir>/<model_name>/models``.

Each step directory holds the ``TrainState`` (``state``) and a JSON ``meta`` item (the config,
the epoch, the data position). A step is written to a temporary directory and renamed when
complete; restore walks back from the newest step until one loads, and says which it skipped.
Retention renames a step into ``<directory>/_deleted/`` before deleting it, and the temporary
directories of killed saves are removed when the next ``Checkpointer`` opens the directory.
Crash safety: docs/training.md.
"""

from __future__ import annotations

import logging
import shutil
import sys
import threading
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

from dnet_jax.weights.checked import first_line, silence_abandoned_reads
from dnet_jax.weights.integrity import verify_readable


class CheckpointError(RuntimeError):
    """A checkpoint directory that cannot be used; the message names it."""


class _OneLineThreadErrors(logging.Filter):
    """Orbax logs each failing writer thread as ``_SignalingThread.run() raised an exception: <e>``
    with a full traceback; the failure reaches the caller as an exception anyway, so keep the one
    line and drop the traceback."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and "_SignalingThread.run() raised an exception" in str(record.msg):
            record.exc_info, record.exc_text = None, None
        return True


_THREAD_ERRORS = _OneLineThreadErrors()


def _settle_writers(before: set, timeout: float = 120.0) -> None:
    """Join the writer threads a failed save left running (other items of the step still being
    written), so that they neither race a retry nor die at interpreter exit with tracebacks."""
    for t in set(threading.enumerate()) - before:
        if type(t).__name__ == "_SignalingThread" and t.is_alive() and t.ident is not None:
            t.join(timeout)


TRASH_SUBDIR = "_deleted"  # retention renames old steps here before deleting them
TMP_MARK = (
    ".orbax-checkpoint-tmp"  # orbax's temporary step directories: <step>.orbax-checkpoint-tmp-*
)


class Checkpointer:
    """Opening one removes the temporary directories of interrupted saves under ``directory``
    (synchronously: orbax's own option does it in a background thread that only a later save
    waits for), so open it only from the training run that owns the directory."""

    def __init__(self, directory: Path, keep: int = 3):
        self.directory = Path(directory).expanduser().absolute()
        if jax.process_index() == 0 and self.directory.is_dir():
            for p in self.directory.iterdir():
                if TMP_MARK in p.name:
                    shutil.rmtree(p, ignore_errors=True)
        logging.getLogger("absl").addFilter(_THREAD_ERRORS)  # idempotent (same object)
        # Every process restores (each reads the whole replicated state as host numpy); only
        # process 0 writes, from a host copy, so orbax neither shards the save nor waits on peers.
        pid = jax.process_index()
        self.writer = pid == 0
        mp = ocp.options.MultiprocessingOptions(primary_host=pid, active_processes={pid})
        options = ocp.CheckpointManagerOptions(
            multiprocessing_options=mp,
            read_only=not self.writer,
            max_to_keep=keep,
            create=self.writer,
            enable_async_checkpointing=False,
            todelete_subdir=TRASH_SUBDIR,
        )
        self.manager = ocp.CheckpointManager(
            self.directory, options=options, item_names=("state", "meta")
        )

    def steps(self) -> list[int]:
        self.manager.reload()
        return sorted(self.manager.all_steps())

    def save(self, step: int, state, meta: dict) -> None:
        """Save ``state`` at ``step``; a failed save raises CheckpointError, older steps intact."""
        if not self.writer:
            return
        state = jax.device_get(state)
        before = set(threading.enumerate())
        try:
            self.manager.save(
                int(step),
                args=ocp.args.Composite(
                    state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)
                ),
                force=True,
            )
            self.manager.wait_until_finished()
        except Exception as e:  # disk full, permissions, ...: keep what is already on disk
            silence_abandoned_reads()
            _settle_writers(before)
            raise CheckpointError(
                f"saving checkpoint step {step} under {self.directory} failed: {first_line(e)}"
            ) from e
        if jax.process_index() == 0:  # steps retired by ``keep`` were renamed here, whole
            shutil.rmtree(self.directory / TRASH_SUBDIR, ignore_errors=True)

    def restore_latest(self, abstract_state):
        """``(state, meta, step)`` of the newest readable step, or ``None`` when there is none."""
        for step in reversed(self.steps()):
            try:
                verify_readable(self.directory / str(step) / "state")
                out = self.manager.restore(
                    step,
                    args=ocp.args.Composite(
                        state=ocp.args.StandardRestore(abstract_state), meta=ocp.args.JsonRestore()
                    ),
                )
                return out["state"], dict(out["meta"]), step
            except Exception as e:
                silence_abandoned_reads()
                print(
                    f"warning: checkpoint step {step} under {self.directory} is unreadable "
                    f"({first_line(e)[:200]}); trying the previous one",
                    file=sys.stderr,
                )
        return None

    def close(self) -> None:
        self.manager.close()


def abstract_like(tree):
    """Host (numpy) templates of ``tree`` for restore: every process reads the whole state, which
    the caller then places with ``train_step.replicate``."""
    return jax.tree_util.tree_map(lambda a: np.zeros(np.shape(a), a.dtype), tree)
