"""The agents' pieces against hand-computed values, and their updates against their definitions."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from envs import make_env
from msr_jax.agents import make_train
from msr_jax.agents.ppo import PPOConfig, bootstrap_truncation, gae
from msr_jax.agents.sac import SACConfig, soft_q_target
from msr_jax.msr import MSRConfig


def test_gae_by_hand_stops_at_done_and_bootstraps_the_last_value():
    # One env, three steps, done after step 1; γ = 0.9, λ = 0.8, V(s_3) = 0.7.
    r = jnp.array([[1.0], [0.0], [2.0]])
    v = jnp.array([[0.5], [0.4], [0.3]])
    d = jnp.array([[False], [True], [False]])
    adv, ret = gae(r, v, d, jnp.array([0.7]), 0.9, 0.8)
    a2 = 2.0 + 0.9 * 0.7 - 0.3  # δ_2, nothing after it but V(s_3)
    a1 = 0.0 - 0.4  # done: no bootstrap, and the trace stops
    a0 = (1.0 + 0.9 * 0.4 - 0.5) + 0.9 * 0.8 * a1
    np.testing.assert_allclose(adv[:, 0], [a0, a1, a2], rtol=1e-6)
    np.testing.assert_allclose(ret[:, 0], [a0 + 0.5, a1 + 0.4, a2 + 0.3], rtol=1e-6)


def test_gae_with_lambda_one_is_the_discounted_return_minus_value():
    key = jax.random.PRNGKey(0)
    r, v = jax.random.normal(key, (2, 6, 3))
    d = jnp.zeros((6, 3), bool)
    last = jnp.array([0.2, -0.1, 0.4])
    _, ret = gae(r, v, d, last, 0.95, 1.0)
    expect, g = [], last
    for t in reversed(range(6)):
        g = r[t] + 0.95 * g
        expect.append(g)
    np.testing.assert_allclose(ret, jnp.stack(expect[::-1]), rtol=1e-5, atol=1e-6)


def test_truncation_is_bootstrapped_and_termination_is_not():
    reward = jnp.array([1.0, 1.0, 1.0, 1.0])
    terminated = jnp.array([False, True, False, True])
    truncated = jnp.array([False, False, True, True])
    final_value = jnp.array([5.0, 5.0, 5.0, 5.0])
    out = bootstrap_truncation(reward, terminated, truncated, final_value, 0.9)
    # Only the env cut by its time limit (and not terminated) gets γ·V(s_final).
    np.testing.assert_allclose(out, [1.0, 1.0, 1.0 + 0.9 * 5.0, 1.0])


def test_soft_q_target_takes_the_smaller_twin_and_stops_at_termination():
    reward = jnp.array([-1.0, -1.0])
    terminated = jnp.array([0.0, 1.0])
    q_next = jnp.array([[2.0, 3.0], [1.5, 4.0]])  # [twins, batch]
    next_logp = jnp.array([0.5, 0.5])
    out = soft_q_target(reward, terminated, q_next, next_logp, alpha=0.2, gamma=0.9)
    np.testing.assert_allclose(out, [-1.0 + 0.9 * (1.5 - 0.2 * 0.5), -1.0], rtol=1e-6)


def _sac(msr, **kw):
    cfg = SACConfig(num_envs=4, batch_size=32, buffer_size=512, learning_starts=32, chunk_steps=48,
                    total_steps=96, hidden=(32, 32), msr=msr, **kw)
    return make_train(cfg, make_env("point"))


def _ppo(msr):
    cfg = PPOConfig(num_envs=4, n_steps=16, minibatch_size=32, epochs=2, hidden=(32, 32), chunk_steps=64,
                    total_steps=128, msr=msr)
    return make_train(cfg, make_env("point"))


@pytest.mark.parametrize("build", [_sac, _ppo], ids=["sac", "ppo"])
def test_msr_at_zero_strength_trains_exactly_like_msr_off(build):
    # With λ = 0 MSR's gradient is left out of the actor's (what lets reproduce train a row and
    # its MSR twin in one program). PPO's updates are those of MSR off to the bit; SAC's agree
    # to float32 rounding, XLA fusing the larger program's arithmetic differently.
    on, off = build(MSRConfig(enabled=True, strength=0.0)), build(MSRConfig(enabled=False))
    s_on, m_on = jax.jit(on.train_chunk)(on.init(jax.random.PRNGKey(3)))
    s_off, m_off = jax.jit(off.train_chunk)(off.init(jax.random.PRNGKey(3)))
    assert float(m_on["msr_kl"]) > 0.0 and float(m_off["msr_kl"]) == 0.0  # MSR did run
    assert int(s_on.updates) > 0
    for a, b in zip(jax.tree.leaves(s_on.replace(msr_hp=None)), jax.tree.leaves(s_off.replace(msr_hp=None))):
        if build is _ppo:
            np.testing.assert_array_equal(a, b)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)


def test_msr_at_positive_strength_changes_the_actor_update():
    on, off = _sac(MSRConfig(enabled=True, strength=10.0, beta=0.0)), _sac(MSRConfig(enabled=False))
    s_on, _ = jax.jit(on.train_chunk)(on.init(jax.random.PRNGKey(3)))
    s_off, _ = jax.jit(off.train_chunk)(off.init(jax.random.PRNGKey(3)))
    diff = sum(float(jnp.abs(a - b).max()) for a, b in
               zip(jax.tree.leaves(s_on.actor_params), jax.tree.leaves(s_off.actor_params)))
    assert diff > 1e-3


def test_sac_target_networks_track_the_critic_by_polyak_averaging():
    # One vector step with one gradient step: Q' ← τ Q + (1 − τ) Q'.
    agent = make_train(SACConfig(num_envs=32, batch_size=32, buffer_size=512, learning_starts=0, chunk_steps=32,
                                 total_steps=64, hidden=(16,), tau=0.05), make_env("point"))
    before = agent.init(jax.random.PRNGKey(1))
    after, _ = jax.jit(agent.train_chunk)(before)
    assert int(after.updates) == 1
    expect = optax.incremental_update(after.q_params, before.q_target, 0.05)
    for a, b in zip(jax.tree.leaves(after.q_target), jax.tree.leaves(expect)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    moved = sum(float(jnp.abs(a - b).max()) for a, b in
                zip(jax.tree.leaves(after.q_params), jax.tree.leaves(before.q_params)))
    assert moved > 0.0


def test_sac_temperature_falls_while_the_policy_is_more_random_than_its_target():
    # A target entropy of −20 lies far below any entropy a 2-D tanh-Gaussian has here, so every
    # temperature step must lower log α (from log 1 = 0).
    agent = _sac(MSRConfig(enabled=False), target_entropy=-20.0, init_alpha=1.0)
    ts, _ = jax.jit(agent.train_chunk)(agent.init(jax.random.PRNGKey(0)))
    assert int(ts.updates) > 0
    assert float(ts.log_alpha) < 0.0


def test_ppo_loss_is_the_clipped_surrogate_plus_vf_coef_times_the_value_mse():
    # SB3's scaling (the paper's code): total = pg + vf_coef · mean((V − R)²) − ent_coef · H.
    from functools import partial

    from msr_jax.agents import ppo

    agent = _ppo(MSRConfig(enabled=False))
    assert agent.init.func is ppo.init
    p = agent.init.args[0]  # the PPO the agent's pieces close over
    ts = agent.init(jax.random.PRNGKey(0))
    obs, goal = ts.env_state.obs, ts.env_state.desired_goal
    mean, log_std = p.policy_dist(ts.params["actor"], obs, goal)
    value = p.critic.apply(ts.params["critic"], obs, goal)
    mb = ppo.Rollout(obs, goal, mean, jnp.zeros(4), value, jnp.zeros(4), jnp.zeros(4, bool))
    ret = value + jnp.array([1.0, -2.0, 0.5, 0.0])
    adv = jnp.array([1.0, -1.0, 2.0, 0.5])
    total, info = partial(ppo.loss_fn, p)(ts.params, mb, adv, ret)
    assert float(info["v_loss"]) == pytest.approx((1 + 4 + 0.25 + 0) / 4, rel=1e-5)
    # The actions are the means, so ratio = exp(log π(mean) − 0) and the surrogate is by hand:
    from msr_jax.distributions import gaussian_entropy, gaussian_log_prob

    ratio = jnp.exp(gaussian_log_prob(mean, mean, log_std))
    a = (adv - adv.mean()) / (adv.std() + 1e-8)
    pg = -jnp.minimum(ratio * a, jnp.clip(ratio, 0.8, 1.2) * a).mean()
    expect = pg + 0.5 * info["v_loss"] - 0.0 * gaussian_entropy(log_std).mean()
    assert float(total) == pytest.approx(float(expect), rel=1e-5)


def test_ppo_anneals_its_learning_rate_only_where_the_paper_did():
    from msr_jax.experiment import Experiment

    assert not Experiment.from_preset("ppo", "reach", "paper").algo.anneal_lr
    assert not Experiment.from_preset("ppo", "point", "fast").algo.anneal_lr
    assert Experiment.from_preset("ppo", "vvc", "paper").algo.anneal_lr
    assert Experiment.from_preset("ppo", "vvc", "fast").algo.anneal_lr
