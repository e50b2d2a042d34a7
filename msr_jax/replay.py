"""Device-resident replay buffer laid out per env in time order, so episodes
stay contiguous and HER can look ahead along them.

Storage is `[C, E, ...]` (C = capacity // num_envs slots per env, E envs); slot
`t` of env `e` holds the transition written at vector step `t mod C`. Every
transition keeps its own next observation and next achieved goal (the one the
env reached, before any auto-reset), so time-limit bootstrapping and HER
relabelling need nothing from neighbouring slots except the look-ahead.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    obs: jax.Array
    desired_goal: jax.Array
    action: jax.Array
    reward: jax.Array
    terminated: jax.Array  # bool: no bootstrap
    next_obs: jax.Array
    next_achieved_goal: jax.Array
    success: jax.Array  # bool: is_success(next_achieved_goal, desired_goal)
    episode_end: jax.Array  # bool: terminated or truncated
    info: jax.Array | None = None  # why the transition ended, where the task's relabel needs it


@struct.dataclass
class ReplayBuffer:
    data: Transition  # every leaf [C, E, ...]
    ptr: jax.Array  # int32: next slot to write
    count: jax.Array  # int32: slots written per env, saturates at C

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[0]


def init(example: Transition, capacity_per_env: int) -> ReplayBuffer:
    """`example`: one vector step's transition (leaves `[E, ...]`)."""
    data = jax.tree.map(lambda x: jnp.zeros((capacity_per_env,) + x.shape, x.dtype), example)
    return ReplayBuffer(data=data, ptr=jnp.int32(0), count=jnp.int32(0))


def add(buffer: ReplayBuffer, transition: Transition) -> ReplayBuffer:
    data = jax.tree.map(lambda store, x: store.at[buffer.ptr].set(x), buffer.data, transition)
    return ReplayBuffer(
        data=data,
        ptr=(buffer.ptr + 1) % buffer.capacity,
        count=jnp.minimum(buffer.count + 1, buffer.capacity),
    )


def _gather(data: Transition, t: jax.Array, e: jax.Array) -> Transition:
    return jax.tree.map(lambda x: x[t, e], data)


def sample_indices(buffer: ReplayBuffer, key: jax.Array, batch_size: int):
    """Uniform over written slots: (t, e), each `[batch_size]`."""
    num_envs = buffer.data.reward.shape[1]
    k_t, k_e = jax.random.split(key)
    age = jax.random.randint(k_t, (batch_size,), 0, jnp.maximum(buffer.count, 1))
    t = (buffer.ptr - 1 - age) % buffer.capacity  # age 0 = newest
    e = jax.random.randint(k_e, (batch_size,), 0, num_envs)
    return t, e, age


def sample_uniform(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> Transition:
    t, e, _ = sample_indices(buffer, key, batch_size)
    return _gather(buffer.data, t, e)


def future_offsets(buffer: ReplayBuffer, t, e, age, key, horizon: int):
    """HER "future": an offset k ≥ 0 (inclusive of the sampled step itself)
    uniform over the steps of the same episode that are already stored.

    Looks at most `horizon` (the episode length limit) slots ahead: the episode
    ends at the first stored slot flagged `episode_end`, or at the newest slot
    if it is still running.
    """
    ks = jnp.arange(horizon)
    idx = (t[:, None] + ks[None, :]) % buffer.capacity  # [B, H]
    ends = buffer.data.episode_end[idx, e[:, None]]
    stored = ks[None, :] <= age[:, None]  # slot t+k written no later than the newest
    # k is in the episode if no episode end happened strictly before it.
    ended_before = jnp.cumsum(ends, axis=1) - ends
    in_episode = stored & (ended_before == 0)
    n = jnp.sum(in_episode, axis=1)  # ≥ 1: k = 0 always qualifies
    return jnp.floor(jax.random.uniform(key, n.shape) * n).astype(jnp.int32)


def sample_her(
    buffer: ReplayBuffer,
    key: jax.Array,
    batch_size: int,
    *,
    horizon: int,
    relabel_ratio: float,
    relabel: Callable,
) -> Transition:
    """Uniform transitions, a `relabel_ratio` share of them given a goal
    achieved later in their own episode ("future", k = 4 ↔ ratio 0.8).

    A relabelled row's reward, termination and success are the task's own for the
    new goal: `relabel(achieved, old_goal, new_goal, reward, terminated, success,
    info)` (`GoalEnv.relabel`); the other rows come back as stored.
    """
    k_idx, k_mask, k_off = jax.random.split(key, 3)
    t, e, age = sample_indices(buffer, k_idx, batch_size)
    batch = _gather(buffer.data, t, e)
    offset = future_offsets(buffer, t, e, age, k_off, horizon)
    future_goal = buffer.data.next_achieved_goal[(t + offset) % buffer.capacity, e]
    relabelled = jax.random.uniform(k_mask, (batch_size,)) < relabel_ratio

    goal = jnp.where(relabelled[:, None], future_goal, batch.desired_goal)
    reward, terminated, success = relabel(batch.next_achieved_goal, batch.desired_goal, goal, batch.reward,
                                          batch.terminated, batch.success, batch.info)
    return batch.replace(
        desired_goal=goal,
        reward=jnp.where(relabelled, reward, batch.reward),
        terminated=jnp.where(relabelled, terminated, batch.terminated),
        success=jnp.where(relabelled, success, batch.success),
    )
