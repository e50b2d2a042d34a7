"""Flax modules. Every network takes the observation and the goal apart and
concatenates them itself, so MSR can perturb the goal by name."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, get_args

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

Activation = Literal["relu", "tanh", "elu", "gelu"]  # the command line shows these choices
ACTIVATIONS = dict(zip(get_args(Activation), (nn.relu, nn.tanh, nn.elu, nn.gelu)))


def _activation(name: str):
    if name not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {', '.join(ACTIVATIONS)}, got {name!r}")
    return ACTIVATIONS[name]


def goal_inputs(obs, goal, goal_box=None):
    """Network input: obs next to the goal, each goal dimension mapped from its box
    to [-1, 1] so that goals in m/s or degrees are as easy to learn as metres. A
    dimension the box fixes (Push's z: low = high) enters as its offset from that
    value, in goal units (a relabelled goal's real z is a millimetre off, which
    must not become a huge input), and an unbounded one as it is. MSR perturbs
    the raw goal in its own units before this scaling."""
    if goal_box is None:
        return jnp.concatenate([obs, goal], axis=-1)
    low, high = (np.asarray(b, np.float32) for b in goal_box)
    finite = np.isfinite(low) & np.isfinite(high)
    width = np.where(finite, high - low, np.float32(0.0))
    span = width > 1e-6 * np.maximum(1.0, np.abs(np.where(finite, low, 0.0)))
    lo = jnp.asarray(np.where(finite, low, 0.0), jnp.float32)
    if span.all():  # every dimension spans an interval: the plain map
        goal = 2.0 * (goal - lo) / jnp.asarray(width, jnp.float32) - 1.0
    else:
        scaled = 2.0 * (goal - lo) / jnp.asarray(np.where(span, width, 1.0), jnp.float32) - 1.0
        offset = goal - lo
        goal = jnp.where(jnp.asarray(span), scaled, offset)
    return jnp.concatenate([obs, goal], axis=-1)


def orthogonal(scale):
    """flax's orthogonal initializer, drawn one matrix at a time under `vmap` (seeds, twin
    runs): batched, jaxlib's CPU QR splits each batch over XLA's thread pool and waits for
    it, and two such QRs at once deadlock a pool of two threads (seen on 2 cores). The
    values are flax's, matrix for matrix."""
    draw = nn.initializers.orthogonal(scale)

    def init(key, shape, dtype=jnp.float32):
        return jax.custom_batching.sequential_vmap(lambda k: draw(k, shape, dtype))(key)

    return init


class MLP(nn.Module):
    hidden: Sequence[int]
    out_dim: int
    activation: str = "relu"
    out_scale: float = 1.0  # orthogonal-init gain of the last layer

    @nn.compact
    def __call__(self, x):
        act = _activation(self.activation)
        for width in self.hidden:
            layer = nn.Dense(width, kernel_init=orthogonal(jnp.sqrt(2.0)))
            # Weights given in bfloat16 (MSR's perturbed passes): the first layer computes from the
            # float32 input, the layers after it in the weights' dtype.
            x = act(layer(x)).astype(layer.variables["params"]["kernel"].dtype)
        return nn.Dense(self.out_dim, kernel_init=orthogonal(self.out_scale))(x)


class SquashedGaussianActor(nn.Module):
    """SAC actor: (obs, goal) -> (mean, log_std) of the pre-tanh Gaussian."""

    action_dim: int
    hidden: Sequence[int] = (256, 256)
    activation: str = "relu"
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    goal_box: tuple | None = None  # (low, high) of the goal, for input scaling

    @nn.compact
    def __call__(self, obs, goal):
        out = MLP(self.hidden, 2 * self.action_dim, self.activation, out_scale=0.01)(
            goal_inputs(obs, goal, self.goal_box)
        )
        mean, log_std = jnp.split(out, 2, axis=-1)
        # Smooth squash into [min, max] keeps gradients alive at the bounds.
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (jnp.tanh(log_std) + 1.0)
        return mean, log_std


class GaussianActor(nn.Module):
    """PPO actor: state-dependent mean; a state-independent log_std (as SB3), or with `sde`
    generalised state-dependent exploration (gSDE, as SB3's `use_sde`): the noise is
    φ(s)·W with φ the last hidden layer (no gradient through it) and W ~ N(0, σ²) per entry
    of a [features, action] matrix drawn once per rollout, so the action's law given s is
    N(μ(s), Σ_i φ_i(s)² σ_ij²) per dimension j: a diagonal Gaussian whose spread depends on
    the state and the goal (what MSR's KL then sees)."""

    action_dim: int
    hidden: Sequence[int] = (256, 256)
    activation: str = "tanh"
    log_std_init: float = 0.0
    goal_box: tuple | None = None
    sde: bool = False

    def __call__(self, obs, goal):
        mean, log_std, _ = self.with_features(obs, goal)
        return mean, log_std

    @nn.compact
    def with_features(self, obs, goal):
        """(mean, log_std, φ): φ the gSDE features (None without `sde`)."""
        x = goal_inputs(obs, goal, self.goal_box)
        if not self.sde:
            mean = MLP(self.hidden, self.action_dim, self.activation, out_scale=0.01)(x)
            log_std = self.param("log_std", nn.initializers.constant(self.log_std_init), (self.action_dim,))
            return mean, jnp.broadcast_to(log_std, mean.shape), None
        act = _activation(self.activation)
        for width in self.hidden:
            x = act(nn.Dense(width, kernel_init=orthogonal(jnp.sqrt(2.0)))(x))
        mean = nn.Dense(self.action_dim, kernel_init=orthogonal(0.01))(x)
        log_sigma = self.param("log_std", nn.initializers.constant(self.log_std_init), (x.shape[-1], self.action_dim))
        features = jax.lax.stop_gradient(x)
        return mean, sde_log_std(features, log_sigma), features


SDE_EPS = 1e-6  # added to gSDE's variance, as SB3


def sde_log_std(features, log_sigma):
    """log √(Σ_i φ_i² σ_ij² + 1e-6) per action dimension j."""
    return 0.5 * jnp.log(jnp.square(features) @ jnp.exp(2.0 * log_sigma) + SDE_EPS)


class ValueNetwork(nn.Module):
    hidden: Sequence[int] = (256, 256)
    activation: str = "tanh"
    goal_box: tuple | None = None

    @nn.compact
    def __call__(self, obs, goal):
        return MLP(self.hidden, 1, self.activation)(goal_inputs(obs, goal, self.goal_box))[..., 0]


class TwinQNetwork(nn.Module):
    """Two independent Q heads, (obs, goal, action) -> q[2, ...]."""

    hidden: Sequence[int] = (256, 256)
    activation: str = "relu"
    goal_box: tuple | None = None

    @nn.compact
    def __call__(self, obs, goal, action):
        x = jnp.concatenate([goal_inputs(obs, goal, self.goal_box), action], axis=-1)
        q1 = MLP(self.hidden, 1, self.activation)(x)[..., 0]
        q2 = MLP(self.hidden, 1, self.activation)(x)[..., 0]
        return jnp.stack([q1, q2])
