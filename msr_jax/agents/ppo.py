"""GC-PPO (and MSR-GC-PPO: L_MSR added to the loss of every minibatch).

One chunk = `rollouts_per_chunk` iterations of: collect `n_steps` from each of
`num_envs` envs, GAE, then `epochs` passes of shuffled minibatches. Rewards of
time-limit truncations are bootstrapped with γ·V(final obs), so a cut episode
is not mistaken for a terminated one.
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
from msr_jax.distributions import gaussian_entropy, gaussian_log_prob
from msr_jax.msr import MSRConfig
from msr_jax.networks import Activation, GaussianActor, ValueNetwork


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    num_envs: int = 64
    total_steps: int = 1_000_000
    chunk_steps: int = 65_536  # env steps per jitted chunk (a whole number of rollouts)
    n_steps: int = 64  # rollout length per env
    epochs: int = 5
    minibatch_size: int = 512
    gamma: float = 0.95
    gae_lambda: float = 0.95
    clip: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    max_grad_norm: float = 0.5
    lr: float = 3e-4
    anneal_lr: bool = False  # linear decay to 0 (the paper's VVC runs; its presets turn it on)
    hidden: tuple[int, ...] = (256, 256)
    activation: Activation = "tanh"
    log_std_init: float = 0.0
    use_sde: bool = False  # gSDE (networks.GaussianActor): state-dependent noise, drawn once per rollout
    normalize_advantage: bool = True
    msr: MSRConfig = MSRConfig()

    def __post_init__(self):
        check_config(self, ("gamma", "gae_lambda", "clip", "vf_coef", "ent_coef", "max_grad_norm", "lr",
                            "log_std_init"),
                     ("num_envs", "total_steps", "chunk_steps", "n_steps", "epochs", "minibatch_size"))
        check_positive(self, "num_envs", "total_steps", "chunk_steps", "n_steps", "epochs",
                       "minibatch_size", "lr", "clip", "max_grad_norm")
        fit_chunk(self)
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"PPOConfig.gamma: must be in [0, 1), got {self.gamma}")
        if not 0.0 <= self.gae_lambda <= 1.0:
            raise ValueError(f"PPOConfig.gae_lambda: must be in [0, 1], got {self.gae_lambda}")
        rollout = self.num_envs * self.n_steps
        if rollout % self.minibatch_size:
            raise ValueError(
                f"PPOConfig.minibatch_size: must divide num_envs*n_steps = {rollout}, got {self.minibatch_size}"
            )

    def with_num_envs(self, num_envs: int) -> PPOConfig:
        """This config on `num_envs` envs, with as many minibatches per rollout as before
        where that still splits the new rollout evenly (else one minibatch of it)."""
        batch = num_envs * self.n_steps
        if batch % self.minibatch_size == 0:
            return dataclasses.replace(self, num_envs=num_envs)
        per_rollout = self.num_envs * self.n_steps // self.minibatch_size  # >= 1: it divides the rollout
        minibatch = batch // per_rollout if batch % per_rollout == 0 else batch
        return dataclasses.replace(self, num_envs=num_envs, minibatch_size=minibatch)


@struct.dataclass
class TrainState:
    params: dict  # {"actor": ..., "critic": ...}
    opt_state: optax.OptState
    env_state: State
    stats: EpisodeStats
    msr_hp: dict
    rng: jax.Array
    step: jax.Array  # vector env steps taken
    updates: jax.Array  # minibatch gradient steps taken


@struct.dataclass
class Rollout:
    obs: jax.Array
    goal: jax.Array
    action: jax.Array
    log_prob: jax.Array
    value: jax.Array
    reward: jax.Array  # with the truncation bootstrap folded in
    done: jax.Array


def bootstrap_truncation(reward, terminated, truncated, final_value, gamma):
    """r + γ·V(s_final) where the episode was cut by the time limit but not terminated.

    The rollout then marks that step done like a termination, and GAE stops there, so the
    value beyond the cut enters through the reward instead.
    """
    cut = truncated & ~terminated
    return reward + gamma * jnp.where(cut, final_value, 0.0)


def gae(reward, value, done, last_value, gamma, lam):
    """Generalised advantage estimates and returns over a rollout of `[T, E]` arrays.

    δ_t = r_t + γ V_{t+1} (1 − d_t) − V_t,  A_t = δ_t + γ λ (1 − d_t) A_{t+1};
    `last_value` is V of the state after the last step. Returns (A, A + V).
    """

    def back(carry, x):
        adv_next, v_next = carry
        r, v, d = x
        nonterminal = 1.0 - d.astype(jnp.float32)
        delta = r + gamma * v_next * nonterminal - v
        adv = delta + gamma * lam * nonterminal * adv_next
        return (adv, v), adv

    _, adv = jax.lax.scan(back, (jnp.zeros_like(last_value), last_value), (reward, value, done), reverse=True)
    return adv, adv + value


class PPO(NamedTuple):
    """What the PPO pieces close over: the config, the auto-resetting env, the networks."""

    cfg: PPOConfig
    env: AutoResetGoalEnv
    actor: GaussianActor
    critic: ValueNetwork
    tx: optax.GradientTransformation
    rollouts_per_chunk: int
    num_minibatches: int

    def policy_dist(self, actor_params, obs, goal):
        return self.actor.apply(actor_params, obs, goal)

    def act(self, actor_params, obs, goal):
        return jnp.clip(self.policy_dist(actor_params, obs, goal)[0], -1.0, 1.0)

    def sample(self, actor_params, obs, goal, key, noise):
        """(action, mean, log_std) of the rollout's exploration: Gaussian noise, or with gSDE
        the features times this rollout's matrices `noise` [envs, features, actions]."""
        if noise is None:
            mean, log_std = self.policy_dist(actor_params, obs, goal)
            return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape), mean, log_std
        mean, log_std, features = self.actor.apply(actor_params, obs, goal, method="with_features")
        return mean + jnp.einsum("ei,eia->ea", features, noise), mean, log_std

    def sde_noise(self, actor_params, key):
        """This rollout's gSDE matrices W ~ N(0, σ²), one per env (None without gSDE)."""
        if not self.cfg.use_sde:
            return None
        sigma = jnp.exp(actor_params["params"]["log_std"])
        return sigma * jax.random.normal(key, (self.cfg.num_envs,) + sigma.shape)


