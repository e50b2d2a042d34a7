"""Tests for msr_jax.msr (MSR loss, Gaussian KL, perturbation sampling, MSRConfig)."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msr_jax.msr import (
    MSRConfig,
    gaussian_kl,
    msr_loss,
    sample_goal_perturbations,
)

# ----------------------------------------------------------------------------- fixtures

M, G, A, N = 3, 2, 2, 4
SIGMA = 0.5
W_LIN = np.array([[1.0, 0.0], [0.0, 2.0]], dtype=np.float32)  # action x goal


def linear_policy(params, obs, goal):
    """mean = goal @ W^T (+ obs-independent), fixed std SIGMA -> KL = sum((W d)^2) / (2 sigma^2)."""
    mean = goal @ params["W"].T
    log_std = jnp.full(mean.shape, math.log(SIGMA))
    return mean, log_std


def lin_params():
    return {"W": jnp.asarray(W_LIN)}


def init_mlp(key, obs_dim=3, goal_dim=G, hidden=8, act_dim=A):
    k1, k2, k3 = jax.random.split(key, 3)
    return {
        "w1": jax.random.normal(k1, (obs_dim + goal_dim, hidden)) * 0.5,
        "b1": jnp.zeros(hidden),
        "wm": jax.random.normal(k2, (hidden, act_dim)) * 0.5,
        "ws": jax.random.normal(k3, (hidden, act_dim)) * 0.5,
    }


def mlp_policy(params, obs, goal):
    h = jnp.tanh(jnp.concatenate([obs, goal], axis=-1) @ params["w1"] + params["b1"])
    return h @ params["wm"], 0.3 * jnp.tanh(h @ params["ws"])


def batch(key, m=M):
    k1, k2 = jax.random.split(key)
    return jax.random.normal(k1, (m, 3)), jax.random.uniform(k2, (m, G), minval=-1.0, maxval=1.0)


# ----------------------------------------------------------------------------- gaussian_kl


def test_gaussian_kl_1d_by_hand():
    # p = N(1, 0.5^2), q = N(0, 1):  log(1/0.5) + (0.25 + 1^2) / (2 * 1) - 1/2
    expected = math.log(1.0 / 0.5) + (0.5**2 + (1.0 - 0.0) ** 2) / (2 * 1.0**2) - 0.5
    assert expected == pytest.approx(0.8181471805599453)
    got = gaussian_kl(jnp.array([1.0]), jnp.log(jnp.array([0.5])), jnp.array([0.0]), jnp.array([0.0]))
    assert got.shape == ()
    np.testing.assert_allclose(got, expected, rtol=1e-6)


def test_gaussian_kl_2d_by_hand():
    # p: mean (0, 1), std (1, 2);  q: mean (1, -1), std (2, 1)
    d1 = math.log(2.0 / 1.0) + (1.0**2 + (0.0 - 1.0) ** 2) / (2 * 2.0**2) - 0.5  # 0.443147
    d2 = math.log(1.0 / 2.0) + (2.0**2 + (1.0 + 1.0) ** 2) / (2 * 1.0**2) - 0.5  # 2.806853
    expected = d1 + d2
    assert expected == pytest.approx(3.25)
    got = gaussian_kl(
        jnp.array([0.0, 1.0]), jnp.log(jnp.array([1.0, 2.0])), jnp.array([1.0, -1.0]), jnp.log(jnp.array([2.0, 1.0]))
    )
    np.testing.assert_allclose(got, expected, rtol=1e-6)
    # Batched: sums over the last axis only, broadcasts leading axes.
    got_b = gaussian_kl(
        jnp.array([[0.0, 1.0], [0.0, 1.0]]),
        jnp.log(jnp.array([1.0, 2.0])),
        jnp.array([[1.0, -1.0], [0.0, 1.0]]),
        jnp.log(jnp.array([[2.0, 1.0], [1.0, 2.0]])),
    )
    np.testing.assert_allclose(got_b, [expected, 0.0], rtol=1e-6, atol=1e-7)


def test_gaussian_kl_nonnegative_random_and_zero_on_equal():
    ks = jax.random.split(jax.random.PRNGKey(0), 4)
    shape = (500, 3)
    mp, mq = jax.random.normal(ks[0], shape) * 3, jax.random.normal(ks[1], shape) * 3
    lp, lq = jax.random.normal(ks[2], shape), jax.random.normal(ks[3], shape)
    kl = gaussian_kl(mp, lp, mq, lq)
    assert kl.shape == (500,)
    assert bool(jnp.all(kl >= 0.0)) and bool(jnp.all(jnp.isfinite(kl)))
    # Nearly-equal distributions: still >= 0 and tiny.
    kl_near = gaussian_kl(mp, lp, mp + 1e-4, lp + 1e-4)
    assert bool(jnp.all(kl_near >= 0.0)) and float(jnp.max(kl_near)) < 1e-5
    np.testing.assert_array_equal(gaussian_kl(mp, lp, mp, lp), np.zeros(500))


# ----------------------------------------------------------------------------- perturbations


def test_sample_goal_perturbations_shape_bounds_per_dim():
    eps = jnp.array([0.5, 0.0, 2.0])
    e = sample_goal_perturbations(jax.random.PRNGKey(1), 64, (10, 3), eps)
    assert e.shape == (64, 10, 3)
    a = np.abs(np.asarray(e))
    assert np.all(a[..., 0] <= 0.5) and np.all(a[..., 2] <= 2.0)
    np.testing.assert_array_equal(a[..., 1], 0.0)
    # Uniform on [-eps, eps]: reaches close to the bounds, mean ~ 0, both signs.
    assert a[..., 0].max() > 0.45 and a[..., 2].max() > 1.8
    assert abs(float(np.mean(np.asarray(e)[..., 2]))) < 0.15
    # Scalar epsilon and a bare goal shape.
    e2 = sample_goal_perturbations(jax.random.PRNGKey(1), 5, 3, 0.1)
    assert e2.shape == (5, 3) and float(jnp.max(jnp.abs(e2))) <= 0.1
    # Deterministic in the key, different across keys.
    np.testing.assert_array_equal(e, sample_goal_perturbations(jax.random.PRNGKey(1), 64, (10, 3), eps))
    assert not np.allclose(e, sample_goal_perturbations(jax.random.PRNGKey(2), 64, (10, 3), eps))


# ----------------------------------------------------------------------------- msr_loss values


def test_goal_independent_policy_gives_exactly_zero():
    def policy(params, obs, goal):
        mean = obs @ params
        return mean, jnp.full(mean.shape, -0.7)

    obs, goal = batch(jax.random.PRNGKey(0))
    params = jnp.ones((3, A))
    loss, info = msr_loss(policy, params, obs, goal, jax.random.PRNGKey(3), epsilon=1.0, beta=0.0, strength=1.0)
    assert float(loss) == 0.0
    assert float(info["kl_mean"]) == 0.0 and float(info["kl_max"]) == 0.0
    assert float(info["active_fraction"]) == 0.0


def test_hinge_is_zero_when_all_kl_below_beta():
    obs, goal = batch(jax.random.PRNGKey(0))
    # |d| <= 0.01 -> KL <= (0.01^2 + 4 * 0.01^2) / (2 * 0.25) = 1e-3 < beta = 0.1
    for margin in ("sample", "batch"):
        loss, info = msr_loss(
            linear_policy, lin_params(), obs, goal, jax.random.PRNGKey(0), epsilon=0.01, beta=0.1, margin=margin
        )
        assert float(loss) == 0.0
        assert 0.0 < float(info["kl_mean"]) <= float(info["kl_max"]) <= 1e-3 + 1e-9
        assert float(info["active_fraction"]) == 0.0


# N = 2, M = 2, G = 2. KL_ij = (d1^2 + 4 d2^2) / (2 * 0.5^2) = 2 d1^2 + 8 d2^2
PERT = np.array(
    [
        [[0.1, 0.0], [0.0, 0.1]],  # KL 0.02, 0.08
        [[0.3, 0.0], [0.1, 0.1]],  # KL 0.18, 0.10
    ],
    dtype=np.float32,
)
KL_HAND = np.array([[0.02, 0.08], [0.18, 0.10]])


def test_linear_policy_hand_computed_both_margins():
    obs = jnp.zeros((2, 3))
    goal = jnp.array([[0.2, -0.4], [0.5, 0.1]])
    beta, strength = 0.05, 2.0
    # per-sample hinge: mean(max(KL - 0.05, 0)) = (0 + 0.03 + 0.13 + 0.05) / 4 = 0.0525
    exp_sample = strength * np.mean(np.maximum(KL_HAND - beta, 0.0))
    assert exp_sample == pytest.approx(0.105)
    loss, info = msr_loss(
        linear_policy, lin_params(), obs, goal, None, perturbations=PERT, beta=beta, strength=strength
    )
    np.testing.assert_allclose(loss, exp_sample, rtol=1e-5)
    np.testing.assert_allclose(info["kl_mean"], 0.095, rtol=1e-5)
    np.testing.assert_allclose(info["kl_max"], 0.18, rtol=1e-5)
    assert float(info["active_fraction"]) == pytest.approx(0.75)
    assert info["active_fraction"].dtype == jnp.float32

    # batch hinge (Eq. 6): max(mean KL - beta, 0) = 0.095 - 0.05 = 0.045
    loss_b, info_b = msr_loss(
        linear_policy, lin_params(), obs, goal, None, perturbations=PERT, beta=beta, strength=strength, margin="batch"
    )
    np.testing.assert_allclose(loss_b, strength * 0.045, rtol=1e-4)
    assert float(info_b["active_fraction"]) == 1.0 and info_b["active_fraction"].dtype == jnp.float32
    # batch hinge with beta above the mean KL -> 0, though one term (0.18) exceeds it.
    loss_b2, info_b2 = msr_loss(
        linear_policy, lin_params(), obs, goal, None, perturbations=PERT, beta=0.12, margin="batch"
    )
    assert float(loss_b2) == 0.0 and float(info_b2["active_fraction"]) == 0.0
    loss_s2, info_s2 = msr_loss(linear_policy, lin_params(), obs, goal, None, perturbations=PERT, beta=0.12)
    np.testing.assert_allclose(loss_s2, 0.06 / 4, rtol=1e-4)  # only the 0.18 term: (0.18 - 0.12) / 4
    assert float(info_s2["active_fraction"]) == pytest.approx(0.25)


def test_bfloat16_perturbed_passes_stay_near_the_float32_loss():
    """precision="bfloat16": the perturbed rows in bfloat16 (8 bits of mantissa, a relative
    rounding of 2^-9 per input and weight). On the linear case the KL comes from mean
    differences of 0.1-0.4 against rounding of ~2e-3 in each mean, so within 2 %
    of the hand values; the clean outputs stay exactly float32."""
    obs = jnp.zeros((2, 3))
    goal = jnp.array([[0.2, -0.4], [0.5, 0.1]])
    loss, info = msr_loss(linear_policy, lin_params(), obs, goal, None, perturbations=PERT, beta=0.0,
                          precision="bfloat16")
    np.testing.assert_allclose(loss, np.mean(KL_HAND), rtol=0.02)
    np.testing.assert_allclose(info["kl_max"], 0.18, rtol=0.02)
    np.testing.assert_array_equal(np.asarray(info["clean_mean"]), np.asarray(goal @ W_LIN.T))
    # An MLP at N = 16: the loss within 2 %, its gradient pointing the same way (cosine > 0.99),
    # and not the float32 numbers (the option changes the arithmetic).
    params, obs, goal = _mlp_setup()
    key = jax.random.PRNGKey(5)

    def loss_of(p, precision):
        return msr_loss(mlp_policy, p, obs, goal, key, epsilon=0.3, beta=0.0, num_perturbations=16,
                        precision=precision)[0]

    (f32, g32), (b16, g16) = (jax.value_and_grad(loss_of)(params, p) for p in ("float32", "bfloat16"))
    assert float(f32) > 0 and float(b16) != float(f32)
    np.testing.assert_allclose(b16, f32, rtol=0.02)
    u, v = (np.concatenate([np.ravel(x) for x in jax.tree.leaves(g)]) for g in (g32, g16))
    assert u @ v / (np.linalg.norm(u) * np.linalg.norm(v)) > 0.99
    with pytest.raises(ValueError, match="precision must be one of"):
        msr_loss(linear_policy, lin_params(), obs, goal, None, perturbations=PERT, precision="fp8")
    with pytest.raises(ValueError, match="MSRConfig.precision must be one of"):
        MSRConfig(precision="float16")


def _mlp_setup():
    params = init_mlp(jax.random.PRNGKey(0))
    obs, goal = batch(jax.random.PRNGKey(1))
    return params, obs, goal


def test_batched_equals_python_loop_and_single_forward_pass():
    params, obs, goal = _mlp_setup()
    pert = sample_goal_perturbations(jax.random.PRNGKey(2), N, (M, G), jnp.array([0.5, 0.3]))
    beta, strength = 0.01, 0.7

    # Pytree observation with a non-flat leaf: {"a": [M, 1], "b": [M, 2, 1]} -> flat [M, 3]
    obs_tree = {"a": obs[:, :1], "b": obs[:, 1:].reshape(M, 2, 1)}
    calls = []

    def tree_policy(p, o, g):
        calls.append(g.shape[0])
        flat = jnp.concatenate([o["a"], o["b"].reshape(o["b"].shape[0], -1)], axis=-1)
        return mlp_policy(p, flat, g)

    loss, info = msr_loss(tree_policy, params, obs_tree, goal, None, perturbations=pert, beta=beta, strength=strength)
    assert calls == [(N + 1) * M]  # ONE call: M clean rows + N*M perturbed rows

    mc, lc = mlp_policy(params, obs, goal)
    kls = []
    for j in range(N):
        mp, lp = mlp_policy(params, obs, goal + pert[j])
        kls.append(gaussian_kl(mc, lc, mp, lp))
    kls = jnp.stack(kls)
    np.testing.assert_allclose(loss, strength * jnp.mean(jnp.maximum(kls - beta, 0.0)), rtol=1e-5)
    np.testing.assert_allclose(info["kl_mean"], jnp.mean(kls), rtol=1e-5)
    np.testing.assert_allclose(info["kl_max"], jnp.max(kls), rtol=1e-5)
    np.testing.assert_allclose(info["active_fraction"], jnp.mean(kls > beta), rtol=1e-6)
    assert float(loss) > 0.0


def test_jit_equals_eager_and_sampling_uses_key():
    params, obs, goal = _mlp_setup()
    kw = dict(epsilon=jnp.array([0.5, 0.3]), beta=0.01, strength=1.0, num_perturbations=N)
    key = jax.random.PRNGKey(5)
    loss_e, info_e = msr_loss(mlp_policy, params, obs, goal, key, **kw)
    f = jax.jit(lambda p, k: msr_loss(mlp_policy, p, obs, goal, k, **kw))
    loss_j, info_j = f(params, key)
    np.testing.assert_allclose(loss_j, loss_e, rtol=1e-5)
    for k in ("kl_mean", "kl_max", "active_fraction"):
        np.testing.assert_allclose(info_j[k], info_e[k], rtol=1e-5)
    # Same as giving the sampled perturbations explicitly.
    pert = sample_goal_perturbations(key, N, (M, G), kw["epsilon"])
    loss_p, _ = msr_loss(mlp_policy, params, obs, goal, None, perturbations=pert, beta=0.01)
    np.testing.assert_allclose(loss_p, loss_e, rtol=1e-5)
    # A different key gives a different loss.
    assert float(f(params, jax.random.PRNGKey(6))[0]) != pytest.approx(float(loss_j), rel=1e-4)


def test_gradients_flow_through_both_branches():
    params, obs, goal = _mlp_setup()
    pert = sample_goal_perturbations(jax.random.PRNGKey(2), N, (M, G), 0.5)

    def loss_fn(p, sg):
        return msr_loss(mlp_policy, p, obs, goal, None, perturbations=pert, beta=0.0, stop_gradient_clean=sg)[0]

    g_full = jax.grad(loss_fn)(params, False)
    g_sg = jax.grad(loss_fn)(params, True)
    flat_full = jnp.concatenate([x.ravel() for x in jax.tree.leaves(g_full)])
    flat_sg = jnp.concatenate([x.ravel() for x in jax.tree.leaves(g_sg)])
    assert bool(jnp.all(jnp.isfinite(flat_full))) and bool(jnp.all(jnp.isfinite(flat_sg)))
    assert float(jnp.linalg.norm(flat_full)) > 1e-6 and float(jnp.linalg.norm(flat_sg)) > 1e-6
    assert float(jnp.linalg.norm(flat_full - flat_sg)) > 1e-6
    # Same loss value either way.
    np.testing.assert_allclose(loss_fn(params, True), loss_fn(params, False), rtol=1e-6)

    # Full gradient = gradient via the clean branch + gradient via the perturbed branch
    # (reference: a Python loop with separate parameters for each branch).
    def two_param_loss(p_clean, p_pert):
        mc, lc = mlp_policy(p_clean, obs, goal)
        kls = [gaussian_kl(mc, lc, *mlp_policy(p_pert, obs, goal + pert[j])) for j in range(N)]
        return jnp.mean(jnp.stack(kls))

    g_c, g_p = jax.grad(two_param_loss, argnums=(0, 1))(params, params)
    for a, b, c in zip(jax.tree.leaves(g_full), jax.tree.leaves(g_c), jax.tree.leaves(g_p)):
        np.testing.assert_allclose(a, b + c, rtol=1e-4, atol=1e-6)
    for a, c in zip(jax.tree.leaves(g_sg), jax.tree.leaves(g_p)):
        np.testing.assert_allclose(a, c, rtol=1e-4, atol=1e-6)
    assert float(sum(jnp.sum(jnp.abs(x)) for x in jax.tree.leaves(g_c))) > 1e-6


@pytest.mark.parametrize("stop_gradient_clean", [False, True])
def test_clean_outputs_are_the_policy_on_clean_goals_with_their_gradient(stop_gradient_clean):
    # Agents reuse info's clean (mean, log_std) for their own loss instead of a second
    # forward pass, so they must equal pi(.|s, g) and differentiate like it, whatever
    # stop_gradient_clean does to the KL.
    params, obs, goal = _mlp_setup()
    key = jax.random.PRNGKey(5)
    _, info = msr_loss(mlp_policy, params, obs, goal, key, epsilon=0.3, stop_gradient_clean=stop_gradient_clean)
    mean, log_std = mlp_policy(params, obs, goal)
    np.testing.assert_allclose(info["clean_mean"], mean, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(info["clean_log_std"], log_std, rtol=1e-6, atol=1e-7)

    def via_info(p):
        _, inf = msr_loss(mlp_policy, p, obs, goal, key, epsilon=0.3, stop_gradient_clean=stop_gradient_clean)
        return jnp.sum(inf["clean_mean"] ** 2) + jnp.sum(jnp.sin(inf["clean_log_std"]))

    def direct(p):
        m, ls = mlp_policy(p, obs, goal)
        return jnp.sum(m**2) + jnp.sum(jnp.sin(ls))

    for a, b in zip(jax.tree.leaves(jax.grad(via_info)(params)), jax.tree.leaves(jax.grad(direct)(params))):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_vmap_over_keys_and_beta_strength_epsilon():
    params, obs, goal = _mlp_setup()
    keys = jax.random.split(jax.random.PRNGKey(0), 3)

    def f(k):
        return msr_loss(mlp_policy, params, obs, goal, k, epsilon=0.5, beta=0.0, num_perturbations=N)[0]

    losses = jax.vmap(f)(keys)
    assert losses.shape == (3,)
    for i in range(3):
        np.testing.assert_allclose(losses[i], f(keys[i]), rtol=1e-5)
    assert len({round(float(x), 7) for x in losses}) == 3

    # vmap over beta with the linear policy: values known by hand (KL_HAND).
    obs2 = jnp.zeros((2, 3))
    goal2 = jnp.zeros((2, G))
    betas = jnp.array([0.0, 0.05, 0.1, 0.2])

    def fb(b, s):
        return msr_loss(linear_policy, lin_params(), obs2, goal2, None, perturbations=PERT, beta=b, strength=s)[0]

    got = jax.vmap(fb, in_axes=(0, None))(betas, 1.0)
    expected = [np.mean(np.maximum(KL_HAND - b, 0.0)) for b in [0.0, 0.05, 0.1, 0.2]]
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-7)
    # vmap over strength: linear in it.
    got_s = jax.vmap(fb, in_axes=(None, 0))(0.05, jnp.array([0.0, 1.0, 3.0]))
    np.testing.assert_allclose(got_s, np.array([0.0, 1.0, 3.0]) * 0.0525, rtol=1e-4, atol=1e-7)

    # vmap over a per-dimension epsilon: eps = 0 -> loss 0; loss grows with eps.
    def fe(eps):
        return msr_loss(mlp_policy, params, obs, goal, keys[0], epsilon=eps, beta=0.0, num_perturbations=N)[0]

    eps_b = jnp.array([[0.0, 0.0], [0.1, 0.1], [0.5, 0.5]])
    got_e = jax.vmap(fe)(eps_b)
    assert abs(float(got_e[0])) < 1e-10 and 1e-6 < float(got_e[1]) < float(got_e[2])
    np.testing.assert_allclose(got_e[2], fe(eps_b[2]), rtol=1e-5)


def test_traced_negative_hyperparameters_do_not_raise():
    obs, goal = jnp.zeros((2, 3)), jnp.zeros((2, G))
    f = jax.jit(
        lambda b: msr_loss(linear_policy, lin_params(), obs, goal, None, perturbations=PERT, beta=b)[0]
    )
    # beta < 0 under jit is not checked; hinge then just adds |beta| to every term.
    np.testing.assert_allclose(f(-0.01), np.mean(KL_HAND + 0.01), rtol=1e-4)


def test_clipping_to_goal_box():
    obs = jnp.zeros((3, 3))
    # The second and third goals lie outside the box [0, 1]^2 (relabelled ones, say).
    goal = jnp.array([[0.95, 0.5], [1.5, 0.5], [1.5, 0.5]])
    pert = jnp.array([[[0.2, 0.0], [0.2, 0.0], [-0.2, 0.0]]])  # N = 1
    kw = dict(perturbations=pert, beta=0.0)
    # Unclipped: KL = 2 * 0.2^2 each
    loss_u, info_u = msr_loss(linear_policy, lin_params(), obs, goal, None, **kw)
    np.testing.assert_allclose(info_u["kl_max"], 0.08, rtol=1e-5)
    np.testing.assert_allclose(loss_u, 0.08, rtol=1e-5)
    # Clipped to [0, 1], the box widened to take in each goal itself: the first goal moves only
    # 0.05; the second would leave further and stays; the third moves by its own 0.2. No goal
    # moves by more than its perturbation.
    loss_c, info_c = msr_loss(linear_policy, lin_params(), obs, goal, None, goal_low=0.0, goal_high=1.0, **kw)
    kl_c = np.array([2 * 0.05**2, 0.0, 2 * 0.2**2])
    np.testing.assert_allclose(loss_c, kl_c.mean(), rtol=1e-4)
    np.testing.assert_allclose(info_c["kl_max"], 0.08, rtol=1e-5)
    # Only an upper bound, per dimension ([G] arrays).
    loss_h, _ = msr_loss(linear_policy, lin_params(), obs, goal, None, goal_high=jnp.array([1.0, 1.0]), **kw)
    np.testing.assert_allclose(loss_h, kl_c.mean(), rtol=1e-4)
    # Only a lower bound far below: no effect.
    loss_l, _ = msr_loss(linear_policy, lin_params(), obs, goal, None, goal_low=np.array([-5.0, -5.0]), **kw)
    np.testing.assert_allclose(loss_l, loss_u, rtol=1e-6)
    # Sampled perturbations stay within the box.
    seen = []

    def spy(params, o, g):
        seen.append(g)
        return linear_policy(params, o, g)

    msr_loss(spy, lin_params(), obs[:2], jnp.array([[0.99, 0.01], [0.5, 0.5]]), jax.random.PRNGKey(0),
             epsilon=0.3, goal_low=0.0, goal_high=1.0, num_perturbations=8)
    pg = np.asarray(seen[-1])
    assert pg.shape == ((8 + 1) * 2, G) and pg.min() >= 0.0 and pg.max() <= 1.0
    assert np.abs(pg[2:] - np.tile([[0.99, 0.01], [0.5, 0.5]], (8, 1))).max() <= 0.3 + 1e-6


class DiagNormal:
    """distrax-like MultivariateNormalDiag: .loc and .scale_diag."""

    def __init__(self, loc, scale_diag):
        self.loc = loc
        self.scale_diag = scale_diag


class Normal:
    """distrax/tfp-like Normal: .loc and .scale."""

    def __init__(self, loc, scale):
        self.loc = loc
        self.scale = scale


def test_distribution_object_policy_matches_tuple_form():
    params, obs, goal = _mlp_setup()
    pert = sample_goal_perturbations(jax.random.PRNGKey(2), N, (M, G), 0.5)
    kw = dict(perturbations=pert, beta=0.01, strength=0.5)

    def dist_policy(p, o, g):
        m, ls = mlp_policy(p, o, g)
        return DiagNormal(m, jnp.exp(ls))

    def normal_policy(p, o, g):
        m, ls = mlp_policy(p, o, g)
        return Normal(m, jnp.exp(ls))

    class LinOpDiag:  # tfp-like LinearOperatorDiag
        def __init__(self, d):
            self._d = d

        def diag_part(self):
            return self._d

    class Squashed:  # distrax.Transformed-like wrapper exposing the pre-tanh base distribution
        def __init__(self, base):
            self.distribution = base

    def linop_policy(p, o, g):
        m, ls = mlp_policy(p, o, g)
        return Normal(m, LinOpDiag(jnp.exp(ls)))

    def squashed_policy(p, o, g):
        return Squashed(dist_policy(p, o, g))

    ref, ref_info = msr_loss(mlp_policy, params, obs, goal, None, **kw)
    assert float(ref) > 0.0
    for pol in (dist_policy, normal_policy, linop_policy, squashed_policy):
        loss, info = msr_loss(pol, params, obs, goal, None, **kw)
        np.testing.assert_allclose(loss, ref, rtol=1e-5)
        np.testing.assert_allclose(info["kl_mean"], ref_info["kl_mean"], rtol=1e-5)
    # Also under jit + grad (the object is built inside the trace).
    g_ref = jax.grad(lambda p: msr_loss(mlp_policy, p, obs, goal, None, **kw)[0])(params)
    g_obj = jax.jit(jax.grad(lambda p: msr_loss(dist_policy, p, obs, goal, None, **kw)[0]))(params)
    for a, b in zip(jax.tree.leaves(g_ref), jax.tree.leaves(g_obj)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-7)


def test_the_distribution_adapter_reads_mean_and_log_std():
    # msr_jax.distributions is where a policy's output is read; msr_loss calls it on every pass.
    from msr_jax.distributions import as_mean_log_std, policy_output

    mean, std = jnp.arange(6.0).reshape(3, 2), jnp.full((3, 2), 0.5)
    for out in ((mean, jnp.log(std)), DiagNormal(mean, std), Normal(mean, std)):
        got_mean, got_log_std = as_mean_log_std(out)
        np.testing.assert_array_equal(got_mean, mean)
        np.testing.assert_allclose(got_log_std, jnp.log(std), rtol=1e-6)
    assert policy_output((mean, jnp.log(std[0])), 3)[1].shape == (3, 2)  # a state-independent log_std
    with pytest.raises(ValueError, match=r"^clean: mean must have shape \[rows, A\] = \[4, A\]"):
        policy_output((mean, jnp.log(std)), 4, "clean")
    with pytest.raises(ValueError, match="^policy_fn must return"):
        as_mean_log_std(mean)


def test_state_independent_log_std_is_broadcast():
    def policy(p, o, g):
        return g @ p["W"].T, jnp.full((A,), math.log(SIGMA))  # log_std of shape [A]

    obs, goal = jnp.zeros((2, 3)), jnp.zeros((2, G))
    loss, info = msr_loss(policy, lin_params(), obs, goal, None, perturbations=PERT, beta=0.0)
    np.testing.assert_allclose(loss, KL_HAND.mean(), rtol=1e-4)


# ----------------------------------------------------------------------------- validation


def test_invalid_arguments_raise_value_error():
    obs, goal = jnp.zeros((2, 3)), jnp.zeros((2, G))
    key = jax.random.PRNGKey(0)

    def call(**kw):
        base = dict(epsilon=0.1)
        base.update(kw)
        return msr_loss(linear_policy, lin_params(), obs, goal, key, **base)

    with pytest.raises(ValueError, match="sample.*batch"):
        call(margin="mean")
    for bad_n in (0, -3, 2.5, True, "4"):
        with pytest.raises(ValueError, match="num_perturbations"):
            call(num_perturbations=bad_n)
    with pytest.raises(ValueError, match="beta"):
        call(beta=-0.1)
    with pytest.raises(ValueError, match="beta"):
        call(beta=np.float32(-1.0))
    with pytest.raises(ValueError, match="strength"):
        call(strength=-1e-3)
    with pytest.raises(ValueError, match="epsilon"):
        call(epsilon=-0.1)
    with pytest.raises(ValueError, match="epsilon"):
        call(epsilon=np.array([0.1, -0.1]))
    with pytest.raises(ValueError, match="epsilon"):
        call(epsilon=[0.1, 0.1, 0.1])  # G = 2
    with pytest.raises(ValueError, match="epsilon"):
        msr_loss(linear_policy, lin_params(), obs, goal, key)  # no epsilon, no perturbations
    with pytest.raises(ValueError, match="perturbations"):
        call(perturbations=jnp.zeros((4, 2)))
    with pytest.raises(ValueError, match="perturbations"):
        call(perturbations=jnp.zeros((4, 3, G)))
    with pytest.raises(ValueError, match="goal"):
        msr_loss(linear_policy, lin_params(), obs, jnp.zeros((2,)), key, epsilon=0.1)
    with pytest.raises(ValueError, match="obs"):
        msr_loss(linear_policy, lin_params(), jnp.zeros((3, 3)), goal, key, epsilon=0.1)
    with pytest.raises(ValueError, match="goal_high"):
        call(goal_high=jnp.ones(3))
    with pytest.raises(ValueError, match="num_perturbations"):
        sample_goal_perturbations(key, 0, (2, G), 0.1)
    # Valid edge cases: zeros are allowed.
    loss, _ = call(beta=0.0, strength=0.0, epsilon=np.zeros(G), num_perturbations=1)
    assert float(loss) == 0.0


def test_msr_config_defaults_and_validation():
    c = MSRConfig()
    assert (c.enabled, c.epsilon, c.beta, c.num_perturbations, c.strength, c.margin) == (
        False, None, 0.1, 16, 1e-3, "sample")
    assert c.stop_gradient_clean is False and c.clip_to_goal_box is True
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.beta = 0.2  # type: ignore[misc]
    assert MSRConfig(epsilon=[1.0, 0.3, 0.3]).epsilon == (1.0, 0.3, 0.3)  # stored as a hashable tuple
    hash(MSRConfig(epsilon=[1.0, 0.3]))
    assert MSRConfig(epsilon=0.05, margin="batch", beta=0.0, strength=0.0).margin == "batch"

    bad = [
        (dict(num_perturbations=0), "num_perturbations"),
        (dict(num_perturbations=2.0), "num_perturbations"),
        (dict(beta=-0.1), "beta"),
        (dict(strength=-1.0), "strength"),
        (dict(epsilon=-0.1), "epsilon"),
        (dict(epsilon=(0.1, -0.2)), "epsilon"),
        (dict(epsilon=()), "epsilon"),
        (dict(margin="mean"), "margin"),
    ]
    for kw, field in bad:
        with pytest.raises(ValueError, match=field) as ei:
            MSRConfig(**kw)
        assert "\n" not in str(ei.value)
    with pytest.raises(ValueError, match="'sample', 'batch'"):
        MSRConfig(margin="x")


# ----------------------------------------------------------------------------- bad input, named in one line

W_ONE = np.array([[1.0, 2.0]], dtype=np.float32)  # A = 1 action from G = 2 goal dims


def _one_action(shape_mean, shape_log_std):
    """A linear A = 1 policy whose mean / log_std are reshaped by the given functions of the rows."""
    def policy(params, obs, goal):
        mean = goal @ params.T  # [rows, 1]
        rows = mean.shape[0]
        return mean.reshape(shape_mean(rows)), jnp.full(shape_log_std(rows), math.log(SIGMA))
    return policy


def _raises_one_line(expected: str, fn, *args, **kwargs):
    with pytest.raises(ValueError) as err:
        fn(*args, **kwargs)
    assert str(err.value) == expected


def test_one_action_policy_is_computed_by_hand_and_a_squeezed_output_is_refused():
    obs, goal = jnp.zeros((2, 3)), jnp.zeros((2, G))
    kw = dict(perturbations=PERT, beta=0.0)
    # [rows, 1]: KL_ij = (w . d_ij)^2 / (2 sigma^2) = 2 (d1 + 2 d2)^2
    kl = 2.0 * (PERT[..., 0] + 2.0 * PERT[..., 1]) ** 2  # [[0.02, 0.08], [0.18, 0.18]]
    loss, info = msr_loss(_one_action(lambda r: (r, 1), lambda r: (r, 1)), W_ONE, obs, goal, None, **kw)
    np.testing.assert_allclose(loss, kl.mean(), rtol=1e-5)
    np.testing.assert_allclose(info["kl_max"], 0.18, rtol=1e-5)
    rows = 3 * 2  # (N + 1) M
    squeezed = (f"policy_fn: mean must have shape [rows, A] = [{rows}, A], got shape ({rows},) "
                "(a squeezed action dim? A = 1 needs shape [rows, 1])")
    for log_std_shape in (lambda r: (r,), lambda r: (r, 1)):  # the second broadcast to [rows, rows] before
        _raises_one_line(squeezed, msr_loss, _one_action(lambda r: (r,), log_std_shape), W_ONE, obs, goal, None, **kw)
    _raises_one_line(f"policy_fn: log_std must have the shape of mean, [rows, A] = [{rows}, 1] (or [A] = [1]), "
                     f"got shape ({rows},)",
                     msr_loss, _one_action(lambda r: (r, 1), lambda r: (r,)), W_ONE, obs, goal, None, **kw)
    _raises_one_line("policy_fn: log_std must have the shape of mean, [rows, A] = [4, 1] (or [A] = [1]), "
                     "got shape (4, 2)",
                     msr_loss, _one_action(lambda r: (r, 1), lambda r: (r, 2)), W_ONE, obs, goal, None, **kw,
                     clean=(jnp.zeros((2, 1)), jnp.zeros((2, 1))))
    _raises_one_line("clean: mean must have shape [rows, A] = [2, A], got shape (2,) (a squeezed action dim? "
                     "A = 1 needs shape [rows, 1])",
                     msr_loss, _one_action(lambda r: (r, 1), lambda r: (r, 1)), W_ONE, obs, goal, None, **kw,
                     clean=(jnp.zeros(2), jnp.zeros(2)))
    _raises_one_line("clean has A = 2 actions, the policy returns A = 1",
                     msr_loss, _one_action(lambda r: (r, 1), lambda r: (r, 1)), W_ONE, obs, goal, None, **kw,
                     clean=(jnp.zeros((2, 2)), jnp.zeros((2, 2))))


def test_empty_batch_and_too_many_perturbations_are_named():
    key = jax.random.PRNGKey(0)
    obs, goal = jnp.zeros((3, 3)), jnp.zeros((3, G))
    _raises_one_line("empty batch: goal has shape (0, 2) (M = 0 samples)",
                     msr_loss, linear_policy, lin_params(), jnp.zeros((0, 3)), jnp.zeros((0, G)), key, epsilon=0.1)
    _raises_one_line("goal has no dimensions to perturb: shape (3, 0) (G = 0)",
                     msr_loss, linear_policy, lin_params(), obs, jnp.zeros((3, 0)), key, epsilon=0.1)
    n = 2**70
    _raises_one_line(f"num_perturbations N = {n} is too large: {n} rows, beyond the int32 index limit 2**31 - 1",
                     msr_loss, linear_policy, lin_params(), obs, goal, key, epsilon=0.1, num_perturbations=n)
    # N itself fits, (N + 1) M = (2**30 + 1) * 3 = 3221225475 policy rows do not.
    _raises_one_line("num_perturbations N = 1073741824 is too large: 3221225475 rows, beyond the int32 index limit "
                     "2**31 - 1", msr_loss, linear_policy, lin_params(), obs, goal, key, epsilon=0.1,
                     num_perturbations=2**30)
    _raises_one_line("num_perturbations N = 1073741824 is too large: 3221225472 rows, beyond the int32 index limit "
                     "2**31 - 1", sample_goal_perturbations, key, 2**30, (3, G), 0.1)


def test_goal_box_and_non_finite_hyperparameters_are_named():
    obs, goal = jnp.zeros((2, 3)), jnp.zeros((2, G))

    def call(**kw):
        return msr_loss(linear_policy, lin_params(), obs, goal, jax.random.PRNGKey(0), **{"epsilon": 0.1, **kw})

    _raises_one_line("goal_low > goal_high (dimension(s) [1]): low [-1.0, 1.0], high [1.0, 0.5]",
                     call, goal_low=[-1.0, 1.0], goal_high=[1.0, 0.5])
    _raises_one_line("goal_low has NaN entries: [nan, 0.0]", call, goal_low=[np.nan, 0.0])
    _raises_one_line("epsilon must be finite (every entry), got inf", call, epsilon=np.inf)
    _raises_one_line("epsilon must be finite (every entry), got [0.1, inf]", call, epsilon=[0.1, np.inf])
    _raises_one_line("beta must be finite (every entry), got inf", call, beta=float("inf"))
    _raises_one_line("strength must be finite (every entry), got nan", call, strength=float("nan"))
    _raises_one_line("perturbations must be finite (every entry)", call,
                     perturbations=np.where(PERT == 0.3, np.inf, PERT))
    # A box with low == high in a dimension (a goal coordinate the task fixes) is fine.
    loss, _ = call(goal_low=[-1.0, 0.0], goal_high=[1.0, 0.0], beta=0.0, perturbations=PERT)
    # d2 clipped to 0 (goal 0 is inside the box): KL = 2 d1^2 -> [[0.02, 0], [0.18, 0.02]]
    np.testing.assert_allclose(loss, (0.02 + 0.18 + 0.02) / 4, rtol=1e-4)


def test_traced_non_finite_hyperparameters_still_trace():
    obs, goal = jnp.zeros((2, 3)), jnp.zeros((2, G))

    def loss(beta, strength, eps):
        return msr_loss(linear_policy, lin_params(), obs, goal, jax.random.PRNGKey(0), epsilon=eps, beta=beta,
                        strength=strength, goal_low=-eps, goal_high=eps)[0]

    # Traced values are not checked (no raise); the arithmetic then runs as written:
    assert float(jax.jit(loss)(0.0, jnp.inf, 0.1)) == np.inf  # inf * a positive mean KL
    assert float(jax.jit(loss)(jnp.inf, 1.0, 0.1)) == 0.0  # max(KL - inf, 0) = 0
    hinge = float(loss(0.0, 1.0, 0.1))  # mean KL, beta 0
    assert hinge > 0.0
    np.testing.assert_allclose(jax.vmap(loss, in_axes=(0, None, None))(jnp.array([0.0, jnp.inf]), 1.0, 0.1),
                               [hinge, 0.0], rtol=1e-6)
    np.testing.assert_allclose(jax.grad(loss, argnums=1)(0.0, jnp.inf, 0.1), hinge, rtol=1e-6)  # d/d lambda


def test_msr_config_refuses_non_finite_values():
    for kw, field in ((dict(beta=float("inf")), "beta"), (dict(strength=np.float32("nan")), "strength"),
                      (dict(epsilon=float("inf")), "epsilon"), (dict(epsilon=(0.1, float("inf"))), "epsilon")):
        with pytest.raises(ValueError, match=f"MSRConfig.{field} must be .*finite") as err:
            MSRConfig(**kw)
        assert "\n" not in str(err.value)


def test_msr_loss_and_msr_config_share_one_rule_per_option():
    # One set of rules: msr_loss names the argument, MSRConfig the field, in the same words.
    obs, goal = jnp.zeros((2, 3)), jnp.zeros((2, G))
    for kw in (dict(num_perturbations=0), dict(num_perturbations=2.5), dict(margin="mean"), dict(precision="fp8"),
               dict(batch_fraction=1.5), dict(margin="batch", batch_fraction=0.5)):
        with pytest.raises(ValueError) as loss_err:
            msr_loss(linear_policy, lin_params(), obs, goal, jax.random.PRNGKey(0), epsilon=0.1, **kw)
        with pytest.raises(ValueError) as config_err:
            MSRConfig(**kw)
        assert str(config_err.value) == "MSRConfig." + str(loss_err.value)
    # beta, strength and epsilon: the same rule (finite, >= 0), worded for a config field's number.
    with pytest.raises(ValueError, match=r"^MSRConfig.beta must be a finite number >= 0, got -0.1$"):
        MSRConfig(beta=-0.1)
    with pytest.raises(ValueError, match=r"^MSRConfig.beta must be a finite number >= 0, got True$"):
        MSRConfig(beta=True)  # msr_loss takes arrays and tracers; a config field is a number


# ----------------------------------------------------------------------------- batch_fraction

M_SUB, N_SUB, K_KEYS = 8, 3, 4096


def _subsample_setup():
    """An MLP, M_SUB rows and fixed perturbations: with the perturbations given, the subsample
    is the only thing the key draws."""
    params = init_mlp(jax.random.PRNGKey(3))
    obs, goal = batch(jax.random.PRNGKey(4), m=M_SUB)
    pert = sample_goal_perturbations(jax.random.PRNGKey(5), N_SUB, (M_SUB, G), 0.4)
    return params, obs, goal, pert


def _per_row(params, obs, goal, pert, beta):
    """Each row's own loss h_i (the loss of a batch of that row alone) and its gradient, stacked."""
    def one(i):
        return jax.value_and_grad(lambda p: msr_loss(mlp_policy, p, obs[i:i + 1], goal[i:i + 1], None,
                                                     perturbations=pert[:, i:i + 1], beta=beta)[0])(params)

    hs, gs = zip(*(one(i) for i in range(M_SUB)))
    return np.array(hs, np.float64), jax.tree.map(lambda *g: np.stack(g).astype(np.float64), *gs)


