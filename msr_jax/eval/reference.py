"""The paper's evaluation as plain pure functions: the slow reference path, the tests' oracle.

The run loop evaluates with `msr_jax.eval.evaluator.Evaluator`, which gives these
numbers (tests/test_evaluator.py checks it against `evaluate_full`) in a fraction of
the compile and run time. The metrics both compute are defined once, in
`msr_jax.eval.metrics`.

Everything here is a pure function of (params, key) built from `lax.scan`,
`lax.map` and `lax.while_loop`, so it can be jitted and vmapped over seeds.
Episodes always run as ONE batched env of B episodes in lockstep (a mask for
episodes that already ended), so the same code serves pure-JAX envs and
host-pool envs: an env that declares a fixed `num_envs` (the VVC pool) gets its
B episodes in `lax.map`-ed chunks of exactly `num_envs`.

- `evaluate_policy`: episodes on reset-sampled goals; success rate and J(π)
  (mean return).
- `rollout_with_goals`: episodes on given desired goals (reset, then overwrite
  `desired_goal`), optionally from given reset keys (so a goal and its
  perturbations start from the same state) and returning the trajectory.
- `achievable_goals`: sampled goals on which the deterministic policy succeeds.
- `continuity_metrics`: per cell of the adjacent grid (`metrics.adjacent_grid`),
  D_KL(π_{g+ε}, π_g) over the states of the successful trajectory for g, the return
  gap J(π_{g+ε}) − J(π_g) and the success on g + ε, averaged over achievable goals;
  and their overall means.
- `evaluate_full`: all of the above as one flat dict of scalars.

Overwriting `desired_goal` is enough for every task whose observation does not
contain the goal (point, Panda Reach/Push, VVC: obs and goals are kept apart
by the env interface); `step` computes reward, success and termination from
`state.desired_goal`.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp

from msr_jax.eval.metrics import (
    KL_DIRECTIONS,
    EvalConfig,
    Grid,
    adjacent_grid,
    cell_kl,
    episode_summary,
    grid_axes,
    grid_summary,
    scan_episodes,
)

__all__ = ["KL_DIRECTIONS", "achievable_goals", "adjacent_grid", "continuity_metrics", "evaluate_full",
           "evaluate_policy", "grid_axes", "rollout_with_goals"]


# --------------------------------------------------------------------------- episodes


def evaluate_policy(env, act: Callable, params, key: jax.Array, num_episodes: int = 1000) -> dict:
    """Success rate and J(π) (mean return) over `num_episodes` sampled goals
    (in chunks of the env's own batch where it has a fixed one)."""
    ep = rollout_with_goals(env, act, params, key, None, num_episodes=num_episodes, trajectory=False)
    return episode_summary(ep)


DEFAULT_GRID, DEFAULT_EVAL = Grid(), EvalConfig()


def _take(x, idx):
    return jax.tree.map(lambda a: a[idx], x)


def rollout_with_goals(
    env,
    act: Callable,
    params,
    key: jax.Array | None,
    goals: jax.Array | None,
    *,
    reset_keys: jax.Array | None = None,
    num_episodes: int | None = None,
    trajectory: bool = True,
) -> dict:
    """Run one episode per desired goal, B episodes as one batched env.

    Args:
      key: split into B reset keys when `reset_keys` is None.
      goals: `[B, G]` desired goals that replace the reset-sampled ones
        (`success` at reset is recomputed with `env.is_success`); None keeps
        the env's own goals (then B comes from `reset_keys` or `num_episodes`).
      reset_keys: `[B]` keys for `env.reset`; equal keys give equal start
        states, so pass the same key for a goal and its perturbed versions.
      trajectory: also return the states the policy acted in.

    An env of a fixed batch (`env.num_envs`; None for one that takes any) runs B padded to
    it, in `lax.map` chunks.

    Returns:
      `return`, `success`, `length` `[B]`; `goal` `[B, G]` (the goals used);
      with `trajectory`: `obs` `[T, B, obs_dim]` (the observation before step t)
      and `alive` `[T, B]` (the episode had not ended before step t, i.e. the
      policy acted in `obs[t]`), T = `env.max_episode_steps`.
    """
    if reset_keys is None:
        if goals is not None:
            B = goals.shape[0]
        elif num_episodes is not None:
            B = num_episodes
        else:
            raise ValueError("rollout_with_goals: give goals, reset_keys or num_episodes")
        reset_keys = jax.random.split(key, B)
    B = reset_keys.shape[0]
    if goals is not None and goals.shape[0] != B:
        raise ValueError(f"rollout_with_goals: {goals.shape[0]} goals but {B} reset keys")

    def run(keys, goals):
        state = env.reset(keys)
        if goals is not None:
            goals = jnp.asarray(goals, state.desired_goal.dtype)
            state = state.replace(desired_goal=goals, success=env.is_success(state.achieved_goal, goals))
        ep = scan_episodes(env, act, params, state, trajectory)
        ep["goal"] = state.desired_goal
        return ep

    n = env.num_envs
    if n is None or n == B:
        return run(reset_keys, goals)
    chunks = -(-B // n)
    idx = jnp.minimum(jnp.arange(chunks * n), B - 1).reshape(chunks, n)  # pad with the last episode
    xs = (_take(reset_keys, idx), None if goals is None else goals[idx])
    out = jax.lax.map(lambda x: run(*x), xs)  # leaves [chunks, n, ...] or [chunks, T, n, ...]

    def unchunk(name, a):
        if name in ("obs", "alive"):
            a = jnp.moveaxis(a, 0, 1)  # [T, chunks, n, ...]
            return a.reshape(a.shape[0], chunks * n, *a.shape[3:])[:, :B]
        return a.reshape(chunks * n, *a.shape[2:])[:B]

    return {k: unchunk(k, v) for k, v in out.items()}


# --------------------------------------------------------------------------- achievable goals


def achievable_goals(
    env,
    act: Callable,
    params,
    key: jax.Array,
    num_goals: int = 100,
    max_tries: int | None = None,
    batch_size: int | None = None,
) -> dict:
    """Reset-sampled goals on which the deterministic policy `act` succeeds.

    Rounds of `batch_size` (default `num_goals`) episodes on fresh reset keys run
    in a `lax.while_loop` until `num_goals` successes are found or `max_tries`
    episodes (default 10·num_goals, rounded up to whole rounds) have run.

    Returns (static shapes):
      `goals` `[num_goals, G]` (padded with zeros past `count`),
      `reset_keys` `[num_goals]` (the reset key of each goal's episode: pass it
      to `continuity_metrics` to start from the same state), `mask`
      `[num_goals]` bool, `count` int32 (how many were found), `tries` int32
      (how many candidate episodes ran).
    """
    batch = int(batch_size or num_goals)
    max_tries = 10 * num_goals if max_tries is None else int(max_tries)
    rounds = max(1, math.ceil(max_tries / batch))
    k_buf, key = jax.random.split(key)
    goal_buf = jnp.zeros((num_goals, env.goal_dim), jnp.float32)
    key_buf = jax.random.split(k_buf, num_goals)  # placeholders of the right key type

    def cond(c):
        r, count = c[0], c[1]
        return (r < rounds) & (count < num_goals)

    def body(c):
        r, count, goal_buf, key_buf, key = c
        key, sub = jax.random.split(key)
        keys = jax.random.split(sub, batch)
        ep = rollout_with_goals(env, act, params, None, None, reset_keys=keys, trajectory=False)
        succ = ep["success"]
        pos = count + jnp.cumsum(succ.astype(jnp.int32)) - 1
        pos = jnp.where(succ & (pos < num_goals), pos, num_goals)  # out of range: dropped
        goal_buf = goal_buf.at[pos].set(ep["goal"].astype(goal_buf.dtype), mode="drop")
        key_buf = key_buf.at[pos].set(keys, mode="drop")
        count = jnp.minimum(count + succ.sum(dtype=jnp.int32), num_goals)
        return r + 1, count, goal_buf, key_buf, key

    init = (jnp.int32(0), jnp.int32(0), goal_buf, key_buf, key)
    r, count, goal_buf, key_buf, _ = jax.lax.while_loop(cond, body, init)
    return {
        "goals": goal_buf,
        "reset_keys": key_buf,
        "mask": jnp.arange(num_goals) < count,
        "count": count,
        "tries": r * batch,
    }


# --------------------------------------------------------------------------- continuity


def continuity_metrics(
    env,
    act: Callable,
    policy_dist: Callable,
    params,
    goals: jax.Array,
    mask: jax.Array,
    reset_keys: jax.Array,
    grid: Grid = DEFAULT_GRID,
) -> dict:
    """Continuity of the policy around achievable goals (the paper's Fig. 1).

    For each goal g (`goals` `[n, G]` where `mask`) an episode is run on g from
    the start state of `reset_keys[i]`, and one episode on every cell g+ε of
    `adjacent_grid(g, ...)` (the `grid`'s multiplier, size and dims) from the SAME
    start state. Per cell:

    - `kl`: D_KL(π_{g+ε}, π_g), read as KL(π(·|s, g+ε) ‖ π(·|s, g)) (the first
      argument is the perturbed policy, as the paper writes it), of the Gaussians
      `policy_dist(params, obs, goal) -> (mean, log_std)` (pre-tanh for SAC,
      which is exact for the squashed policy too), summed over action dims and
      averaged over the states s of g's trajectory (those the policy acted in).
      `grid.kl_direction="clean||perturbed"` gives KL(π_g ‖ π_{g+ε}), the direction
      of the MSR loss.
    - `return_gap`: J(π_{g+ε}) − J(π_g), the return of the episode on g+ε
      (rewarded on g+ε) minus that on g.
    - `success`: the episode on g+ε reached g+ε.

    Only goals with `mask` AND a successful episode on g count (with the keys of
    `achievable_goals` that is every masked goal); `num_achievable` says how
    many. Goals run in `lax.map` chunks of `grid.goal_batch` goals (B = goal_batch·
    size² episodes per batched rollout), so memory stays bounded.

    Returns:
      `grids`: {`kl`, `return_gap`, `success`}, `[size, size]` each (index
      [i, j] = offset axes[0][i] on dims[0] and axes[1][j] on dims[1]),
      averaged over the counted goals; `axes` `[2, size]` (see `grid_axes`);
      scalars `kl_adjacent`, `return_gap`, `adjacent_success_rate` (means over
      all cells, centre included, of all counted goals) and `num_achievable`;
      `valid` `[n]`, the goals counted. With no counted goal the means are NaN.
    """
    if grid.kl_direction not in KL_DIRECTIONS:
        raise ValueError(f"kl_direction must be one of {KL_DIRECTIONS}, got {grid.kl_direction!r}")
    spec, (multiplier, size, dims) = env.spec, (grid.multiplier, grid.size, grid.dims)
    n = goals.shape[0]
    gb = max(1, min(int(grid.goal_batch), n))
    chunks = -(-n // gb)
    C = size * size
    idx = jnp.minimum(jnp.arange(chunks * gb), n - 1).reshape(chunks, gb)
    pad_ok = (jnp.arange(chunks * gb) < n).reshape(chunks, gb)
    mask = jnp.asarray(mask, bool)

    def chunk(x):
        g, keys, ok = x  # [gb, G], [gb], [gb]
        base = rollout_with_goals(env, act, params, None, g, reset_keys=keys, trajectory=True)
        cells = jax.vmap(lambda gi: adjacent_grid(gi, spec, multiplier, size, dims)[0])(g)  # [gb, C, G]
        rep = jnp.repeat(jnp.arange(gb), C)
        pert = rollout_with_goals(
            env, act, params, None, cells.reshape(gb * C, -1), reset_keys=_take(keys, rep), trajectory=False
        )
        kl = cell_kl(policy_dist, params, base["obs"], base["alive"], g, cells, grid.kl_direction)
        gap = pert["return"].reshape(gb, C) - base["return"][:, None]
        succ = pert["success"].reshape(gb, C).astype(jnp.float32)
        return kl, gap, succ, ok & base["success"]

    xs = (goals[idx], _take(reset_keys, idx), mask[idx] & pad_ok)
    kl, gap, succ, valid = jax.lax.map(chunk, xs)
    kl, gap, succ = (a.reshape(chunks * gb, C)[:n] for a in (kl, gap, succ))
    return grid_summary(kl, gap, succ, valid.reshape(-1)[:n], grid_axes(spec, multiplier, size, dims), size)


# --------------------------------------------------------------------------- everything


def evaluate_full(
    env,
    act: Callable,
    policy_dist: Callable,
    params,
    key: jax.Array,
    config: EvalConfig = DEFAULT_EVAL,
    with_grids: bool = False,
):
    """The paper's evaluation of one policy as a flat dict of float32 scalars.

    Keys: `success_rate`, `return_mean` (J(π)), `episode_length` over
    `config.num_episodes` sampled goals (the same numbers as `evaluate_policy` for the
    same key); `num_achievable`, `achievable_tries`; `kl_adjacent`,
    `return_gap`, `adjacent_success_rate` (`continuity_metrics`). With several
    `config.multipliers` the last three (and `num_achievable`) are given per
    multiplier as `<name>_x<m>` (e.g. `kl_adjacent_x0.1`).

    Pure and jittable (close over the static arguments:
    `jax.jit(lambda p, k: evaluate_full(env, act, dist, p, k))`). `with_grids=True` returns
    `(flat, grids)` with `grids[m]` the `continuity_metrics` dict of multiplier m.
    """
    k_eval, k_goal = jax.random.split(key)
    ep = rollout_with_goals(env, act, params, k_eval, None, num_episodes=config.num_episodes, trajectory=False)
    out = dict(episode_summary(ep))
    ach = achievable_goals(env, act, params, k_goal, config.num_goals, config.max_tries)
    out["achievable_tries"] = ach["tries"].astype(jnp.float32)
    grids = {}
    for m in config.multipliers:
        grid = Grid(m, config.size, config.dims, config.goal_batch, config.kl_direction)
        cm = continuity_metrics(env, act, policy_dist, params, ach["goals"], ach["mask"], ach["reset_keys"], grid)
        grids[m] = cm
        sfx = "" if len(config.multipliers) == 1 else f"_x{m:g}"
        for k in ("num_achievable", "kl_adjacent", "return_gap", "adjacent_success_rate"):
            out[k + sfx] = cm[k]
    out = {k: jnp.asarray(v, jnp.float32) for k, v in out.items()}
    return (out, grids) if with_grids else out
