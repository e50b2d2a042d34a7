"""Evaluation of a deterministic goal-conditioned policy.

`rollout_episodes` runs one episode in each of B envs in lockstep (one
`lax.scan` over the time limit, a mask for episodes that already ended), so it
works unchanged for pure-JAX envs and for host-pool envs.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp


def rollout_episodes(env, act: Callable, params, key: jax.Array, num_episodes: int) -> dict:
    """Per-episode `return`, `success` (reached the goal before the episode
    ended) and `length`, each `[num_episodes]`; `act(params, obs, goal)`."""
    state = env.reset(jax.random.split(key, num_episodes))

    def step(carry, _):
        state, alive, ret, success, length = carry
        nxt = env.step(state, act(params, state.obs, state.desired_goal))
        ret = ret + jnp.where(alive, nxt.reward, 0.0)
        success = success | (alive & nxt.success)
        length = length + alive.astype(jnp.int32)
        alive = alive & ~nxt.done
        return (nxt, alive, ret, success, length), None

    zeros = jnp.zeros(num_episodes)
    init = (state, jnp.ones(num_episodes, bool), zeros, zeros.astype(bool), zeros.astype(jnp.int32))
    (_, _, ret, success, length), _ = jax.lax.scan(step, init, None, length=env.max_episode_steps)
    return {"return": ret, "success": success, "length": length}


def evaluate_policy(env, act: Callable, params, key: jax.Array, num_episodes: int = 1000) -> dict:
    """Success rate and J(π) (mean return) over `num_episodes` sampled goals."""
    ep = rollout_episodes(env, act, params, key, num_episodes)
    return {
        "success_rate": ep["success"].astype(jnp.float32).mean(),
        "return_mean": ep["return"].mean(),
        "episode_length": ep["length"].astype(jnp.float32).mean(),
    }