def init(ppo: PPO, rng, msr_hp=None) -> TrainState:
    rng, k_env, k_a, k_c = jax.random.split(rng, 4)
    env_state = ppo.env.reset(jax.random.split(k_env, ppo.cfg.num_envs))
    obs, goal = env_state.obs, env_state.desired_goal
    params = {"actor": ppo.actor.init(k_a, obs, goal), "critic": ppo.critic.init(k_c, obs, goal)}
    return TrainState(
        params=params, opt_state=ppo.tx.init(params), env_state=env_state,
        stats=EpisodeStats.zeros(ppo.cfg.num_envs),
        msr_hp=msr_hparams(ppo.cfg.msr, ppo.env.spec) if msr_hp is None else msr_hp,
        rng=rng, step=jnp.int32(0), updates=jnp.int32(0),
    )


def collect(ppo: PPO, noise, ts: TrainState, _):
    """One vector env step of the rollout, with the time-limit bootstrap folded into the reward."""
    rng, k_act, k_reset = jax.random.split(ts.rng, 3)
    s = ts.env_state
    action, mean, log_std = ppo.sample(ts.params["actor"], s.obs, s.desired_goal, k_act, noise)
    log_prob = gaussian_log_prob(action, mean, log_std)
    value = ppo.critic.apply(ts.params["critic"], s.obs, s.desired_goal)
    # The env clips; the log-probability is of the unclipped sample.
    nxt = ppo.env.step(s, jnp.clip(action, -1.0, 1.0), jax.random.split(k_reset, ppo.cfg.num_envs))
    final_value = ppo.critic.apply(ts.params["critic"], nxt.final_obs, s.desired_goal)
    reward = bootstrap_truncation(nxt.reward, nxt.terminated, nxt.truncated, final_value, ppo.cfg.gamma)
    ts = ts.replace(env_state=nxt, rng=rng, step=ts.step + 1,
                    stats=ts.stats.record(nxt.reward, nxt.done, nxt.success))
    return ts, Rollout(s.obs, s.desired_goal, action, log_prob, value, reward, nxt.done)


def loss_fn(ppo: PPO, params, mb: Rollout, adv, ret):
    """Clipped surrogate + value loss − entropy bonus of one minibatch (L_MSR is added to
    its gradient by `minibatch_grads`)."""
    cfg = ppo.cfg
    mean, log_std = ppo.policy_dist(params["actor"], mb.obs, mb.goal)
    log_prob = gaussian_log_prob(mb.action, mean, log_std)
    ratio = jnp.exp(log_prob - mb.log_prob)
    if cfg.normalize_advantage:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    pg = -jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip, 1 + cfg.clip) * adv).mean()
    value = ppo.critic.apply(params["critic"], mb.obs, mb.goal)
    v_loss = ((value - ret) ** 2).mean()  # as SB3 (the paper's code): vf_coef · MSE, no ½
    entropy = gaussian_entropy(log_std).mean()
    total = pg + cfg.vf_coef * v_loss - cfg.ent_coef * entropy
    return total, {"pg_loss": pg, "v_loss": v_loss, "entropy": entropy,
                   "approx_kl": ((ratio - 1) - jnp.log(ratio)).mean()}


