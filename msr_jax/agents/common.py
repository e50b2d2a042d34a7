"""Pieces shared by the agents: episode bookkeeping, MSR wiring, chunking, the seed axis."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from msr_jax.msr import MSRConfig, msr_loss
from msr_jax.worst_case import adversarial_perturbations


class Agent(NamedTuple):
    """What `make_train` returns: pure functions of the run, vmappable over seeds."""

    init: Callable  # (rng, msr_hp=None) -> TrainState
    train_chunk: Callable  # TrainState -> (TrainState, metrics); the run is this, num_chunks times
    num_chunks: int
    steps_per_chunk: int  # env steps
    policy_dist: Callable  # (params, obs, goal) -> (mean, log_std) (pre-tanh for SAC)
    act: Callable  # deterministic: (params, obs, goal) -> action
    params_of: Callable  # TrainState -> the actor's params
    msr: bool = False  # the config adds L_MSR
    num_envs: int = 1  # parallel envs per seed
    # TrainState -> the same tree with each leaf's env axis (None: shared by every env):
    # what a data-parallel run splits over devices (msr_jax.runner.devices.data_shardings).
    env_axes: Callable | None = None
    # The mesh its host-simulated env's calls are split over (`GoalEnv.split_over`): the run's
    # data layout must be that one. None for JAX envs, which XLA lays out on any mesh.
    host_mesh: object = None


def seed_map(fn: Callable) -> Callable:
    """`jax.vmap(fn)` over the leading seed axis of every argument; with one seed, `fn` on the
    arguments without it, its outputs given the axis back: the same program, traced without
    vmap's batching pass over every loop inside (half the tracing time of an MJX chunk)."""
    batched = jax.vmap(fn)

    def mapped(*args):
        if {x.shape[0] for x in jax.tree.leaves(args)} != {1}:
            return batched(*args)
        out = fn(*jax.tree.map(lambda x: x[0], args))
        return jax.tree.map(lambda x: jnp.asarray(x)[None], out)

    return mapped


def env_axes(ts):
    """`ts` (a TrainState) as a tree of env axes: 0 for `env_state` and
    `stats.running_return`, None (shared by every env) everywhere else."""
    axes = jax.tree.map(lambda _: None, ts)
    return axes.replace(env_state=jax.tree.map(lambda _: 0, ts.env_state), stats=axes.stats.replace(running_return=0))


@struct.dataclass
class EpisodeStats:
    """Running returns per env, and what finished in the current chunk."""

    running_return: jax.Array  # [E]
    finished: jax.Array  # scalar: episodes that ended this chunk
    return_sum: jax.Array
    success_sum: jax.Array

    @staticmethod
    def zeros(num_envs: int) -> EpisodeStats:
        z = jnp.float32(0.0)
        return EpisodeStats(jnp.zeros(num_envs), z, z, z)

    def record(self, reward, done, success) -> EpisodeStats:
        ret = self.running_return + reward
        d = done.astype(jnp.float32)
        return EpisodeStats(
            running_return=ret * (1.0 - d),
            finished=self.finished + d.sum(),
            return_sum=self.return_sum + (ret * d).sum(),
            success_sum=self.success_sum + (success & done).astype(jnp.float32).sum(),
        )

    def new_chunk(self) -> EpisodeStats:
        z = jnp.float32(0.0)
        return self.replace(finished=z, return_sum=z, success_sum=z)

    def summary(self) -> dict:
        n = jnp.maximum(self.finished, 1.0)
        return {
            "episodes": self.finished,
            "return_mean": jnp.where(self.finished > 0, self.return_sum / n, jnp.nan),
            "success_rate": jnp.where(self.finished > 0, self.success_sum / n, jnp.nan),
        }


def msr_hparams(msr: MSRConfig, spec) -> dict:
    """The traced MSR hyper-parameters of one run (`MSRConfig.TRACED`, the task's ε' where it
    is None): the leaves `TrainState.msr_hp` holds. A run with MSR off has λ = 0, which a
    program with MSR leaves out of that run's gradient (`add_msr_grad`)."""
    eps = spec.msr_epsilon if msr.epsilon is None else msr.epsilon
    eps = jnp.broadcast_to(jnp.asarray(eps, jnp.float32), (spec.goal_dim,))
    strength = msr.strength if msr.enabled else 0.0
    return {"epsilon": eps, "beta": jnp.float32(msr.beta), "strength": jnp.float32(strength)}


def stack_msr_hparams(configs: Sequence[MSRConfig], spec) -> dict:
    """`msr_hparams` of each run's config on a leading run axis: what a sweep's vmapped init takes."""
    hps = [msr_hparams(m, spec) for m in configs]
    return jax.tree.map(lambda *x: np.stack([np.asarray(y) for y in x]), *hps)


def validate_msr_epsilon(msr: MSRConfig, goal_dim: int) -> None:
    if msr.epsilon is None or isinstance(msr.epsilon, (int, float)):
        return
    if len(msr.epsilon) not in (1, goal_dim):
        raise ValueError(
            f"msr.epsilon: needs 1 or {goal_dim} values (one per goal dimension), got {len(msr.epsilon)}"
        )


