"""GC-SAC and HER (SAC + hindsight relabelling), with or without MSR on the actor.

`make_train(cfg, env)` returns an `Agent` of pure functions:
`init(rng) -> TrainState`, `train_chunk(state) -> (state, metrics)` (one
`lax.scan` over vector env steps, each followed by `updates_per_step`
gradient steps) and `train(rng)`, the whole run as one function. Every one of
them can be `jax.vmap`ped over seeds (and over the traced MSR hyper-parameters
in `TrainState.msr_hp`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs.core import AutoResetGoalEnv, GoalEnv, State
from msr_jax import replay
from msr_jax.agents.common import (
    Agent,
    EpisodeStats,
    check_positive,
    chunk_layout,
    msr_hparams,
    msr_term,
    validate_msr_epsilon,
    whole_run,
)
from msr_jax.msr import MSRConfig
from msr_jax.networks import SquashedGaussianActor, TwinQNetwork, tanh_gaussian_sample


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
    activation: str = "relu"
    init_alpha: float = 1.0
    target_entropy: float | None = None  # None: −action_dim
    her: bool = False
    her_ratio: float = 0.8  # "future" with k = 4
    msr: MSRConfig = MSRConfig()

    def __post_init__(self):
        check_positive(self, "num_envs", "total_steps", "chunk_steps", "batch_size", "buffer_size",
                       "updates_per_step", "lr", "init_alpha")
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
        if not self.hidden or any(h <= 0 for h in self.hidden):
            raise ValueError(f"SACConfig.hidden: needs positive layer widths, got {self.hidden}")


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


def make_train(cfg: SACConfig, env: GoalEnv) -> Agent:
    validate_msr_epsilon(cfg.msr, env.goal_dim)
    env = AutoResetGoalEnv(env)
    E = cfg.num_envs
    steps_per_chunk, num_chunks = chunk_layout(cfg.total_steps, E, cfg.chunk_steps)
    capacity = max(1, cfg.buffer_size // E)
    target_entropy = -float(env.action_dim) if cfg.target_entropy is None else cfg.target_entropy

    box = (env.spec.goal_low, env.spec.goal_high)
    actor = SquashedGaussianActor(env.action_dim, cfg.hidden, cfg.activation, goal_box=box)
    critic = TwinQNetwork(cfg.hidden, cfg.activation, goal_box=box)
    actor_tx, q_tx, alpha_tx = (optax.adam(cfg.lr) for _ in range(3))

    def policy_dist(params, obs, goal):
        return actor.apply(params, obs, goal)

    def act(params, obs, goal):
        return jnp.tanh(policy_dist(params, obs, goal)[0])

    def sample_batch(buffer, key):
        if not cfg.her:
            return replay.sample_uniform(buffer, key, cfg.batch_size)
        return replay.sample_her(
            buffer, key, cfg.batch_size,
            horizon=env.max_episode_steps, relabel_ratio=cfg.her_ratio,
            compute_reward=env.compute_reward, is_success=env.is_success,
            terminate_on_success=env.terminate_on_success,
        )

    def init(rng, msr_hp=None) -> TrainState:
        rng, k_env, k_actor, k_q = jax.random.split(rng, 4)
        env_state = env.reset(jax.random.split(k_env, E))
        obs, goal = env_state.obs, env_state.desired_goal
        actor_params = actor.init(k_actor, obs, goal)
        q_params = critic.init(k_q, obs, goal, jnp.zeros((E, env.action_dim)))
        log_alpha = jnp.log(jnp.float32(cfg.init_alpha))
        example = replay.Transition(
            obs=obs, desired_goal=goal, action=jnp.zeros((E, env.action_dim)),
            reward=jnp.zeros(E), terminated=jnp.zeros(E, bool), next_obs=obs,
            next_achieved_goal=env_state.achieved_goal, success=jnp.zeros(E, bool),
            episode_end=jnp.zeros(E, bool),
        )
        return TrainState(
            actor_params=actor_params, q_params=q_params, q_target=q_params, log_alpha=log_alpha,
            actor_opt=actor_tx.init(actor_params), q_opt=q_tx.init(q_params),
            alpha_opt=alpha_tx.init(log_alpha),
            buffer=replay.init(example, capacity), env_state=env_state,
            stats=EpisodeStats.zeros(E),
            msr_hp=msr_hparams(cfg.msr, env.spec) if msr_hp is None else msr_hp,
            rng=rng, step=jnp.int32(0), updates=jnp.int32(0),
        )

    def update(ts: TrainState, key):
        k_batch, k_next, k_pi, k_msr = jax.random.split(key, 4)
        b = sample_batch(ts.buffer, k_batch)
        alpha = jnp.exp(ts.log_alpha)

        # Critic: soft Bellman target from the target twins; no bootstrap past a termination.
        mean, log_std = policy_dist(ts.actor_params, b.next_obs, b.desired_goal)
        next_action, next_logp = tanh_gaussian_sample(k_next, mean, log_std)
        q_next = critic.apply(ts.q_target, b.next_obs, b.desired_goal, next_action)
        target = jax.lax.stop_gradient(
            soft_q_target(b.reward, b.terminated, q_next, next_logp, alpha, cfg.gamma))

        def q_loss_fn(qp):
            q = critic.apply(qp, b.obs, b.desired_goal, b.action)
            return 0.5 * ((q - target[None]) ** 2).sum(axis=0).mean(), q.mean()

        (q_loss, q_mean), q_grads = jax.value_and_grad(q_loss_fn, has_aux=True)(ts.q_params)
        q_upd, q_opt = q_tx.update(q_grads, ts.q_opt, ts.q_params)
        q_params = optax.apply_updates(ts.q_params, q_upd)

        # Actor: L_RL + L_MSR (MSR on the same, possibly relabelled, goals).
        def actor_loss_fn(ap):
            reg, info, clean = msr_term(cfg.msr, ts.msr_hp, env.spec, policy_dist, ap, b.obs, b.desired_goal, k_msr)
            m, ls = clean if clean is not None else policy_dist(ap, b.obs, b.desired_goal)
            a, logp = tanh_gaussian_sample(k_pi, m, ls)
            q = critic.apply(q_params, b.obs, b.desired_goal, a).min(axis=0)
            rl = (alpha * logp - q).mean()
            return rl + reg, (rl, logp, info)

        (_, (actor_rl, logp, msr_info)), a_grads = jax.value_and_grad(actor_loss_fn, has_aux=True)(
            ts.actor_params
        )
        a_upd, actor_opt = actor_tx.update(a_grads, ts.actor_opt, ts.actor_params)
        actor_params = optax.apply_updates(ts.actor_params, a_upd)

        # Temperature: drive the policy entropy towards the target.
        entropy_gap = jax.lax.stop_gradient(logp + target_entropy).mean()
        alpha_grad = -entropy_gap  # d/dlogα of −logα·(logπ + H̄)
        al_upd, alpha_opt = alpha_tx.update(alpha_grad, ts.alpha_opt, ts.log_alpha)
        log_alpha = optax.apply_updates(ts.log_alpha, al_upd)

        q_target = optax.incremental_update(q_params, ts.q_target, cfg.tau)
        ts = ts.replace(
            actor_params=actor_params, q_params=q_params, q_target=q_target, log_alpha=log_alpha,
            actor_opt=actor_opt, q_opt=q_opt, alpha_opt=alpha_opt, updates=ts.updates + 1,
        )
        metrics = {"q_loss": q_loss, "q_mean": q_mean, "actor_loss": actor_rl, "alpha": alpha,
                   "entropy": -logp.mean(), **msr_info}
        return ts, metrics

    zero_metrics = {k: jnp.float32(0.0) for k in
                    ("q_loss", "q_mean", "actor_loss", "alpha", "entropy", "msr_loss", "msr_kl", "msr_active")}

    def env_step(ts: TrainState, _):
        rng, k_act, k_reset, k_upd = jax.random.split(ts.rng, 4)
        s = ts.env_state
        mean, log_std = policy_dist(ts.actor_params, s.obs, s.desired_goal)
        policy_action, _ = tanh_gaussian_sample(k_act, mean, log_std)
        random_action = jax.random.uniform(k_act, policy_action.shape, minval=-1.0, maxval=1.0)
        warmup = ts.step * E < cfg.learning_starts
        action = jnp.where(warmup, random_action, policy_action)

        nxt = env.step(s, action, jax.random.split(k_reset, E))
        transition = replay.Transition(
            obs=s.obs, desired_goal=s.desired_goal, action=action, reward=nxt.reward,
            terminated=nxt.terminated, next_obs=nxt.final_obs,
            next_achieved_goal=nxt.final_achieved_goal, success=nxt.success, episode_end=nxt.done,
        )
        ts = ts.replace(
            buffer=replay.add(ts.buffer, transition), env_state=nxt, rng=rng, step=ts.step + 1,
            stats=ts.stats.record(nxt.reward, nxt.done, nxt.success),
        )

        def learn(ts):
            keys = jax.random.split(k_upd, cfg.updates_per_step)
            ts, m = jax.lax.scan(update, ts, keys)
            return ts, jax.tree.map(jnp.mean, m)

        ready = (ts.step * E >= cfg.learning_starts) & (ts.buffer.count * E >= cfg.batch_size)
        ts, metrics = jax.lax.cond(ready, learn, lambda ts: (ts, zero_metrics), ts)
        return ts, (metrics, ready)

    def train_chunk(ts: TrainState):
        ts = ts.replace(stats=ts.stats.new_chunk())
        ts, (metrics, ready) = jax.lax.scan(env_step, ts, None, length=steps_per_chunk)
        # Average the losses over the steps that learned.
        w = ready.astype(jnp.float32)
        metrics = jax.tree.map(lambda m: (m * w).sum() / jnp.maximum(w.sum(), 1.0), metrics)
        metrics.update(ts.stats.summary())
        metrics["env_steps"] = ts.step * E
        return ts, metrics

    return Agent(
        init=init, train_chunk=train_chunk, train=whole_run(init, train_chunk, num_chunks), num_chunks=num_chunks,
        steps_per_chunk=steps_per_chunk * E, policy_dist=policy_dist, act=act,
        params_of=lambda ts: ts.actor_params,
    )
