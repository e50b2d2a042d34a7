"""GC-SAC and HER (SAC + hindsight relabelling), with or without MSR on the actor.

`make_train(cfg, env)` returns an `Agent` of pure functions:
`init(rng) -> TrainState` and `train_chunk(state) -> (state, metrics)` (one
`lax.scan` over vector env steps, each followed by `updates_per_step`
gradient steps). Both can be `jax.vmap`ped over seeds (and over the traced MSR
hyper-parameters in `TrainState.msr_hp`). The pieces below are module-level
functions of a `SAC` (the config, env and networks they close over).
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs.core import AutoResetGoalEnv, GoalEnv, State
from msr_jax import replay
from msr_jax.agents.common import (
    Agent,
    EpisodeStats,
    add_msr_grad,
    check_config,
    check_positive,
    chunk_layout,
    env_axes,
    fit_chunk,
    msr_hparams,
    validate_msr_epsilon,
)
from msr_jax.distributions import tanh_gaussian_sample
from msr_jax.msr import MSRConfig
from msr_jax.networks import Activation, SquashedGaussianActor, TwinQNetwork


@dataclasses.dataclass(frozen=True)
class SACConfig:
    num_envs: int = 16
    total_steps: int = 100_000  # env steps, all envs together
    chunk_steps: int = 5_000  # env steps per jitted chunk (logging granularity)
    batch_size: int = 256
    buffer_size: int = 200_000  # transitions, all envs together
    learning_starts: int = 1_000  # env steps of uniform random actions before learning
    updates_per_step: int = 1  # gradient steps per vector env step
    gamma: float = 0.95
    tau: float = 0.005
    lr: float = 3e-4
    hidden: tuple[int, ...] = (256, 256)
    activation: Activation = "relu"
    init_alpha: float = 1.0
    target_entropy: float | None = None  # None: −action_dim
    her: bool = False
    her_ratio: float = 0.8  # "future" with k = 4
    msr: MSRConfig = MSRConfig()

    def __post_init__(self):
        check_config(self, ("gamma", "tau", "lr", "init_alpha", "target_entropy", "her_ratio"),
                     ("num_envs", "total_steps", "chunk_steps", "batch_size", "buffer_size", "learning_starts",
                      "updates_per_step"))
        check_positive(self, "num_envs", "total_steps", "chunk_steps", "batch_size", "buffer_size",
                       "updates_per_step", "lr", "init_alpha")
        fit_chunk(self)
        if self.learning_starts < 0:
            raise ValueError(f"SACConfig.learning_starts: must be >= 0, got {self.learning_starts}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"SACConfig.gamma: must be in [0, 1), got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"SACConfig.tau: must be in (0, 1], got {self.tau}")
        if not 0.0 <= self.her_ratio <= 1.0:
            raise ValueError(f"SACConfig.her_ratio: must be in [0, 1], got {self.her_ratio}")
        if self.buffer_size < self.num_envs:
            raise ValueError(f"SACConfig.buffer_size: must be >= num_envs ({self.num_envs}), got {self.buffer_size}")
        if self.batch_size > self.buffer_size:
            raise ValueError(
                f"SACConfig.batch_size: must be <= buffer_size ({self.buffer_size}), got {self.batch_size}"
            )

    def with_num_envs(self, num_envs: int) -> SACConfig:
        return dataclasses.replace(self, num_envs=num_envs)


@struct.dataclass
class TrainState:
    actor_params: dict
    q_params: dict
    q_target: dict
    log_alpha: jax.Array
    actor_opt: optax.OptState
    q_opt: optax.OptState
    alpha_opt: optax.OptState
    buffer: replay.ReplayBuffer
    env_state: State
    stats: EpisodeStats
    msr_hp: dict
    rng: jax.Array
    step: jax.Array  # vector env steps taken
    updates: jax.Array  # gradient steps taken


def soft_q_target(reward, terminated, q_next, next_logp, alpha, gamma):
    """The soft Bellman target r + γ (1 − terminated) (min_k Q'_k(s', a') − α log π(a'|s')).

    `q_next` stacks the target twins on axis 0 (clipped double Q). A time-limit cut is not a
    termination, so it bootstraps like any other step.
    """
    return reward + gamma * (1.0 - terminated) * (q_next.min(axis=0) - alpha * next_logp)


class SAC(NamedTuple):
    """What the SAC pieces close over: the config, the auto-resetting env, the networks."""

    cfg: SACConfig
    env: AutoResetGoalEnv
    actor: SquashedGaussianActor
    critic: TwinQNetwork
    tx: optax.GradientTransformation  # Adam, for the actor, the twin critic and log α alike
    target_entropy: float
    steps_per_chunk: int  # vector env steps

    def policy_dist(self, params, obs, goal):
        return self.actor.apply(params, obs, goal)

    def act(self, params, obs, goal):
        return jnp.tanh(self.policy_dist(params, obs, goal)[0])


ZERO_METRICS = ("q_loss", "q_mean", "actor_loss", "alpha", "entropy", "msr_loss", "msr_kl", "msr_active")


def init(sac: SAC, rng, msr_hp=None) -> TrainState:
    cfg, env, E = sac.cfg, sac.env, sac.cfg.num_envs
    rng, k_env, k_actor, k_q = jax.random.split(rng, 4)
    env_state = env.reset(jax.random.split(k_env, E))
    obs, goal = env_state.obs, env_state.desired_goal
    actor_params = sac.actor.init(k_actor, obs, goal)
    q_params = sac.critic.init(k_q, obs, goal, jnp.zeros((E, env.action_dim)))
    log_alpha = jnp.log(jnp.float32(cfg.init_alpha))
    example = replay.Transition(
        obs=obs, desired_goal=goal, action=jnp.zeros((E, env.action_dim)),
        reward=jnp.zeros(E), terminated=jnp.zeros(E, bool), next_obs=obs,
        next_achieved_goal=env_state.achieved_goal, success=jnp.zeros(E, bool),
        episode_end=jnp.zeros(E, bool), info=env.termination_info(env_state),
    )
    return TrainState(
        actor_params=actor_params, q_params=q_params, q_target=q_params, log_alpha=log_alpha,
        actor_opt=sac.tx.init(actor_params), q_opt=sac.tx.init(q_params), alpha_opt=sac.tx.init(log_alpha),
        buffer=replay.init(example, max(1, cfg.buffer_size // E)), env_state=env_state,
        stats=EpisodeStats.zeros(E),
        msr_hp=msr_hparams(cfg.msr, env.spec) if msr_hp is None else msr_hp,
        rng=rng, step=jnp.int32(0), updates=jnp.int32(0),
    )


def sample_batch(sac: SAC, buffer, key) -> replay.Transition:
    cfg, env = sac.cfg, sac.env
    if not cfg.her:
        return replay.sample_uniform(buffer, key, cfg.batch_size)
    return replay.sample_her(buffer, key, cfg.batch_size, horizon=env.max_episode_steps,
                             relabel_ratio=cfg.her_ratio, relabel=env.relabel)


def critic_update(sac: SAC, ts: TrainState, b: replay.Transition, alpha, key):
    """One step on the twin critic towards the soft Bellman target of the target twins
    (no bootstrap past a termination): (q_params, q_opt, q_loss, q_mean)."""
    mean, log_std = sac.policy_dist(ts.actor_params, b.next_obs, b.desired_goal)
    next_action, next_logp = tanh_gaussian_sample(key, mean, log_std)
    q_next = sac.critic.apply(ts.q_target, b.next_obs, b.desired_goal, next_action)
    target = jax.lax.stop_gradient(soft_q_target(b.reward, b.terminated, q_next, next_logp, alpha, sac.cfg.gamma))

    def q_loss_fn(qp):
        q = sac.critic.apply(qp, b.obs, b.desired_goal, b.action)
        return 0.5 * ((q - target[None]) ** 2).sum(axis=0).mean(), q.mean()

    (q_loss, q_mean), grads = jax.value_and_grad(q_loss_fn, has_aux=True)(ts.q_params)
    upd, q_opt = sac.tx.update(grads, ts.q_opt, ts.q_params)
    return optax.apply_updates(ts.q_params, upd), q_opt, q_loss, q_mean


def actor_update(sac: SAC, ts: TrainState, b: replay.Transition, q_params, alpha, k_pi, k_msr):
    """One step on L_RL + L_MSR (MSR on the same, possibly relabelled, goals):
    (actor_params, actor_opt, L_RL, log π of the sampled actions, MSR diagnostics)."""

    def rl_loss(ap):
        m, ls = sac.policy_dist(ap, b.obs, b.desired_goal)
        a, logp = tanh_gaussian_sample(k_pi, m, ls)
        q = sac.critic.apply(q_params, b.obs, b.desired_goal, a).min(axis=0)
        return (alpha * logp - q).mean(), logp

    (rl, logp), grads = jax.value_and_grad(rl_loss, has_aux=True)(ts.actor_params)
    grads, info = add_msr_grad(sac.cfg.msr, ts.msr_hp, sac.env.spec, sac.policy_dist, ts.actor_params,
                               (b.obs, b.desired_goal), k_msr, grads)
    upd, actor_opt = sac.tx.update(grads, ts.actor_opt, ts.actor_params)
    return optax.apply_updates(ts.actor_params, upd), actor_opt, rl, logp, info


def update(sac: SAC, ts: TrainState, key):
    """One gradient step of the critic, the actor and the temperature, then Polyak."""
    k_batch, k_next, k_pi, k_msr = jax.random.split(key, 4)
    b = sample_batch(sac, ts.buffer, k_batch)
    alpha = jnp.exp(ts.log_alpha)
    q_params, q_opt, q_loss, q_mean = critic_update(sac, ts, b, alpha, k_next)
    actor_params, actor_opt, actor_rl, logp, msr_info = actor_update(sac, ts, b, q_params, alpha, k_pi, k_msr)
    # Temperature: drive the policy entropy towards the target.
    entropy_gap = jax.lax.stop_gradient(logp + sac.target_entropy).mean()
    alpha_grad = -entropy_gap  # d/dlogα of −logα·(logπ + H̄)
    al_upd, alpha_opt = sac.tx.update(alpha_grad, ts.alpha_opt, ts.log_alpha)
    ts = ts.replace(
        actor_params=actor_params, q_params=q_params, q_target=optax.incremental_update(q_params, ts.q_target,
                                                                                          sac.cfg.tau),
        log_alpha=optax.apply_updates(ts.log_alpha, al_upd),
        actor_opt=actor_opt, q_opt=q_opt, alpha_opt=alpha_opt, updates=ts.updates + 1,
    )
    return ts, {"q_loss": q_loss, "q_mean": q_mean, "actor_loss": actor_rl, "alpha": alpha,
                "entropy": -logp.mean(), **msr_info}


def env_step(sac: SAC, ts: TrainState, _):
    """One vector env step into the buffer, then `updates_per_step` gradient steps once
    learning has started (uniform random actions before `learning_starts`)."""
    cfg, E = sac.cfg, sac.cfg.num_envs
    rng, k_act, k_reset, k_upd = jax.random.split(ts.rng, 4)
    s = ts.env_state
    mean, log_std = sac.policy_dist(ts.actor_params, s.obs, s.desired_goal)
    policy_action, _ = tanh_gaussian_sample(k_act, mean, log_std)
    random_action = jax.random.uniform(k_act, policy_action.shape, minval=-1.0, maxval=1.0)
    action = jnp.where(ts.step * E < cfg.learning_starts, random_action, policy_action)

    nxt = sac.env.step(s, action, jax.random.split(k_reset, E))
    transition = replay.Transition(
        obs=s.obs, desired_goal=s.desired_goal, action=action, reward=nxt.reward,
        terminated=nxt.terminated, next_obs=nxt.final_obs,
        next_achieved_goal=nxt.final_achieved_goal, success=nxt.success, episode_end=nxt.done,
        info=sac.env.termination_info(nxt),
    )
    ts = ts.replace(
        buffer=replay.add(ts.buffer, transition), env_state=nxt, rng=rng, step=ts.step + 1,
        stats=ts.stats.record(nxt.reward, nxt.done, nxt.success),
    )

    def learn(ts):
        ts, m = jax.lax.scan(partial(update, sac), ts, jax.random.split(k_upd, cfg.updates_per_step))
        return ts, jax.tree.map(jnp.mean, m)

    zeros = {k: jnp.float32(0.0) for k in ZERO_METRICS}
    ready = (ts.step * E >= cfg.learning_starts) & (ts.buffer.count * E >= cfg.batch_size)
    ts, metrics = jax.lax.cond(ready, learn, lambda ts: (ts, zeros), ts)
    return ts, (metrics, ready)


def train_chunk(sac: SAC, ts: TrainState):
    ts = ts.replace(stats=ts.stats.new_chunk())
    ts, (metrics, ready) = jax.lax.scan(partial(env_step, sac), ts, None, length=sac.steps_per_chunk)
    # Average the losses over the steps that learned.
    w = ready.astype(jnp.float32)
    metrics = jax.tree.map(lambda m: (m * w).sum() / jnp.maximum(w.sum(), 1.0), metrics)
    metrics.update(ts.stats.summary())
    metrics["env_steps"] = ts.step * sac.cfg.num_envs
    return ts, metrics


def make_train(cfg: SACConfig, env: GoalEnv) -> Agent:
    validate_msr_epsilon(cfg.msr, env.goal_dim)
    env = AutoResetGoalEnv(env)
    steps_per_chunk, num_chunks = chunk_layout(cfg.total_steps, cfg.num_envs, cfg.chunk_steps)
    box = env.spec.network_goal_box
    sac = SAC(
        cfg=cfg, env=env,
        actor=SquashedGaussianActor(env.action_dim, cfg.hidden, cfg.activation, goal_box=box),
        critic=TwinQNetwork(cfg.hidden, cfg.activation, goal_box=box),
        tx=optax.adam(cfg.lr),
        target_entropy=-float(env.action_dim) if cfg.target_entropy is None else cfg.target_entropy,
        steps_per_chunk=steps_per_chunk,
    )
    return Agent(
        init=partial(init, sac), train_chunk=partial(train_chunk, sac), num_chunks=num_chunks,
        steps_per_chunk=steps_per_chunk * cfg.num_envs, policy_dist=sac.policy_dist, act=sac.act,
        params_of=lambda ts: ts.actor_params, msr=cfg.msr.enabled, num_envs=cfg.num_envs, env_axes=_env_axes,
        host_mesh=env.mesh,
    )


def _env_axes(ts: TrainState):
    """`common.env_axes`, and the replay storage `[C, E, ...]` split on its env axis."""
    axes = env_axes(ts)
    return axes.replace(buffer=axes.buffer.replace(data=jax.tree.map(lambda _: 1, ts.buffer.data)))