MSR_OFF = {"msr_loss": 0.0, "msr_kl": 0.0, "msr_active": 0.0}


def msr_batch_share(fraction: float | None) -> float:
    """The batch share MSR runs on: `fraction`, or the whole batch for None (no preset chose)."""
    return 1.0 if fraction is None else fraction


def msr_term(msr: MSRConfig, hp: dict, spec, policy_fn, params, obs, goal, key):
    """(L_MSR, its diagnostics) of the actor `params` on the batch (obs, goal)."""
    low = jnp.asarray(spec.goal_low, jnp.float32) if msr.clip_to_goal_box else None
    high = jnp.asarray(spec.goal_high, jnp.float32) if msr.clip_to_goal_box else None
    perturbations = None
    if msr.sampler == "adversarial":  # the same uniform draws, pushed towards each sample's largest KL
        perturbations = adversarial_perturbations(
            policy_fn, params, obs, goal, key, epsilon=hp["epsilon"], num_perturbations=msr.num_perturbations,
            steps=msr.adversarial_steps, goal_low=low, goal_high=high, widen_box=msr.widen_goal_box)
    loss, info = msr_loss(
        policy_fn, params, obs, goal, key, perturbations=perturbations,
        epsilon=hp["epsilon"], beta=hp["beta"], num_perturbations=msr.num_perturbations, strength=hp["strength"],
        goal_low=low, goal_high=high, margin=msr.margin, stop_gradient_clean=msr.stop_gradient_clean,
        precision=msr.precision, widen_box=msr.widen_goal_box, batch_fraction=msr_batch_share(msr.batch_fraction),
    )
    return loss, {"msr_loss": loss, "msr_kl": info["kl_mean"], "msr_active": info["active_fraction"]}


def add_msr_grad(msr: MSRConfig, hp: dict, spec, policy_fn, params, batch: tuple, key, grads):
    """(the actor's RL-loss gradient `grads` + ∇L_MSR on `batch` = (obs, goal), MSR's diagnostics).

    ∇L_MSR is its own backward pass, added only where λ > 0: where λ = 0 (the MSR-off
    half of a twin run, which trains a row and its MSR twin in one program) `grads`
    come back unchanged. The program around them differs from a run without MSR, so
    XLA may fuse and round the rest differently: PPO's updates stay bit-identical on
    CPU, SAC's agree to float32 rounding (tests/test_agents.py)."""
    if not msr.enabled:
        return grads, {k: jnp.float32(v) for k, v in MSR_OFF.items()}
    obs, goal = batch
    with jax.named_scope("msr"):  # profiles (benchmarks/msr_profile.py) tell MSR's kernels apart by it
        (_, info), g = jax.value_and_grad(
            lambda p: msr_term(msr, hp, spec, policy_fn, p, obs, goal, key), has_aux=True)(params)
    on = hp["strength"] > 0
    return jax.tree.map(lambda a, b: jnp.where(on, a + b, a), grads, g), info


def chunk_layout(total_steps: int, num_envs: int, chunk_steps: int) -> tuple[int, int]:
    """(vector steps per chunk, number of chunks) covering `total_steps` env
    steps; every chunk has the same length so it compiles once."""
    per_chunk = max(1, chunk_steps // num_envs)
    num_chunks = max(1, math.ceil(total_steps / (per_chunk * num_envs)))
    return per_chunk, num_chunks


INT32_MAX = 2**31 - 1  # step counters, buffer slots and indices are int32 on the device


def check_positive(cfg, *names: str) -> None:
    for name in names:
        value = getattr(cfg, name)
        if not value > 0:
            raise ValueError(f"{type(cfg).__name__}.{name}: must be > 0, got {value}")


def fit_chunk(cfg) -> None:
    """Clamp a (frozen) config's `chunk_steps` to its `total_steps`: a run shorter than a
    chunk is one chunk of its own length, and a resume with more --total-steps keeps it."""
    object.__setattr__(cfg, "chunk_steps", min(cfg.chunk_steps, cfg.total_steps))


def check_config(cfg, floats: tuple[str, ...], ints: tuple[str, ...]) -> None:
    """One-line errors for what would fail after compiling: a float that is not finite, an
    integer beyond int32, no or a non-positive layer width, an activation the networks do not know."""
    from msr_jax.networks import ACTIVATIONS

    owner = type(cfg).__name__
    for name in floats:
        value = getattr(cfg, name)
        if value is not None and not math.isfinite(value):
            raise ValueError(f"{owner}.{name}: must be a finite number, got {value}")
    for name in ints:
        value = getattr(cfg, name)
        if not -INT32_MAX <= value <= INT32_MAX:
            raise ValueError(f"{owner}.{name}: must fit in int32 (|x| <= {INT32_MAX:,}), got {value:,}")
    if not cfg.hidden or any(not 0 < h <= INT32_MAX for h in cfg.hidden):
        raise ValueError(f"{owner}.hidden: needs positive layer widths, got {cfg.hidden}")
    if cfg.activation not in ACTIVATIONS:
        raise ValueError(f"{owner}.activation: must be one of {', '.join(ACTIVATIONS)}, got {cfg.activation!r}")

