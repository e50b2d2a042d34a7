"""The best policy of the periodic evaluations (`--final-policy best`).

Per seed, the actor of the periodic evaluation with the highest success rate, ties going to
the later evaluation: the rule of the authors' evaluation callback, whose `best_model` their
success and continuity numbers were measured on. Kept in the run dir beside the checkpoints
(`best.msgpack`: the params with their success and chunk, one file written at once) so that a
resumed run keeps it. The functions here are pure; the loop writes and reads the file.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

FILE = "best.msgpack"


@dataclasses.dataclass(frozen=True)
class Best:
    params: object  # the actor's params with a leading seed axis; None before the first evaluation
    success: np.ndarray  # (S,) periodic success of each seed's kept params; -inf where none is kept
    chunk: np.ndarray  # (S,) chunks done when they were evaluated; -1 where none is kept


def empty(num_seeds: int) -> Best:
    return Best(None, np.full(num_seeds, -np.inf), np.full(num_seeds, -1, np.int64))


def _per_seed(mask: np.ndarray, new, old):
    """`new` where the seed's entry of `mask` is set, else `old` (leaves with a leading seed axis)."""
    return jax.tree.map(lambda n, o: jnp.where(jnp.reshape(mask, (-1,) + (1,) * (n.ndim - 1)), n, o), new, old)


def update(best: Best, params, success, chunk: int) -> Best:
    """`best` after an evaluation of `params` (every seed's) at `chunk` scored `success` (S,)."""
    success = np.asarray(success, np.float64)
    better = success >= best.success  # ties to the later evaluation
    if not better.any():
        return best
    # A copy, never the evaluated arrays themselves: the next chunk donates the state they belong to.
    params = jax.tree.map(jnp.copy, params) if best.params is None else _per_seed(better, params, best.params)
    return Best(params, np.where(better, success, best.success), np.where(better, chunk, best.chunk))


def chosen(best: Best, last_params):
    """The params the final evaluation scores: each seed's best, or its last where it has none."""
    if best.params is None:
        return last_params
    return _per_seed(best.chunk >= 0, best.params, last_params)


def to_bytes(best: Best) -> bytes:
    """best.msgpack of `best`, which holds params."""
    return serialization.to_bytes({"params": jax.device_get(best.params), "success": best.success,
                                   "chunk": best.chunk})


def from_bytes(data: bytes, template, start: int) -> tuple[Best, list[int]]:
    """The kept `Best` of a run resumed at chunk `start` (`template`: params of the right shapes),
    and the seeds whose best came after `start`: the chunks the resumed run trains again, so
    theirs is dropped (their next evaluation replaces it)."""
    like = {"params": jax.device_get(template), "success": np.zeros(0), "chunk": np.zeros(0, np.int64)}
    saved = serialization.from_bytes(like, data)
    success, chunk = np.asarray(saved["success"], np.float64), np.asarray(saved["chunk"], np.int64)
    later = chunk > start
    return (Best(saved["params"], np.where(later, -np.inf, success), np.where(later, -1, chunk)),
            np.flatnonzero(later).tolist())