def test_batch_fraction_one_is_the_full_batch_loss_exactly():
    """At 1 the key draws the perturbations alone, as without the option: bit for bit the
    loss of those perturbations given explicitly."""
    params, obs, goal, _ = _subsample_setup()
    key = jax.random.PRNGKey(11)
    pert = sample_goal_perturbations(key, N_SUB, (M_SUB, G), 0.4)
    full = msr_loss(mlp_policy, params, obs, goal, None, perturbations=pert, beta=0.01)[0]
    for fraction in (1, 1.0):
        got = msr_loss(mlp_policy, params, obs, goal, key, epsilon=0.4, num_perturbations=N_SUB, beta=0.01,
                       batch_fraction=fraction)[0]
        np.testing.assert_array_equal(np.asarray(got), np.asarray(full))


def test_batch_fraction_is_an_unbiased_subsample_of_rows():
    """k = ceil(0.25 * 8) = 2 rows drawn without replacement: the loss is the mean of h_i over
    2 distinct rows, each row in with probability k / M = 1/4. Over K keys the mean of the
    losses (and of their gradients) is the full-batch mean of h_i up to sampling noise, whose
    std is sqrt(s^2 / k * (M - k) / (M - 1) / K) for the population variance s^2 of h_i
    (sampling without replacement); 5 such stds bound it."""
    params, obs, goal, pert = _subsample_setup()
    beta = 0.01
    h, g = _per_row(params, obs, goal, pert, beta)
    full, full_grad = jax.value_and_grad(
        lambda p: msr_loss(mlp_policy, p, obs, goal, None, perturbations=pert, beta=beta)[0])(params)
    np.testing.assert_allclose(full, h.mean(), rtol=1e-5)  # the loss is a mean over rows
    assert h.std() > 0.1 * h.mean()  # rows differ: a subsample's loss is not the full one by accident

    def sub(key):
        (loss, info), grad = jax.value_and_grad(
            lambda p: msr_loss(mlp_policy, p, obs, goal, key, perturbations=pert, beta=beta, batch_fraction=0.25),
            has_aux=True)(params)
        return loss, grad, info["clean_mean"]

    losses, grads, clean = jax.jit(jax.vmap(sub))(jax.random.split(jax.random.PRNGKey(6), K_KEYS))
    k = 2
    assert clean.shape == (K_KEYS, k, A)
    # Which rows each key drew, read off the clean outputs: two distinct rows, and the loss is their mean.
    rows_mean = np.asarray(mlp_policy(params, obs, goal)[0])
    drawn = np.argmin(np.abs(np.asarray(clean)[:, :, None, :] - rows_mean[None, None]).sum(-1), axis=-1)
    assert np.all(drawn[:, 0] != drawn[:, 1])
    np.testing.assert_allclose(np.asarray(losses), h[drawn].mean(axis=1), rtol=1e-5)
    share = np.bincount(drawn.ravel(), minlength=M_SUB) / K_KEYS  # binomial: std sqrt(p (1 - p) / K)
    np.testing.assert_allclose(share, k / M_SUB, atol=5 * math.sqrt(0.25 * 0.75 / K_KEYS))

    def bound(values):  # 5 stds of the mean over K keys of a k-of-M subsample mean
        return 5 * np.sqrt(values.var(axis=0) / k * (M_SUB - k) / (M_SUB - 1) / K_KEYS)

    assert abs(float(np.mean(losses)) - float(full)) <= bound(h)
    for got, want, rows in zip(jax.tree.leaves(grads), jax.tree.leaves(full_grad), jax.tree.leaves(g)):
        np.testing.assert_array_less(np.abs(np.asarray(got, np.float64).mean(axis=0) - np.asarray(want)),
                                     bound(rows) + 1e-7)


