"""The evaluation's metrics, defined once for both paths that compute them: the run loop's
batched `msr_jax.eval.evaluator.Evaluator` and the slow reference path (`msr_jax.eval.reference`,
the tests' oracle), so a metric changes in one place.

- `scan_episodes`: one episode in each env of a batched state (return, success, length,
  optionally the trajectory); `episode_summary`: success rate, J(π), episode length.
- `grid_axes` / `adjacent_grid`: the size × size grid of goals g + ε over two goal dims.
- `cell_kl`: D_KL per grid cell over the states of a goal's trajectory, in either of
  `KL_DIRECTIONS`; `grid_summary`: the grids and their means over the achievable goals;
  `worst_summary`: the same means for each goal's worst-case neighbour (`msr_jax.worst_case`).
- `nan_mean_std`: a metric's mean and std over seeds, as summary.json and the tables give them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from msr_jax.distributions import gaussian_kl

KL_DIRECTIONS = ("perturbed||clean", "clean||perturbed")


@dataclasses.dataclass(frozen=True)
class Grid:
    """The adjacent grid around a goal: ±multiplier·δ over `size` × `size` cells in goal dims `dims`
    (default the spec's), the goals run `goal_batch` at a time, and the KL's direction."""

    multiplier: float = 1.0
    size: int = 11
    dims: tuple | None = None
    goal_batch: int = 10
    kl_direction: str = "perturbed||clean"


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """What the final evaluation measures, and at which sizes."""

    num_episodes: int = 1000  # sampled goals per seed: success and J(π)
    num_goals: int = 100  # achievable goals per seed whose adjacent grids are measured (0: none)
    multipliers: Sequence[float] = (1.0,)  # grid half-widths, in success thresholds
    size: int = 11  # grid cells per side
    goal_batch: int = 10
    max_tries: int | None = None  # candidate goals tried for achievable ones (default 10 per goal)
    batch: int | None = None  # episodes per rollout call of the Evaluator (default its DEFAULT_BATCH)
    dims: tuple | None = None  # the goal dims the grid spans (default the env's)
    kl_direction: str = "perturbed||clean"
    worst_steps: int = 0  # the worst-case search's ascent steps (0: the grid alone)
    worst_restarts: int = 4
    return_attack: bool | None = None  # None: where the env is differentiable as simulated


# --------------------------------------------------------------------------- episodes


def scan_episodes(env, act: Callable, params, state, trajectory: bool = False):
    """One episode in each env of the batched `state`, `env.max_episode_steps` steps.

    Success counts the steps taken, not a goal that already holds at reset.
    """
    B = state.reward.shape[0]

    def step(carry, _):
        state, alive, ret, success, length = carry
        nxt = env.step(state, act(params, state.obs, state.desired_goal))
        out = (state.obs, alive) if trajectory else None
        ret = ret + jnp.where(alive, nxt.reward, 0.0)
        success = success | (alive & nxt.success)
        length = length + alive.astype(jnp.int32)
        alive = alive & ~nxt.done
        return (nxt, alive, ret, success, length), out

    zeros = jnp.zeros(B)
    init = (state, jnp.ones(B, bool), zeros, zeros.astype(bool), zeros.astype(jnp.int32))
    (_, _, ret, success, length), traj = jax.lax.scan(step, init, None, length=env.max_episode_steps)
    out = {"return": ret, "success": success, "length": length}
    if trajectory:
        out["obs"], out["alive"] = traj  # [T, B, obs_dim], [T, B]
    return out


def episode_summary(ep: dict) -> dict:
    return {
        "success_rate": ep["success"].astype(jnp.float32).mean(),
        "return_mean": ep["return"].mean(),
        "episode_length": ep["length"].astype(jnp.float32).mean(),
    }


# --------------------------------------------------------------------------- adjacent goals


def grid_axes(spec, multiplier=1.0, size: int = 11, dims: Sequence[int] | None = None) -> jax.Array:
    """`[2, size]`: the offsets along each of the two grid dims, linspace(−ε, +ε, size)
    with ε = multiplier·δ of that dim (spacing ε/5 for size 11)."""
    dims = tuple(spec.grid_dims if dims is None else dims)
    delta = jnp.asarray(spec.distance_threshold, jnp.float32)[jnp.asarray(dims)]
    eps = jnp.asarray(multiplier, jnp.float32) * delta
    return eps[:, None] * jnp.linspace(-1.0, 1.0, size, dtype=jnp.float32)[None, :]


def adjacent_grid(goal: jax.Array, spec, multiplier=1.0, size: int = 11, dims: Sequence[int] | None = None):
    """The size × size adjacent goals of `goal` `[G]` over two goal dims.

    Offsets are linspace(−ε, +ε, size) per grid dim (ε = multiplier·δ of that
    dim, spacing ε/5 for the paper's size 11); the other dims are unchanged; the
    perturbed goals are clipped to the goal box.

    Returns:
      goals `[size*size, G]`, cell (i, j) at row i*size + j, offset axes[0][i]
      on `dims[0]` and axes[1][j] on `dims[1]`; offsets `[size*size, 2]`, the
      unclipped offsets of each cell on the two dims.
    """
    dims = tuple(spec.grid_dims if dims is None else dims)
    if len(dims) != 2:
        raise ValueError(f"adjacent_grid: need two grid dims, got {dims}")
    ax = grid_axes(spec, multiplier, size, dims)
    o0, o1 = jnp.meshgrid(ax[0], ax[1], indexing="ij")
    offsets = jnp.stack([o0.reshape(-1), o1.reshape(-1)], axis=-1)
    goal = jnp.asarray(goal, jnp.float32)
    goals = jnp.broadcast_to(goal, (size * size, goal.shape[-1]))
    goals = goals.at[:, dims[0]].add(offsets[:, 0]).at[:, dims[1]].add(offsets[:, 1])
    low = jnp.asarray(spec.goal_low, jnp.float32)
    high = jnp.asarray(spec.goal_high, jnp.float32)
    return jnp.clip(goals, low, high), offsets


# --------------------------------------------------------------------------- continuity


def cell_kl(policy_dist: Callable, params, obs, alive, goals, grid, kl_direction: str = "perturbed||clean"):
    """D_KL per grid cell `[gb, C]`, averaged over the states each goal's policy acted in.

    `obs` `[T, gb, D]` and `alive` `[T, gb]`: the trajectories on `goals` `[gb, G]`;
    `grid` `[gb, C, G]`: their adjacent goals."""
    T, gb, C = obs.shape[0], goals.shape[0], grid.shape[1]

    def flat_dist(o, g):
        lead = o.shape[:-1]
        m, ls = policy_dist(params, o.reshape(-1, o.shape[-1]), g.reshape(-1, g.shape[-1]))
        return m.reshape(*lead, m.shape[-1]), ls.reshape(*lead, ls.shape[-1])

    m0, s0 = flat_dist(obs, jnp.broadcast_to(goals, (T,) + goals.shape))  # [T, gb, A]
    obs_c = jnp.broadcast_to(obs[:, :, None, :], (T, gb, C, obs.shape[-1]))
    m1, s1 = flat_dist(obs_c, jnp.broadcast_to(grid, (T,) + grid.shape))  # [T, gb, C, A]
    m0, s0 = m0[:, :, None], s0[:, :, None]
    kl = gaussian_kl(m1, s1, m0, s0) if kl_direction == "perturbed||clean" else gaussian_kl(m0, s0, m1, s1)
    w = alive.astype(jnp.float32)[:, :, None]
    return (kl * w).sum(0) / jnp.maximum(w.sum(0), 1.0)


def worst_summary(kl, gap, succ, valid) -> dict:
    """The worst-case neighbour's means over the goals `valid` `[n]` that count: its KL, the
    return gap g + ε* against g, and the share of goals whose worst neighbour still succeeds."""
    w = valid.astype(jnp.float32)
    denom = jnp.where(w.sum() > 0, w.sum(), jnp.nan)
    return {"kl_worst": (w * kl).sum() / denom, "return_gap_worst": (w * gap).sum() / denom,
            "worst_adjacent_success_rate": (w * succ).sum() / denom}


def grid_summary(kl, gap, succ, valid, axes, size: int) -> dict:
    """The `continuity_metrics` dict from per-goal, per-cell `[n, C]` KL, return gap and
    success, and the goals `valid` `[n]` that count."""
    w = valid.astype(jnp.float32)
    count = w.sum()
    denom = jnp.where(count > 0, count, jnp.nan)

    def grid_mean(a):
        return ((w[:, None] * a).sum(0) / denom).reshape(size, size)

    grids = {"kl": grid_mean(kl), "return_gap": grid_mean(gap), "success": grid_mean(succ)}
    return {
        "grids": grids,
        "axes": axes,
        "kl_adjacent": grids["kl"].mean(),
        "return_gap": grids["return_gap"].mean(),
        "adjacent_success_rate": grids["success"].mean(),
        "num_achievable": count,
        "valid": valid,
    }


# --------------------------------------------------------------------------- over seeds


def nan_mean_std(v) -> tuple[float, float]:
    """Mean and population std over seeds, ignoring NaN (a seed with no finished episode); NaN if none."""
    v = np.asarray(v, np.float64)
    if not np.isfinite(v).any():
        return float("nan"), float("nan")
    return float(np.nanmean(v)), float(np.nanstd(v))
