"""Whole-state checkpoints with orbax: params, target params, optimiser states,
replay buffer, env states, rng, counters and the traced hyper-parameters: the
entire `TrainState` pytree (stacked over seeds), so a resumed run continues
exactly where it stopped.

Orbax writes each step to a temporary directory and renames it when complete,
so a crash mid-write never leaves a half checkpoint that looks finished.
"""

from __future__ import annotations

import logging
from pathlib import Path

import jax
import orbax.checkpoint as ocp

# Orbax logs every save at INFO; the run loop reports what matters.
logging.getLogger("absl").setLevel(logging.WARNING)


class CheckpointError(RuntimeError):
    pass


class Checkpointer:
    """Saves `(state, chunk)` under `run_dir/checkpoints/<chunk>`; keeps the last `keep`."""

    def __init__(self, run_dir: str | Path, keep: int = 3):
        if keep < 1:
            raise ValueError(f"checkpoint keep: must be >= 1, got {keep}")
        self.directory = Path(run_dir).resolve() / "checkpoints"
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=keep, enable_async_checkpointing=False),
        )

    def save(self, chunk: int, state) -> None:
        """`chunk`: the number of chunks completed when `state` was reached."""
        self.manager.save(chunk, args=ocp.args.StandardSave(state), force=True)
        self.manager.wait_until_finished()

    def latest(self) -> int | None:
        return self.manager.latest_step()

    def restore(self, like, chunk: int | None = None):
        """Restore into the structure (and shapes, dtypes) of `like`."""
        chunk = self.latest() if chunk is None else chunk
        if chunk is None:
            raise CheckpointError(f"no checkpoint in {self.directory}")
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
        try:
            state = self.manager.restore(chunk, args=ocp.args.StandardRestore(abstract))
        except Exception as err:  # orbax raises many kinds; the user needs one message
            raise CheckpointError(
                f"checkpoint {self.directory / str(chunk)} could not be read ({type(err).__name__}: "
                f"{str(err).splitlines()[0] if str(err) else 'no detail'}); it may be corrupt or from "
                "another config"
            ) from err
        return state, chunk

    def close(self) -> None:
        self.manager.close()