def test_batch_fraction_is_refused_in_one_line_where_it_cannot_hold():
    params, obs, goal, pert = _subsample_setup()
    key = jax.random.PRNGKey(0)
    for bad in (0, 0.0, -0.5, 1.5, float("nan"), True, jnp.float32(0.5), "0.5"):
        with pytest.raises(ValueError, match="batch_fraction must be a number in \\(0, 1\\]") as err:
            msr_loss(mlp_policy, params, obs, goal, key, epsilon=0.1, batch_fraction=bad)
        assert "\n" not in str(err.value)
        with pytest.raises(ValueError, match="MSRConfig.batch_fraction must be a number in"):
            MSRConfig(batch_fraction=bad)
    with pytest.raises(ValueError, match="batch_fraction < 1 needs margin 'sample'"):
        msr_loss(mlp_policy, params, obs, goal, key, epsilon=0.1, margin="batch", batch_fraction=0.5)
    with pytest.raises(ValueError, match="MSRConfig.batch_fraction < 1 needs margin 'sample'"):
        MSRConfig(margin="batch", batch_fraction=0.5)
    with pytest.raises(ValueError, match="key is required when batch_fraction < 1"):
        msr_loss(mlp_policy, params, obs, goal, None, perturbations=pert, batch_fraction=0.5)
    assert MSRConfig().batch_fraction is None  # the preset chooses; the whole batch without one
    # The smallest fraction still takes one row; one row of M = 8 at 1/8.
    loss, info = msr_loss(mlp_policy, params, obs, goal, key, epsilon=0.1, batch_fraction=1e-6)
    assert info["clean_mean"].shape == (1, A) and np.isfinite(float(loss))
    assert msr_loss(mlp_policy, params, obs, goal, key, epsilon=0.1, batch_fraction=0.125)[1]["clean_mean"].shape \
        == (1, A)


