"""Diagonal Gaussian policies: closed-form KL, log-probability, entropy and the
tanh-squashed sample SAC acts with. Pure JAX; shared by MSR, the agents and
the evaluation. Every function reduces over the last (action) axis.
It also reads a policy's output, a pair or a distribution object, as (mean, log_std)."""

from __future__ import annotations

import numbers
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def gaussian_kl(mean_p, log_std_p, mean_q, log_std_q) -> jax.Array:
    """KL(p || q) of diagonal Gaussians, closed form, summed over the last (action) axis.

    Per dimension: log(s_q/s_p) + (s_p^2 + (m_p - m_q)^2) / (2 s_q^2) - 1/2, computed as
    0.5*(expm1(2d) - 2d) + 0.5*((m_p - m_q)/s_q)^2 with d = log s_p - log s_q, which is
    accurate near p == q and never negative. Inputs broadcast against each other.
    """
    mean_p, log_std_p = jnp.asarray(mean_p), jnp.asarray(log_std_p)
    mean_q, log_std_q = jnp.asarray(mean_q), jnp.asarray(log_std_q)
    d = log_std_p - log_std_q
    var_term = 0.5 * jnp.maximum(jnp.expm1(2.0 * d) - 2.0 * d, 0.0)
    mean_term = 0.5 * jnp.square((mean_p - mean_q) * jnp.exp(-log_std_q))
    return jnp.sum(var_term + mean_term, axis=-1)


def gaussian_log_prob(x, mean, log_std):
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def gaussian_entropy(log_std):
    return jnp.sum(log_std + 0.5 * (1.0 + jnp.log(2.0 * jnp.pi)), axis=-1)


def tanh_gaussian_sample(key, mean, log_std):
    """Reparameterised sample of tanh(N(mean, std)) and its log-probability."""
    std = jnp.exp(log_std)
    u = mean + std * jax.random.normal(key, mean.shape)
    action = jnp.tanh(u)
    log_prob = gaussian_log_prob(u, mean, log_std)
    # log|d tanh(u)/du| = 2 (log 2 − u − softplus(−2u)), the stable form.
    log_prob -= jnp.sum(2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)
    return action, log_prob


# ----------------------------------------------------------------------------- a policy's output


def as_mean_log_std(out: Any) -> tuple[jax.Array, jax.Array]:
    """A policy output as (mean, log_std): a ``(mean, log_std)`` pair or a distribution object.

    A policy may return its own distribution type: ``.loc`` and ``.scale_diag`` / ``.scale``
    (a distrax / tfp-like Normal or MultivariateNormalDiag) are read, and a transformed
    distribution exposing ``.distribution`` (e.g. a tanh-squashed Normal) is unwrapped to its
    base distribution, whose KL equals the squashed one's.
    """
    if hasattr(out, "loc"):
        mean = jnp.asarray(out.loc)
        scale = getattr(out, "scale_diag", None)
        if scale is None:
            scale = getattr(out, "scale", None)
        if scale is None:
            raise ValueError("distribution object has .loc but neither .scale_diag nor .scale")
        if not isinstance(scale, (jax.Array, np.ndarray, numbers.Number)):
            # e.g. a tfp LinearOperator: try its diagonal.
            diag = getattr(scale, "diag_part", None)
            if diag is None:
                raise ValueError(
                    f"cannot read a diagonal scale from {type(scale).__name__}; "
                    "return (mean, log_std) instead"
                )
            scale = diag()
        log_std = jnp.log(jnp.asarray(scale))
    elif hasattr(out, "distribution") and not isinstance(out, (tuple, list)):
        return as_mean_log_std(out.distribution)
    elif isinstance(out, (tuple, list)) and len(out) == 2:
        mean, log_std = jnp.asarray(out[0]), jnp.asarray(out[1])
    else:
        raise ValueError(
            "policy_fn must return (mean, log_std) or a distribution object with .loc and "
            f".scale_diag/.scale, got {type(out).__name__}"
        )
    return mean, log_std


def policy_output(out: Any, rows: int, what: str = "policy_fn") -> tuple[jax.Array, jax.Array]:
    """(mean, log_std) `[rows, A]` of a policy output; ValueError naming `what` and the shapes otherwise.

    A state-independent log_std (shape [A], [1, A] or scalar) is broadcast to the batch. Any
    other mismatch is refused: broadcasting `[rows]` against `[rows, 1]` would give `[rows, rows]`
    and sum the KL over the batch.
    """
    mean, log_std = as_mean_log_std(out)
    if mean.ndim != 2 or mean.shape[0] != rows:
        raise ValueError(f"{what}: mean must have shape [rows, A] = [{rows}, A], got shape {tuple(mean.shape)}"
                         + (" (a squeezed action dim? A = 1 needs shape [rows, 1])" if mean.ndim == 1 else ""))
    a = mean.shape[1]
    if log_std.shape not in (mean.shape, (a,), (1, a), ()):
        raise ValueError(f"{what}: log_std must have the shape of mean, [rows, A] = {list(mean.shape)} (or [A] = "
                         f"[{a}]), got shape {tuple(log_std.shape)}")
    return mean, jnp.broadcast_to(log_std, mean.shape)
