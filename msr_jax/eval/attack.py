"""The return attack: the adjacent goal g + ε whose episode does worst, by gradient through
the simulator (tasks whose episode is a JAX function of the goal: `GoalEnv.differentiable`).

The tasks' rewards are sparse (−1 until within δ), flat almost everywhere in ε, so the
gradient follows a smooth surrogate instead: the episode's summed distance to the goal in units
of δ, −Σ_t alive_t · ‖achieved_t − (g + ε)‖ / δ̄ (δ̄ the mean δ over goal dimensions). The
true return and success at the ε found come from an ordinary episode afterwards.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

SURROGATE = "-sum_t |achieved_t - (g + eps)| / mean(delta)"


def surrogate_return(env, act: Callable, params, state) -> jax.Array:
    """`[B]`: −Σ_t ‖achieved − desired‖ / δ̄ over each episode of `state`, the steps while alive."""
    delta = jnp.mean(jnp.asarray(env.spec.distance_threshold, jnp.float32))

    def step(carry, _):
        state, alive, total = carry
        nxt = env.step(state, act(params, state.obs, state.desired_goal))
        dist = jnp.linalg.norm(nxt.achieved_goal - nxt.desired_goal, axis=-1) / delta
        return (nxt, alive & ~nxt.done, total - jnp.where(alive, dist, 0.0)), None

    init = (state, jnp.ones(state.reward.shape[0], bool), jnp.zeros(state.reward.shape[0]))
    (_, _, total), _ = jax.lax.scan(step, init, None, length=env.max_episode_steps)
    return total


def return_attack(env, act: Callable, params, state, eps0, box: tuple, steps: int, step_size: float = 0.25):
    """ε `[B, G]` from `eps0` by `steps` signed-gradient steps down the surrogate return of the
    episodes from `state` (its goals g, ε added to them), each of ``step_size`` times the box's
    half-width, decayed to 0 (cosine), and kept in `box` = (lo, hi); the best iterate per episode.

    Each episode's surrogate depends on its own ε alone, so one gradient of the batch's sum
    gives every episode's. A non-finite gradient entry (contact-rich physics) counts as 0.
    """
    goal, (lo, hi) = state.desired_goal, box
    half = 0.5 * (hi - lo)

    def value(eps):
        moved = goal + eps
        start = state.replace(desired_goal=moved, success=env.is_success(state.achieved_goal, moved))
        return surrogate_return(env, act, params, start)

    decay = 0.5 * (1.0 + jnp.cos(jnp.pi * jnp.arange(steps) / steps))

    def step(carry, rate):
        eps, best_eps, best = carry
        per_episode, pull = jax.vjp(value, eps)
        (grad,) = pull(jnp.ones_like(per_episode))
        better = per_episode < best
        best_eps, best = jnp.where(better[:, None], eps, best_eps), jnp.minimum(per_episode, best)
        grad = jnp.where(jnp.isfinite(grad), grad, 0.0)
        return (jnp.clip(eps - rate * step_size * half * jnp.sign(grad), lo, hi), best_eps, best), None

    eps0 = jnp.clip(eps0, lo, hi)
    init = (eps0, eps0, jnp.full(goal.shape[0], jnp.inf))
    (eps, best_eps, best), _ = jax.lax.scan(step, init, decay)
    last = value(eps)
    return jnp.where((last < best)[:, None], eps, best_eps)
