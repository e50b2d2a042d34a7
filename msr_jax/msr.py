"""Margin-Based Policy Self-Regularization (MSR) for goal-conditioned policies.

Pure JAX; no environment, flax or distribution-library imports (the closed-form KL and the
reading of a policy's output as (mean, log_std) come from `msr_jax.distributions`). The loss for a batch
(s_i, g_i), i = 1..M, with N goal perturbations per sample is (Algorithm 1 of the paper)::

    eps_ij ~ U(-eps', +eps')                      independently per goal dimension
    KL_ij  = KL[ pi(.|s_i, g_i) || pi(.|s_i, g_i + eps_ij) ]
    L_MSR  = strength * mean_ij max(KL_ij - beta, 0)          margin="sample" (default)
    L_MSR  = strength * max(mean_ij KL_ij - beta, 0)          margin="batch"  (Eq. 6)

The per-sample hinge (``margin="sample"``) is what Algorithm 1 and the authors' code compute;
the batch hinge (``margin="batch"``) is Eq. 6 as printed. For tanh-squashed (SAC) policies pass
the pre-tanh Gaussian: tanh is a bijection shared by both branches, so the pre-tanh KL equals
the KL of the squashed distributions.

The file reads top-down: `msr_loss`, the functions that compute it, `MSRConfig`, and last the
rules, the checks `msr_loss` and `MSRConfig` share (each names the argument or field it refuses).

Public API: :func:`gaussian_kl`, :func:`sample_goal_perturbations`, :func:`msr_loss`,
:class:`MSRConfig`.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Callable
from typing import Any, ClassVar, Literal, get_args

import jax
import jax.numpy as jnp
import numpy as np

from msr_jax.distributions import as_mean_log_std, gaussian_kl, policy_output

__all__ = [
    "MSRConfig",
    "MARGINS",
    "gaussian_kl",
    "sample_goal_perturbations",
    "msr_loss",
]

Margin = Literal["sample", "batch"]
MARGINS = get_args(Margin)
# The arithmetic of the perturbed passes: float32 (the loss as defined), or bfloat16 inputs and
# weights (tensor-core matmuls on GPUs; the clean pass and the KL stay float32).
Precision = Literal["float32", "bfloat16"]
PRECISIONS = get_args(Precision)
Sampler = Literal["uniform", "adversarial"]
SAMPLERS = get_args(Sampler)
INDEX_MAX = 2**31 - 1  # XLA indexes the policy's rows with int32


# ----------------------------------------------------------------------------- the method


def msr_loss(
    policy_fn: Callable[..., Any], params: Any, obs: Any, goal: jax.Array, key: jax.Array | None, *,
    epsilon: Any = None, beta: Any = 0.1, num_perturbations: int = 16, strength: Any = 1.0,
    goal_low: Any = None, goal_high: Any = None, widen_box: bool = True,
    margin: str = "sample", perturbations: jax.Array | None = None, stop_gradient_clean: bool = False,
    clean: tuple[jax.Array, jax.Array] | None = None, precision: str = "float32", batch_fraction: float = 1.0,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """MSR loss: hinge on KL(pi(.|s, g) || pi(.|s, g + eps)) over N goal perturbations.

    ``margin="sample"`` (default): ``strength * mean_ij max(KL_ij - beta, 0)``, Algorithm 1 and
    the authors' code; ``margin="batch"``: Eq. 6 as printed, ``strength * max(mean_ij KL_ij - beta, 0)``.
    ``policy_fn`` is called once, on (N+1)*M rows (the M clean rows first, then the N*M
    perturbed ones, perturbation-major), or on the N*M perturbed rows alone when the agent
    passes its own clean outputs as ``clean``; no Python loop over N. Jit-, grad- and
    vmap-safe (``key``, ``params``, ``beta``, ``strength`` and ``epsilon`` may be traced).

    Args:
      policy_fn: ``(params, obs, goal) -> (mean, log_std)`` of a diagonal Gaussian (pre-tanh for
        squashed SAC policies), each ``[rows, A]``, or a distribution object with ``.loc`` and
        ``.scale_diag`` / ``.scale``.
      obs: ``[M, ...]`` array or pytree of arrays with leading dimension M; goal: ``[M, G]``.
      key: PRNG key for the perturbations (unused when ``perturbations`` is given).
      epsilon: scalar or ``[G]`` half-width eps' in goal units (required unless ``perturbations``).
      beta: the margin; strength: lambda; num_perturbations: N, a positive Python int.
      goal_low, goal_high: optional goal box the perturbed goals are clipped to, widened per
        sample to take in its own goal: a goal outside the box (a relabelled one) is never
        moved further than its perturbation. ``widen_box=False`` clips to the box itself, as the
        authors' code does: a goal outside the box is then moved onto it, possibly by far more than eps'.
      perturbations: optional ``[N, M, G]`` (broadcastable) offsets used instead of sampling.
      stop_gradient_clean: no gradient through the clean branch pi(.|s, g) (default: both
        branches, as the reference code).
      clean: optional ``(mean, log_std)`` ``[M, A]`` of pi(.|s, g), already computed by the
        caller (with its gradient): its RL loss and MSR then share one clean forward pass, and
        with strength 0 the gradient is exactly that of the RL loss alone.
      precision: ``"float32"`` (default), or ``"bfloat16"``: the N*M perturbed rows go through
        the policy with its weights in bfloat16, their goals and observations in float32 (so no
        perturbation rounds away; their outputs, the clean pass and the KL in float32), an
        approximation of the loss (tests/test_msr.py bounds its error).
      batch_fraction: a Python float in (0, 1]: the loss over ``ceil(batch_fraction * M)`` rows
        drawn uniformly without replacement (with ``key``), an unbiased estimate of the full
        batch's per-sample hinge (a mean over rows) at that share of the cost; ``margin="batch"``
        (a hinge of the mean, which a subsample would bias) takes only 1. At 1 (default) every
        row is used and ``key`` draws the perturbations alone, as without the option.

    Goals of a lower-precision float dtype (bfloat16, float16) are perturbed and passed to the
    policy in float32: at their magnitude a perturbation smaller than the dtype's spacing would
    round away (a goal of 500 in bfloat16 moves in steps of 2).

    Returns:
      ``(loss, info)``, ``info`` = ``kl_mean``, ``kl_max``, ``active_fraction`` (share of (i, j)
      terms with KL > beta; for ``margin="batch"`` 1.0 or 0.0) and ``clean_mean`` /
      ``clean_log_std`` ``[M, A]``: pi(.|s, g) from the same forward pass, gradient attached
      (also with ``stop_gradient_clean``), for an agent's own loss to reuse (with
      ``batch_fraction < 1``, ``[k, A]`` of the k rows drawn).
    """
    _check_options(margin, precision, batch_fraction, beta=beta, strength=strength, epsilon=epsilon)
    goal, _, _ = _check_batch(obs, goal)
    _check_box(goal_low, goal_high)
    offsets = (perturbations, epsilon, num_perturbations)
    obs, goal, perturbed_goal, clean = _perturbed_batch(key, obs, goal, clean, offsets, batch_fraction,
                                                        (goal_low, goal_high), widen_box)
    (mean_c, log_std_c), (mean_p, log_std_p) = _policy_passes(policy_fn, params, obs, goal, perturbed_goal,
                                                               clean, precision)
    clean = {"clean_mean": mean_c, "clean_log_std": log_std_c}  # with their gradient, for reuse
    if stop_gradient_clean:
        mean_c, log_std_c = jax.lax.stop_gradient(mean_c), jax.lax.stop_gradient(log_std_c)
    kl = gaussian_kl(mean_c[None], log_std_c[None], mean_p, log_std_p)  # [N, M]
    loss, active = _hinge(kl, beta, strength, margin)
    stats = {"kl_mean": jnp.mean(kl), "kl_max": jnp.max(kl), "active_fraction": active}
    return loss, {**jax.lax.stop_gradient(stats), **clean}


def _hinge(kl, beta, strength, margin: str):
    """(L_MSR, the active fraction) of the KLs `[N, M]`, per sample or of their mean (`margin`)."""
    if margin == "sample":
        return strength * jnp.mean(jnp.maximum(kl - beta, 0.0)), jnp.mean((kl > beta).astype(jnp.float32))
    kl_mean = jnp.mean(kl)
    return strength * jnp.maximum(kl_mean - beta, 0.0), (kl_mean > beta).astype(jnp.float32)


def sample_goal_perturbations(key, num_perturbations, goal_shape_or_batch_shape, epsilon) -> jax.Array:
    """Sample eps ~ U(-epsilon, +epsilon) independently per goal dimension.

    Args:
      key: PRNG key.
      num_perturbations: N, a positive Python int.
      goal_shape_or_batch_shape: ``(M, G)`` (batch of goals) or ``(G,)`` / ``G``.
      epsilon: scalar or [G] half-width, in goal units (may be traced).

    Returns:
      Array of shape ``(N, *goal_shape_or_batch_shape)``, e.g. ``[N, M, G]``.
    """
    n = _check_num_perturbations(num_perturbations)
    if isinstance(goal_shape_or_batch_shape, (int, np.integer)):
        shape = (int(goal_shape_or_batch_shape),)
    else:
        shape = tuple(int(s) for s in goal_shape_or_batch_shape)
    if len(shape) == 0:
        raise ValueError("goal_shape_or_batch_shape must have at least one (goal) dimension")
    _check_rows(n, n * int(np.prod(shape[:-1], dtype=object)))
    _check_nonneg("epsilon", epsilon)
    eps = _as_goal_vector("epsilon", epsilon, shape[-1])
    dtype = jnp.result_type(float)
    u = jax.random.uniform(key, (n,) + shape, dtype=dtype, minval=-1.0, maxval=1.0)
    return u * eps.astype(dtype)


def _perturbed_batch(key, obs, goal, clean, offsets, batch_fraction: float, box, widen_box: bool):
    """(obs, goal, perturbed goals [N, M', G], clean) of the rows the loss is taken over.

    All M rows, or the `batch_fraction` drawn with one half of `key` (the other half draws the
    perturbations, so the rows and the offsets are independent). `offsets` is
    (perturbations, epsilon, num_perturbations), `box` (goal_low, goal_high).
    """
    m, g_dim = goal.shape
    if batch_fraction < 1 and key is None:
        raise ValueError("key is required when batch_fraction < 1 (it draws the rows)")
    k_rows, key = jax.random.split(key) if batch_fraction < 1 else (None, key)
    eps = _offsets(key, offsets, m, g_dim)
    if batch_fraction < 1:
        obs, goal, eps, clean = _subsample(k_rows, batch_fraction, obs, goal, eps, clean)
    perturbed_goal = _clip(goal[None] + eps.astype(goal.dtype), goal, *box, g_dim, widen_box)
    return obs, goal, perturbed_goal, clean


def _offsets(key, offsets, m: int, g_dim: int) -> jax.Array:
    """The goal offsets `[N, M, G]`: given, or sampled U(-eps', eps') per goal dimension.

    `offsets` is (perturbations, epsilon, num_perturbations). The policy sees (N + 1)·M rows, so
    N is refused past int32 before anything is allocated.
    """
    perturbations, epsilon, num_perturbations = offsets
    if perturbations is None:
        n = _check_rows(_check_num_perturbations(num_perturbations), (num_perturbations + 1) * m)
        if epsilon is None:
            raise ValueError("epsilon is required when perturbations is not given")
        _as_goal_vector("epsilon", epsilon, g_dim)
        if key is None:
            raise ValueError("key is required when perturbations is not given")
        return sample_goal_perturbations(key, n, (m, g_dim), epsilon)
    perturbations = jnp.asarray(perturbations)
    if perturbations.ndim != 3 or perturbations.shape[0] < 1:
        raise ValueError(f"perturbations must have shape [N, M, G] with N >= 1 offsets per sample, got shape "
                         f"{tuple(perturbations.shape)}")
    if epsilon is not None:
        _as_goal_vector("epsilon", epsilon, g_dim)
    n = _check_rows(perturbations.shape[0], (perturbations.shape[0] + 1) * m)
    given = _concrete("perturbations", perturbations)
    if given is not None and not np.all(np.isfinite(given)):
        raise ValueError("perturbations must be finite (every entry)")
    try:
        return jnp.broadcast_to(perturbations, (n, m, g_dim))
    except ValueError as exc:
        raise ValueError(f"perturbations of shape {tuple(perturbations.shape)} do not broadcast to "
                         f"[N, M, G] = [{n}, {m}, {g_dim}]") from exc


def _clip(goals, goal, low, high, g_dim: int, widen: bool = True):
    """`goals` (the perturbed `goal`) clipped to the box, widened (`widen`) to take in `goal` itself.

    Widened, a goal outside the box (a relabelled one) never moves further than its perturbation.
    """
    if low is not None:
        low = _as_goal_vector("goal_low", low, g_dim)
        goals = jnp.maximum(goals, jnp.minimum(low, goal) if widen else low)
    if high is not None:
        high = _as_goal_vector("goal_high", high, g_dim)
        goals = jnp.minimum(goals, jnp.maximum(high, goal) if widen else high)
    return goals


def _subsample(key, fraction: float, obs, goal, eps, clean):
    """(obs, goal, eps, clean) at `subsample_rows` rows drawn uniformly without replacement.

    Each row is in the subsample with probability k / M, so a mean over the subsample is unbiased.
    """
    m = goal.shape[0]
    rows = jax.random.choice(key, m, (subsample_rows(m, fraction),), replace=False)
    if clean is not None:
        clean = tuple(x[rows] for x in policy_output(clean, m, "clean"))
    return jax.tree.map(lambda x: jnp.asarray(x)[rows], obs), goal[rows], eps[:, rows], clean


def subsample_rows(m: int, fraction: float) -> int:
    """How many of `m` rows MSR uses at `fraction`: ceil(fraction * m), at least 1."""
    return max(1, min(m, math.ceil(fraction * m - 1e-9)))


def _policy_passes(policy_fn, params, obs, goal, perturbed_goal, clean, precision: str):
    """((mean, log_std) `[M, A]` at the clean goals, (mean, log_std) `[N, M, A]` at the perturbed ones).

    One call over (N+1)*M rows, or the caller's `clean` beside one call over N*M rows; in bfloat16
    the perturbed call is its own, so the clean pass stays float32.
    """
    m = goal.shape[0]
    if clean is None and precision == "float32":
        return _clean_and_perturbed(policy_fn, params, obs, goal, perturbed_goal)
    if clean is None:
        clean = policy_output(policy_fn(params, obs, goal), m)
    perturbed_fn = policy_fn if precision == "float32" else _in_bfloat16(policy_fn)
    mean_p, log_std_p = _perturbed(perturbed_fn, params, obs, perturbed_goal)
    return _check_clean(clean, m, mean_p.shape[-1]), (mean_p, log_std_p)


def _clean_and_perturbed(policy_fn, params, obs, goal, perturbed_goal):
    """One policy call over (N+1)*M rows: (mean, log_std) at the clean `[M, A]` and perturbed `[N, M, A]` goals.

    One call, not two: the clean rows are one more block of the same batched forward pass.
    """
    n, m, g_dim = perturbed_goal.shape

    def tile(x):
        x = jnp.asarray(x)
        return jnp.broadcast_to(x[None], (n + 1,) + x.shape).reshape(((n + 1) * m,) + x.shape[1:])

    goals = jnp.concatenate([goal[None], perturbed_goal], axis=0).reshape((n + 1) * m, g_dim)
    mean, log_std = policy_output(policy_fn(params, jax.tree.map(tile, obs), goals), (n + 1) * m)
    mean, log_std = (x.reshape((n + 1, m) + x.shape[1:]) for x in (mean, log_std))
    return (mean[0], log_std[0]), (mean[1:], log_std[1:])


def _perturbed(policy_fn, params, obs, perturbed_goal):
    """(mean, log_std) `[N, M, A]` at the perturbed goals, in one call over N*M rows."""
    n, m, g_dim = perturbed_goal.shape

    def tile(x):
        x = jnp.asarray(x)
        return jnp.broadcast_to(x[None], (n,) + x.shape).reshape((n * m,) + x.shape[1:])

    mean, log_std = policy_output(policy_fn(params, jax.tree.map(tile, obs), perturbed_goal.reshape(n * m, g_dim)),
                                  n * m)
    return tuple(x.reshape((n, m) + x.shape[1:]) for x in (mean, log_std))


def _in_bfloat16(policy_fn):
    """`policy_fn` on bfloat16 params, giving float32 (mean, log_std).

    The observation and the perturbed goal stay float32: in bfloat16 a goal of 200 moves in steps
    of 1, and an offset below that would round away (our networks compute their first layer from
    them in float32 and the layers after it in the weights' bfloat16, `networks.MLP`).
    """
    def cast(x):
        x = jnp.asarray(x)
        return x.astype(jnp.bfloat16) if jnp.issubdtype(x.dtype, jnp.floating) else x

    def fn(params, obs, goal):
        mean, log_std = as_mean_log_std(policy_fn(jax.tree.map(cast, params), obs, goal))
        return mean.astype(jnp.float32), log_std.astype(jnp.float32)

    return fn


def _check_clean(clean, m: int, a: int):
    """The caller's clean (mean, log_std), which must be `[M, A]` with the policy's A."""
    mean, log_std = policy_output(clean, m, "clean")
    if mean.shape[1] != a:
        raise ValueError(f"clean has A = {mean.shape[1]} actions, the policy returns A = {a}")
    return mean, log_std


# ----------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class MSRConfig:
    """MSR hyper-parameters. Paper defaults: strength (lambda) = 1e-3, beta = 0.1, N = 16.

    ``epsilon=None`` means "use the task's default eps'" (the agents resolve it).
    ``margin="sample"`` is the per-sample hinge of Algorithm 1 / the authors' code;
    ``"batch"`` is Eq. 6. ``batch_fraction`` < 1 computes the loss on that share of the
    batch's rows, drawn afresh each step (an unbiased estimate of the per-sample hinge;
    ``margin="sample"`` only); None takes the preset's (the whole batch without one).
    ``clip_to_goal_box`` clips perturbed goals to the task's goal box,
    widened per sample to take in its own goal (a relabelled goal outside the box is never
    moved further than its perturbation); ``widen_goal_box=False`` clips to the box itself,
    as the authors' code does (a relabelled goal outside it is moved onto it).

    ε', β and λ (`TRACED`) are traced: the agents read them from the train state, one value per
    run, so runs that differ only in them (a sweep; a row and its MSR twin, whose plain half has
    MSR off, i.e. λ = 0) train in one vmapped program. The other fields fix that program (`static`).
    """

    TRACED: ClassVar[tuple[str, ...]] = ("epsilon", "beta", "strength")

    enabled: bool = False
    epsilon: tuple[float, ...] | float | None = None
    beta: float = 0.1
    num_perturbations: int = 16
    strength: float = 1e-3
    margin: Margin = "sample"
    stop_gradient_clean: bool = False
    clip_to_goal_box: bool = True
    widen_goal_box: bool = True
    precision: Precision = "float32"  # of the perturbed passes: "float32" or "bfloat16" (msr_loss)
    sampler: Sampler = "uniform"
    """Where the N perturbations come from: "uniform" (the paper) or "adversarial", the uniform
    draws pushed towards each sample's largest KL (msr_jax.worst_case.adversarial_perturbations)."""
    adversarial_steps: int = 1
    """K, the adversarial sampler's signed-gradient steps of each sample's KL, each one more
    forward and backward pass over the N*M rows (read with --algo.msr.sampler adversarial only)."""
    # Share of the batch's rows MSR is computed on (an unbiased subsample; msr_loss); None: the
    # preset's choice (msr_jax/presets.py), the whole batch where none is made.
    batch_fraction: float | None = None

    def __post_init__(self):
        _check_bool("MSRConfig.enabled", self.enabled)
        if self.epsilon is not None:  # stored as a hashable tuple where given as a sequence
            object.__setattr__(self, "epsilon", _check_numbers("MSRConfig.epsilon", self.epsilon, many=True))
        _check_numbers("MSRConfig.beta", self.beta)
        _check_numbers("MSRConfig.strength", self.strength)
        _check_count("MSRConfig.num_perturbations", self.num_perturbations)
        _check_choice("MSRConfig.margin", self.margin, MARGINS)
        for name in ("stop_gradient_clean", "clip_to_goal_box", "widen_goal_box"):
            _check_bool(f"MSRConfig.{name}", getattr(self, name))
        _check_choice("MSRConfig.precision", self.precision, PRECISIONS)
        _check_choice("MSRConfig.sampler", self.sampler, SAMPLERS)
        _check_count("MSRConfig.adversarial_steps", self.adversarial_steps)
        if self.batch_fraction is not None:
            check_batch_fraction("MSRConfig.batch_fraction", self.batch_fraction, self.margin)

    def static(self) -> MSRConfig:
        """What fixes the compiled program: this config with the traced fields and `enabled` at their defaults.

        Runs of one program share it: the traced fields are read from the train state, and a run of a
        program with MSR may have it off.
        """
        defaults = {f.name: f.default for f in dataclasses.fields(self) if f.name in (*self.TRACED, "enabled")}
        return dataclasses.replace(self, **defaults)


# ----------------------------------------------------------------------------- the rules
# One set of checks for msr_loss's arguments and MSRConfig's fields: each takes the name its
# message starts with ("beta" from msr_loss, "MSRConfig.beta" from the config).


def _check_options(margin: str, precision: str, batch_fraction: Any, **nonneg) -> None:
    """msr_loss's choices, its batch_fraction, and a negative or non-finite beta, strength or epsilon.

    Checked before anything is traced or allocated, so a wrong option is a one-line error.
    """
    _check_choice("margin", margin, MARGINS)
    _check_choice("precision", precision, PRECISIONS)
    check_batch_fraction("batch_fraction", batch_fraction, margin)
    for name, value in nonneg.items():
        _check_nonneg(name, value)


def _check_batch(obs, goal):
    """(goal as a float array, M, G); every obs leaf must lead with M.

    The goal is at least float32: in bfloat16 / float16 a perturbation below the goal's spacing
    rounds away.
    """
    goal = jnp.asarray(goal)
    if goal.ndim != 2:
        raise ValueError(f"goal must have shape [M, G], got shape {tuple(goal.shape)}")
    m, g_dim = goal.shape
    if m == 0:
        raise ValueError(f"empty batch: goal has shape {tuple(goal.shape)} (M = 0 samples)")
    if g_dim == 0:
        raise ValueError(f"goal has no dimensions to perturb: shape {tuple(goal.shape)} (G = 0)")
    for leaf in jax.tree.leaves(obs):
        if jnp.ndim(leaf) < 1 or jnp.shape(leaf)[0] != m:
            raise ValueError(f"every obs leaf must have leading dimension M = {m}, got shape {jnp.shape(leaf)}")
    if not jnp.issubdtype(goal.dtype, jnp.floating):
        goal = goal.astype(jnp.result_type(float))
    return goal.astype(jnp.promote_types(goal.dtype, jnp.float32)), m, g_dim


def _check_box(low: Any, high: Any) -> None:
    """Concrete goal bounds must not be NaN, and goal_low <= goal_high in every dimension."""
    lo, hi = _concrete("goal_low", low), _concrete("goal_high", high)
    for name, arr in (("goal_low", lo), ("goal_high", hi)):
        if arr is not None and np.any(np.isnan(arr)):
            raise ValueError(f"{name} has NaN entries: {arr.tolist()}")
    if lo is not None and hi is not None and np.any(lo > hi):
        dims = np.flatnonzero(np.broadcast_to(lo > hi, np.broadcast_shapes(lo.shape, hi.shape))).tolist()
        raise ValueError(f"goal_low > goal_high (dimension(s) {dims}): low {lo.tolist()}, high {hi.tolist()}")


def _as_goal_vector(name: str, value: Any, goal_dim: int) -> jax.Array:
    """Scalar or [G] -> array broadcastable against [..., G]; ValueError on wrong length."""
    arr = jnp.asarray(value)
    if arr.ndim == 0:
        return arr
    if arr.ndim == 1 and arr.shape[0] in (1, goal_dim):
        return arr
    raise ValueError(
        f"{name} must be a scalar or have shape [G] = [{goal_dim}], got shape {tuple(arr.shape)}"
    )


def _check_num_perturbations(n: Any) -> int:
    """N for msr_loss and sample_goal_perturbations: a count whose N goals fit an int32 index."""
    n = _check_count("num_perturbations", n)
    return _check_rows(n, n)


def _check_rows(n: int, rows: int) -> int:
    """`n` if the `rows` it makes (goals, or policy rows) fit an int32 index; ValueError otherwise."""
    if rows > INDEX_MAX:
        raise ValueError(f"num_perturbations N = {n} is too large: {rows} rows, beyond the int32 index limit "
                         "2**31 - 1")
    return n


def _check_count(name: str, n: Any) -> int:
    """`n` as a Python int >= 1: a Python or NumPy int, not a bool and not traced (it fixes the program)."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"{name} must be an int >= 1, got {n!r}")
    return int(n)


def _check_choice(name: str, value: Any, choices: tuple[str, ...]) -> None:
    """`value` must be one of `choices` (a Literal's arguments, e.g. MARGINS)."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")


def _check_bool(name: str, value: Any) -> None:
    """A switch must be a bool (NumPy's too): a truthy string or number would pass as True unseen."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {value!r}")


def _check_numbers(name: str, value: Any, many: bool = False) -> Any:
    """A config field's number: real, finite and >= 0 (`many`: or a non-empty sequence, returned as a tuple).

    The field is hashed into the compiled program, so a bool, string, array or tracer is refused
    here, where msr_loss takes them; the value rule is `_check_nonneg`'s, worded as the field's.
    """
    expected = "None, a finite number >= 0 or a non-empty tuple of them" if many else "a finite number >= 0"
    sequence = many and isinstance(value, (list, tuple, np.ndarray))
    entries = np.asarray(value, dtype=object).reshape(-1).tolist() if sequence else [value]
    if not entries or not all(_is_number(e) for e in entries):
        raise ValueError(f"{name} must be {expected}, got {value!r}")
    _check_nonneg(name, value, expected)
    return tuple(float(e) for e in entries) if sequence else value


def _check_nonneg(name: str, value: Any, expected: str | None = None) -> None:
    """Raise ValueError if ``value`` is concrete and has an entry < 0, NaN or infinite.

    An infinite eps', beta or lambda is no error later, only an inf or NaN loss. Traced values
    (under jit / vmap / grad) are not checked. `expected` words the refusal ("{name} must be
    {expected}"); without it, the message says which of finite and >= 0 failed.
    """
    arr = _concrete(name, value)
    if arr is None:
        return
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be {expected or 'finite (every entry)'}, got {value!r}")
    if not np.all(arr >= 0):
        raise ValueError(f"{name} must be {expected or '>= 0 (every entry)'}, got {value!r}")


def check_batch_fraction(name: str, fraction: Any, margin: str) -> None:
    """`fraction` must be a Python number in (0, 1] (it sets a shape), and 1 for the batch hinge.

    The batch hinge max(mean KL - beta, 0) is not a mean over rows, so a subsample would bias it.
    """
    if isinstance(fraction, bool) or not isinstance(fraction, (numbers.Real, np.floating, np.integer)) \
            or not 0 < fraction <= 1:
        raise ValueError(f"{name} must be a number in (0, 1] (not traced: it sets the rows' count), got {fraction!r}")
    if fraction < 1 and margin != "sample":
        raise ValueError(f"{name} < 1 needs margin 'sample': the batch hinge max(mean KL - beta, 0) is not a mean "
                         f"over rows, so a subsample would bias it (got {fraction!r} with margin {margin!r}; 1 takes "
                         "the whole batch)")


def _concrete(name: str, value: Any) -> np.ndarray | None:
    """`value` as a float64 array, or None if it is absent or traced (under jit / vmap / grad)."""
    if value is None or _is_tracer(value):
        return None
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a number (or an array of them), got {value!r}") from exc


def _is_number(x: Any) -> bool:
    """A real number (Python's or NumPy's), not a bool."""
    return isinstance(x, (numbers.Real, np.floating, np.integer)) and not isinstance(x, bool)


def _is_tracer(x: Any) -> bool:
    return isinstance(x, jax.core.Tracer)
