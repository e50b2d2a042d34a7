"""Diagonal Gaussian policies: closed-form KL, log-probability, entropy and the
tanh-squashed sample SAC acts with. Pure JAX; shared by MSR, the agents and
the evaluation. Every function reduces over the last (action) axis."""

from __future__ import annotations

import jax
import jax.numpy as jnp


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
