"""The run's final evaluation: its sizes from the run config and the machine, and the call.

Where a config leaves a size to the machine (None), the shape's default decides
(`msr_jax.runner.devices.DEVICE_DEFAULTS`, listed in docs/devices.md).
"""

from __future__ import annotations

import jax
import numpy as np

from msr_jax.eval.evaluator import EvalConfig, Evaluator
from msr_jax.runner import signals
from msr_jax.runner.config import RunConfig
from msr_jax.runner.devices import device_defaults
from msr_jax.runner.progress import Reporter


def worst_case_steps(cfg: RunConfig) -> int:
    """--worst-case-steps, or where a config leaves it to the machine (None: a config.json
    written before the shape chose it) this machine's (`DEVICE_DEFAULTS`)."""
    return device_defaults().worst_case_steps if cfg.worst_case_steps is None else cfg.worst_case_steps


def eval_batch(cfg: RunConfig) -> int:
    """--eval-batch, or this machine's where the config leaves it (None)."""
    return device_defaults().eval_batch if cfg.eval_batch is None else cfg.eval_batch


def eval_compile(cfg: RunConfig) -> str:
    """--eval-compile, or this machine's where the config leaves it (None)."""
    return device_defaults().eval_compile if cfg.eval_compile is None else cfg.eval_compile


def return_attack(cfg: RunConfig, env) -> bool:
    """Whether the final evaluation runs the return attack after the worst-case search: --return-attack
    on, or auto where the env runs it by default (`GoalEnv.attack_by_default`: pure JAX episodes)."""
    return cfg.return_attack == "on" or (cfg.return_attack == "auto" and env.attack_by_default)


def final_evaluator(agent, env, cfg: RunConfig) -> Evaluator:
    """The Evaluator of the run's final evaluation (its periodic one is `resized` from it)."""
    config = EvalConfig(num_episodes=cfg.eval_episodes, num_goals=cfg.continuity_goals,
                        multipliers=env.spec.grid_multipliers, size=cfg.continuity_grid, kl_direction=cfg.kl_direction,
                        worst_steps=worst_case_steps(cfg), worst_restarts=cfg.worst_case_restarts,
                        batch=eval_batch(cfg), return_attack=return_attack(cfg, env))
    return Evaluator(env, agent.act, agent.policy_dist, config)


def final_evaluation(agent, env, cfg: RunConfig, final: Evaluator, chunk_s: list, params, keys, rep: Reporter):
    """(results per seed, the adjacent grids) of the deterministic policies `params` on `keys`, its
    size and an estimate of its time shown first (`chunk_s`: the chunks trained here, in seconds);
    Ctrl-C stops it in one line (the state is saved)."""
    T, episodes = env.max_episode_steps, final.planned_episodes
    # Host simulators bound training and evaluation alike, so the training rate predicts the
    # evaluation's time there; a JAX env evaluates far faster than it trains (no gradients).
    rate = agent.steps_per_chunk * cfg.num_seeds / np.mean(chunk_s) if chunk_s and env.host_pool else None
    est = "" if rate is None else f", about {episodes * T * cfg.num_seeds / rate / 60:.0f} min at the training rate"
    rep.phase("evaluating", info=f"{cfg.eval_episodes:,} episodes and {cfg.continuity_goals} achievable goals' "
                                 f"grids (up to {episodes:,} episodes of {T} steps per seed{est})")
    final.on_call = rep.step
    signals.phase("evaluating")
    results, grids = jax.device_get(final(params, keys))
    signals.check()
    rep.phase("writing results")
    signals.phase("writing results")
    return results, grids
