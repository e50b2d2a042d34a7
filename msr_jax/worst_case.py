"""Worst-case adjacent goals: the perturbation in the eps'-box that most changes the policy.

The paper's continuity metric samples an 11 x 11 grid over two goal dimensions. A sharp change
between grid points, or along a dimension the grid leaves out, goes unseen. The KL is
differentiable in the goal, so the worst neighbour can be searched for directly: projected
gradient ascent on

    D(eps) = mean_t KL[ pi(.|s_t, g) || pi(.|s_t, g + eps) ]      over a goal's states s_t

with eps in the box [-eps', eps'] per goal dimension (intersected with the goal box, widened to
take in g itself, as `msr_loss` clips), from several random starts. eps = 0 is D's minimum and a
stationary point, so no start is placed there. Pure JAX; jit- and vmap-safe, with `steps`,
`restarts`, `method` and `fixed_dims` static.

`adversarial_perturbations` is the same idea inside training: MSR's N uniform offsets per
sample, each pushed by a few signed-gradient steps of its own KL, for `msr_loss(perturbations=...)`.

Public API: :func:`worst_case_goals`, :class:`WorstCase`, :func:`adversarial_perturbations`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from msr_jax.distributions import gaussian_kl, policy_output
from msr_jax.msr import _as_goal_vector, _check_box, _check_count, _check_nonneg, sample_goal_perturbations

__all__ = ["DIRECTIONS", "METHODS", "WorstCase", "adversarial_perturbations", "offset_box", "worst_case_goals"]

# "adam": Adam steps on the box's unit coordinates (smooth, lands on an interior peak);
# "sign": signed-gradient steps as in adversarial training (one step moves every free dimension).
METHODS = ("adam", "sign")
DIRECTIONS = ("clean||perturbed", "perturbed||clean")


class WorstCase(NamedTuple):
    epsilon: jax.Array  # [K, G] eps*, the best perturbation found per goal
    kl: jax.Array  # [K] D(eps*), the mean KL over the goal's states
    restart_kl: jax.Array  # [K, R] the best D each restart reached


def worst_case_goals(
    policy_fn: Callable[..., Any],
    params: Any,
    obs: Any,
    goal: jax.Array,
    epsilon: Any,
    *,
    steps: int = 50,
    restarts: int = 8,
    key: jax.Array,
    goal_low: Any = None,
    goal_high: Any = None,
    fixed_dims: tuple[int, ...] | None = None,
    mask: jax.Array | None = None,
    method: str = "adam",
    step_size: float | None = None,
    direction: str = "clean||perturbed",
) -> WorstCase:
    """The perturbation eps* in the eps'-box that maximises each goal's mean KL over its states.

    Args:
      policy_fn: ``(params, obs, goal) -> (mean, log_std)`` as for `msr_loss` (pre-tanh for SAC).
      obs: ``[K, T, ...]`` array or pytree: T states for each of the K goals.
      goal: ``[K, G]``; epsilon: scalar or ``[G]`` half-width eps' of the box, in goal units.
      steps, restarts: ascent steps per start, and starts per goal (uniform in the box).
      key: PRNG key for the starts.
      goal_low, goal_high: optional goal box g + eps is kept in (widened to take in g).
      fixed_dims: goal dimensions never moved (e.g. a table's height); an eps' of 0 fixes one too.
      mask: optional ``[K, T]`` bool, which states count (trajectories of unequal length).
      method: ``"adam"`` (default) or ``"sign"``; step_size: in units of eps' (default 0.1 for
        Adam's learning rate, 0.25 for sign steps), decayed to 0 over the steps (cosine) so the
        last iterates settle on the peak.
      direction: ``"clean||perturbed"`` (default, `msr_loss`'s KL) or ``"perturbed||clean"`` (the
        evaluation grid's default, the paper's notation).

    Returns:
      :class:`WorstCase`: eps* ``[K, G]`` (inside the box, 0 on fixed dimensions), its KL ``[K]``
      and each restart's best KL ``[K, R]``. The best iterate of every start is kept, so D(eps*) is
      never below the best start point.
    """
    steps, restarts = _check_count("steps", steps), _check_count("restarts", restarts)
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if direction not in DIRECTIONS:
        raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
    goal = jnp.asarray(goal)
    if goal.ndim != 2 or goal.shape[0] == 0 or goal.shape[1] == 0:
        raise ValueError(f"goal must have shape [K, G] with K, G >= 1, got shape {tuple(goal.shape)}")
    k, g_dim = goal.shape
    t = _check_states(obs, k)
    mask = jnp.ones((k, t), bool) if mask is None else _check_mask(mask, k, t)
    _check_nonneg("epsilon", epsilon)
    _check_box(goal_low, goal_high)
    scale = jnp.broadcast_to(_as_goal_vector("epsilon", epsilon, g_dim), (g_dim,)).astype(jnp.float32)
    free = jnp.asarray(_free_dims(fixed_dims, g_dim)) & (scale > 0)
    lo, hi = _unit_box(goal, scale, free, goal_low, goal_high)
    rate = (0.1 if method == "adam" else 0.25) if step_size is None else float(step_size)
    u0 = jax.random.uniform(key, (k, restarts, g_dim), minval=lo[:, None], maxval=hi[:, None])

    def one_goal(obs_k, g_k, mask_k, lo_k, hi_k, u0_k):
        clean = jax.tree.map(jax.lax.stop_gradient, policy_output(policy_fn(params, obs_k, _tile(g_k, t)), t))
        weight = mask_k / jnp.maximum(jnp.sum(mask_k), 1)

        def d(u):  # the mean KL at eps = u * eps'
            mean_p, log_std_p = policy_output(policy_fn(params, obs_k, _tile(g_k + u * scale, t)), t)
            kl = (gaussian_kl(clean[0], clean[1], mean_p, log_std_p) if direction == "clean||perturbed"
                  else gaussian_kl(mean_p, log_std_p, clean[0], clean[1]))
            return jnp.sum(weight * kl)

        ascend = _ascent(d, lo_k, hi_k, free, steps, rate, method)
        u_best, d_best = jax.vmap(ascend)(u0_k)  # [R, G], [R]
        best = jnp.argmax(d_best)
        return u_best[best] * scale, d_best[best], d_best

    eps, kl, restart_kl = jax.vmap(one_goal)(obs, goal, mask.astype(jnp.float32), lo, hi, u0)
    return WorstCase(epsilon=eps, kl=kl, restart_kl=restart_kl)


def adversarial_perturbations(
    policy_fn: Callable[..., Any],
    params: Any,
    obs: Any,
    goal: jax.Array,
    key: jax.Array,
    *,
    epsilon: Any,
    num_perturbations: int,
    steps: int = 1,
    step_size: float = 0.5,
    goal_low: Any = None,
    goal_high: Any = None,
    widen_box: bool = True,
) -> jax.Array:
    """MSR's offsets `[N, M, G]`, pushed towards each sample's largest KL.

    The N uniform draws of `sample_goal_perturbations(key, ...)` (so ``steps=0`` gives exactly
    `msr_loss`'s own) each take `steps` signed-gradient steps of ``step_size * eps'`` on
    KL(pi(.|s, g) || pi(.|s, g + eps)), projected back into the eps'-box (and the goal box, widened
    to take in g unless ``widen_box=False``, as `msr_loss` clips). No gradient reaches `params`
    through them: pass the result as `msr_loss(..., perturbations=...)`, whose loss at these
    offsets is the usual one. Each step is one forward and backward pass over the N*M rows.
    """
    goal = jnp.asarray(goal)
    m, g_dim = goal.shape
    eps0 = sample_goal_perturbations(key, num_perturbations, (m, g_dim), epsilon)
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0:
        raise ValueError(f"steps must be a Python int >= 0, got {steps!r}")
    if steps == 0:
        return eps0
    scale = jnp.broadcast_to(_as_goal_vector("epsilon", epsilon, g_dim), (g_dim,)).astype(jnp.float32)
    params = jax.lax.stop_gradient(params)
    lo, hi = -scale, scale
    if widen_box:
        lo_u, hi_u = _unit_box(goal, scale, scale > 0, goal_low, goal_high)
        lo, hi = lo_u * scale, hi_u * scale  # [M, G]
    n = eps0.shape[0]
    mean_c, log_std_c = jax.lax.stop_gradient(policy_output(policy_fn(params, obs, goal), m))

    def tile(x):
        x = jnp.asarray(x)
        return jnp.broadcast_to(x[None], (n,) + x.shape).reshape((n * m,) + x.shape[1:])

    flat_obs = jax.tree.map(tile, jax.lax.stop_gradient(obs))

    def total_kl(eps):  # each row's KL depends on its own offset: the gradient of the sum is per row
        mean_p, log_std_p = policy_output(policy_fn(params, flat_obs, (goal[None] + eps).reshape(n * m, g_dim)),
                                           n * m)
        return jnp.sum(gaussian_kl(tile(mean_c), tile(log_std_c), mean_p, log_std_p))

    def step(eps, _):
        eps = eps + step_size * scale * jnp.sign(jax.grad(total_kl)(eps))
        return jnp.clip(eps, lo, hi), None

    eps, _ = jax.lax.scan(step, eps0.astype(jnp.float32), None, length=steps)
    return jax.lax.stop_gradient(eps)


def _ascent(d, lo, hi, free, steps: int, rate: float, method: str):
    """u0 -> (the best u seen, D there): `steps` projected ascent steps on D from u0."""
    value_and_grad = jax.value_and_grad(d)
    decay = 0.5 * (1.0 + jnp.cos(jnp.pi * jnp.arange(steps) / steps))  # cosine, 1 -> ~0

    def project(u):
        return jnp.where(free, jnp.clip(u, lo, hi), 0.0)

    def step(carry, lr):
        u, m, v, i, best_u, best_d = carry
        value, grad = value_and_grad(u)
        best_u, best_d = jnp.where(value > best_d, u, best_u), jnp.maximum(value, best_d)
        if method == "sign":
            u = u + lr * jnp.sign(grad)
        else:  # Adam ascent on D: bias-corrected moments, b1 0.9, b2 0.999 (optax.adam's defaults)
            i = i + 1
            m, v = 0.9 * m + 0.1 * grad, 0.999 * v + 0.001 * grad**2
            u = u + lr * (m / (1 - 0.9**i)) / (jnp.sqrt(v / (1 - 0.999**i)) + 1e-8)
        return (project(u), m, v, i, best_u, best_d), None

    def run(u0):
        u0 = project(u0)
        zeros = jnp.zeros_like(u0)
        init = (u0, zeros, zeros, jnp.zeros((), jnp.float32), u0, jnp.asarray(-jnp.inf, jnp.float32))
        (u, _, _, _, best_u, best_d), _ = jax.lax.scan(step, init, rate * decay)
        last = d(u)
        return jnp.where(last > best_d, u, best_u), jnp.maximum(last, best_d)

    return run


def offset_box(goal, epsilon, goal_low=None, goal_high=None) -> tuple[jax.Array, jax.Array]:
    """(lo, hi) `[K, G]`: the offsets ε allowed at each goal, [−ε', ε'] cut by the goal box
    widened to take in g, in goal units (the box `worst_case_goals` searches)."""
    goal = jnp.asarray(goal)
    scale = jnp.broadcast_to(_as_goal_vector("epsilon", epsilon, goal.shape[1]), goal.shape[1:]).astype(jnp.float32)
    lo, hi = _unit_box(goal, scale, scale > 0, goal_low, goal_high)
    return lo * scale, hi * scale


def _unit_box(goal, scale, free, low, high):
    """The box of u = eps / eps' per goal `[K, G]` each: [-1, 1], cut by the goal box widened
    to take in g (a goal outside the box is never moved further out, nor dragged in)."""
    lo = jnp.full(goal.shape, -1.0)
    hi = jnp.full(goal.shape, 1.0)
    safe = jnp.where(scale > 0, scale, 1.0)
    if low is not None:
        low = _as_goal_vector("goal_low", low, goal.shape[1])
        lo = jnp.maximum(lo, jnp.minimum(low - goal, 0.0) / safe)
    if high is not None:
        high = _as_goal_vector("goal_high", high, goal.shape[1])
        hi = jnp.minimum(hi, jnp.maximum(high - goal, 0.0) / safe)
    return jnp.where(free, lo, 0.0), jnp.where(free, hi, 0.0)


def _tile(g, t: int):
    return jnp.broadcast_to(g, (t,) + g.shape)


def _free_dims(fixed_dims, g_dim: int) -> np.ndarray:
    free = np.ones(g_dim, bool)
    for d in () if fixed_dims is None else fixed_dims:
        if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or not -g_dim <= d < g_dim:
            raise ValueError(f"fixed_dims must be goal dimensions in [0, {g_dim}), got {fixed_dims!r}")
        free[d] = False
    return free


def _check_states(obs, k: int) -> int:
    """T, the states per goal; every obs leaf must be `[K, T, ...]`."""
    leaves = jax.tree.leaves(obs)
    if not leaves:
        raise ValueError("obs is empty: it needs [K, T, ...] states for the K goals")
    shapes = {tuple(jnp.shape(leaf)[:2]) for leaf in leaves if jnp.ndim(leaf) >= 2}
    if len(shapes) != 1 or any(jnp.ndim(leaf) < 2 for leaf in leaves) or next(iter(shapes))[0] != k:
        raise ValueError(f"every obs leaf must have shape [K, T, ...] with K = {k} goals, got shapes "
                         f"{[tuple(jnp.shape(leaf)) for leaf in leaves]}")
    t = next(iter(shapes))[1]
    if t == 0:
        raise ValueError("obs has no states (T = 0)")
    return t


def _check_mask(mask, k: int, t: int) -> jax.Array:
    mask = jnp.asarray(mask)
    if mask.shape != (k, t):
        raise ValueError(f"mask must have shape [K, T] = [{k}, {t}], got shape {tuple(mask.shape)}")
    return mask.astype(bool)