# ----------------------------------------------------------------------------- low-precision goals


@pytest.mark.parametrize("dtype", [jnp.bfloat16, jnp.float16])
def test_low_precision_goals_are_perturbed_in_float32(dtype):
    """Goals of magnitude ~500: bfloat16 spaces them 2 apart and float16 0.25-0.5, so offsets of
    up to 0.1 added in their own dtype round away (the loss was 0). Perturbed in float32, the
    loss is the float32 goals' to the bit, and the linear policy's hand value
    mean_ij sum((W d_ij)^2) / (2 sigma^2), which does not depend on where the goal is."""
    goal32 = jnp.array([[500.0, -300.0], [120.0, 1000.0]], jnp.float32)
    goal = goal32.astype(dtype)
    assert np.array_equal(np.asarray(goal.astype(jnp.float32)), np.asarray(goal32))  # exact in both dtypes
    obs = jnp.zeros((2, 3))
    got, info = msr_loss(linear_policy, lin_params(), obs, goal, None, perturbations=PERT, beta=0.0)
    want = msr_loss(linear_policy, lin_params(), obs, goal32, None, perturbations=PERT, beta=0.0)[0]
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    np.testing.assert_allclose(got, KL_HAND.mean(), rtol=1e-2)  # float32 spacing at 1000: 6e-5 of 0.1
    assert info["clean_mean"].dtype == jnp.float32
    # Sampled offsets too: the same loss as from float32 goals, and not 0.
    key = jax.random.PRNGKey(2)
    sampled = [msr_loss(linear_policy, lin_params(), obs, g, key, epsilon=0.05, beta=0.0)[0] for g in (goal, goal32)]
    assert float(sampled[0]) > 0
    np.testing.assert_array_equal(np.asarray(sampled[0]), np.asarray(sampled[1]))