def minibatch_grads(ppo: PPO, params, mb: Rollout, adv, ret, msr_hp, key):
    """∇(PPO loss + L_MSR) of one minibatch, and the diagnostics."""
    (_, info), grads = jax.value_and_grad(partial(loss_fn, ppo), has_aux=True)(params, mb, adv, ret)
    actor, msr_info = add_msr_grad(ppo.cfg.msr, msr_hp, ppo.env.spec, ppo.policy_dist, params["actor"],
                                   (mb.obs, mb.goal), key, grads["actor"])
    return {**grads, "actor": actor}, {**info, **msr_info}


def epoch(ppo: PPO, msr_hp, flat, carry, key):
    """One pass over the rollout `flat` in shuffled minibatches."""
    n, size = ppo.num_minibatches, ppo.cfg.minibatch_size
    k_perm, k_msr = jax.random.split(key)
    perm = jax.random.permutation(k_perm, n * size)
    shaped = jax.tree.map(lambda x: x[perm].reshape((n, size) + x.shape[1:]), flat)

    def minibatch(carry, xs):
        params, opt_state = carry
        (mb, mb_adv, mb_ret), key = xs
        grads, info = minibatch_grads(ppo, params, mb, mb_adv, mb_ret, msr_hp, key)
        updates, opt_state = ppo.tx.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), info

    return jax.lax.scan(minibatch, carry, (shaped, jax.random.split(k_msr, n)))


def iteration(ppo: PPO, ts: TrainState, _):
    """Collect a rollout of `n_steps` from every env, GAE, then `epochs` of minibatch updates."""
    cfg = ppo.cfg
    noise = ppo.sde_noise(ts.params["actor"], jax.random.fold_in(ts.rng, 1))
    ts, traj = jax.lax.scan(partial(collect, ppo, noise), ts, None, length=cfg.n_steps)
    last_value = ppo.critic.apply(ts.params["critic"], ts.env_state.obs, ts.env_state.desired_goal)
    adv, ret = gae(traj.reward, traj.value, traj.done, last_value, cfg.gamma, cfg.gae_lambda)
    rollout_steps = cfg.num_envs * cfg.n_steps
    flat = jax.tree.map(lambda x: x.reshape((rollout_steps,) + x.shape[2:]), (traj, adv, ret))
    rng, k_epochs = jax.random.split(ts.rng)
    (params, opt_state), info = jax.lax.scan(partial(epoch, ppo, ts.msr_hp, flat), (ts.params, ts.opt_state),
                                             jax.random.split(k_epochs, cfg.epochs))
    ts = ts.replace(params=params, opt_state=opt_state, rng=rng,
                    updates=ts.updates + cfg.epochs * ppo.num_minibatches)
    return ts, jax.tree.map(jnp.mean, info)


def train_chunk(ppo: PPO, ts: TrainState):
    ts = ts.replace(stats=ts.stats.new_chunk())
    ts, info = jax.lax.scan(partial(iteration, ppo), ts, None, length=ppo.rollouts_per_chunk)
    metrics = jax.tree.map(jnp.mean, info)
    metrics.update(ts.stats.summary())
    metrics["env_steps"] = ts.step * ppo.cfg.num_envs
    return ts, metrics


def make_train(cfg: PPOConfig, env: GoalEnv) -> Agent:
    validate_msr_epsilon(cfg.msr, env.goal_dim)
    env = AutoResetGoalEnv(env)
    rollout_steps = cfg.num_envs * cfg.n_steps
    rollouts_per_chunk, num_chunks = chunk_layout(cfg.total_steps, rollout_steps, cfg.chunk_steps)
    num_minibatches = rollout_steps // cfg.minibatch_size
    total_updates = num_chunks * rollouts_per_chunk * cfg.epochs * num_minibatches
    box = env.spec.network_goal_box
    lr = optax.linear_schedule(cfg.lr, 0.0, total_updates) if cfg.anneal_lr else cfg.lr
    ppo = PPO(
        cfg=cfg, env=env,
        actor=GaussianActor(env.action_dim, cfg.hidden, cfg.activation, cfg.log_std_init, goal_box=box,
                            sde=cfg.use_sde),
        critic=ValueNetwork(cfg.hidden, cfg.activation, goal_box=box),
        tx=optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(lr, eps=1e-5)),
        rollouts_per_chunk=rollouts_per_chunk, num_minibatches=num_minibatches,
    )
    return Agent(
        init=partial(init, ppo), train_chunk=partial(train_chunk, ppo), num_chunks=num_chunks,
        steps_per_chunk=rollouts_per_chunk * rollout_steps, policy_dist=ppo.policy_dist, act=ppo.act,
        params_of=lambda ts: ts.params["actor"], msr=cfg.msr.enabled, num_envs=cfg.num_envs, env_axes=env_axes,
        host_mesh=env.mesh,
    )