@pytest.mark.parametrize("goal, epsilon", [((100.0, -100.0), 0.1), ((1000.0, 1000.0), 0.1),
                                           ((201.0, 13.0, -33.0), (1.0, 0.3, 0.3))])
def test_bfloat16_keeps_the_perturbation_of_goals_far_from_zero(goal, epsilon):
    """The perturbed goal reaches the policy in float32 under precision="bfloat16": a goal of 100-1000
    (bfloat16 spaces those 0.5-8 apart) moved by 0.1 still moves. The policy sin(goal) has no
    weights to round, so its KL is float32's to rounding."""
    def sin_policy(params, obs, g):
        return jnp.sin(g), jnp.zeros_like(g)

    goals = jnp.tile(jnp.asarray(goal, jnp.float32), (64, 1)) + jnp.linspace(0, 1, 64)[:, None]
    obs = jnp.zeros((64, 1))

    def kl(precision):
        return msr_loss(sin_policy, None, obs, goals, jax.random.PRNGKey(0), epsilon=epsilon, beta=0.0,
                        strength=1.0, precision=precision)[1]["kl_mean"]

    f32 = float(kl("float32"))
    assert f32 > 1e-4  # where bfloat16 inputs gave 0: the offsets rounded away
    np.testing.assert_allclose(float(kl("bfloat16")), f32, rtol=1e-5)
