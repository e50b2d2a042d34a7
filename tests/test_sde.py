"""gSDE (PPO's `use_sde`): the policy's state-dependent spread, the rollout's noise, its
log-probability and the KL MSR takes, each against a hand computation in numpy."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import make_env
from msr_jax.agents import make_train
from msr_jax.agents.ppo import PPOConfig
from msr_jax.distributions import gaussian_kl, gaussian_log_prob
from msr_jax.networks import GaussianActor


@pytest.fixture(scope="module")
def actor():
    net = GaussianActor(action_dim=2, hidden=(8, 6), log_std_init=-0.3, sde=True)
    obs, goal = jnp.linspace(-1, 1, 12).reshape(3, 4), jnp.array([[0.1, -0.2], [0.5, 0.3], [-0.7, 0.9]])
    params = net.init(jax.random.PRNGKey(0), obs, goal)
    # a σ matrix whose entries differ, so a wrong contraction shows
    log_sigma = params["params"]["log_std"]
    params["params"]["log_std"] = log_sigma + 0.1 * jnp.arange(log_sigma.size).reshape(log_sigma.shape) / 10
    return net, params, obs, goal


def by_hand(params, obs, goal):
    """(mean, std, φ) by a numpy forward pass of the tanh MLP."""
    p = jax.tree.map(np.asarray, params["params"])
    x = np.concatenate([np.asarray(obs), np.asarray(goal)], -1)
    for k in range(2):
        x = np.tanh(x @ p[f"Dense_{k}"]["kernel"] + p[f"Dense_{k}"]["bias"])
    mean = x @ p["Dense_2"]["kernel"] + p["Dense_2"]["bias"]
    var = np.array([[sum(x[r, i] ** 2 * math.exp(2 * p["log_std"][i, j]) for i in range(x.shape[1]))
                     for j in range(2)] for r in range(x.shape[0])])
    return mean, np.sqrt(var + 1e-6), x


def test_the_spread_depends_on_the_state_as_sum_of_squared_features_times_sigma_squared(actor):
    net, params, obs, goal = actor
    mean, log_std = net.apply(params, obs, goal)
    m, std, _ = by_hand(params, obs, goal)
    np.testing.assert_allclose(mean, m, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.exp(log_std), std, rtol=1e-5)
    assert np.ptp(np.asarray(log_std), axis=0).max() > 1e-3  # differs between states (and goals)


def test_the_rollout_noise_has_that_law_and_its_log_prob_is_the_gaussian_density(actor):
    net, params, obs, goal = actor
    cfg = PPOConfig(num_envs=3, n_steps=4, minibatch_size=12, hidden=(8, 6), use_sde=True, log_std_init=-0.3)
    ppo = make_train(cfg, make_env("point")).init.args[0]
    ppo = ppo._replace(actor=net)
    m, std, _ = by_hand(params, obs, goal)
    # many rollouts' matrices W ~ N(0, σ²): the action φ·W + μ is N(μ, std²) per dimension
    draws = jax.vmap(lambda k: ppo.sample(params, obs, goal, None, ppo.sde_noise(params, k))[0])(
        jax.random.split(jax.random.PRNGKey(1), 20000))
    np.testing.assert_allclose(draws.mean(0), m, atol=4 * std.max() / math.sqrt(20000) + 1e-4)
    np.testing.assert_allclose(draws.std(0), std, rtol=0.03)
    # within one rollout the noise is fixed: the same state gives the same action
    noise = ppo.sde_noise(params, jax.random.PRNGKey(2))
    a1, mean, log_std = ppo.sample(params, obs, goal, None, noise)
    a2, _, _ = ppo.sample(params, obs, goal, None, noise)
    np.testing.assert_array_equal(a1, a2)
    hand = [sum(-0.5 * ((a1[r, j] - m[r, j]) / std[r, j]) ** 2 - math.log(std[r, j] * math.sqrt(2 * math.pi))
                for j in range(2)) for r in range(3)]
    np.testing.assert_allclose(gaussian_log_prob(a1, mean, log_std), hand, rtol=1e-4)


def test_msr_sees_the_goal_in_the_spread_too(actor):
    net, params, obs, goal = actor
    g2 = goal + jnp.array([0.3, -0.2])
    m1, s1, _ = by_hand(params, obs, goal)
    m2, s2, _ = by_hand(params, obs, g2)
    hand = (np.log(s2 / s1) + (s1**2 + (m1 - m2) ** 2) / (2 * s2**2) - 0.5).sum(-1)  # KL(π_g ‖ π_g')
    (a, la), (b, lb) = net.apply(params, obs, goal), net.apply(params, obs, g2)
    np.testing.assert_allclose(gaussian_kl(a, la, b, lb), hand, rtol=1e-4, atol=1e-7)
    # the spread term alone is nonzero: a state-independent std would not give it
    assert float(np.abs(np.log(s2 / s1)).max()) > 1e-3


def test_the_paper_preset_explores_vvc_with_gsde_as_the_authors():
    from msr_jax.experiment import Experiment

    assert Experiment.from_preset("ppo", "vvc", "paper", platform="cpu").algo.use_sde
    assert not Experiment.from_preset("ppo", "vvc", "fast", platform="cpu").algo.use_sde
    assert not Experiment.from_preset("ppo", "reach", "paper", platform="cpu").algo.use_sde


@pytest.mark.slow
def test_ppo_with_gsde_learns_point(tmp_path):
    import train

    run = tmp_path / "run"
    train.main(["--algo", "ppo", "--task", "point", "--algo.use-sde", "--algo.log-std-init", "-1", "--run-dir",
                str(run), "--no-progress", "--eval-episodes", "200", "--continuity-goals", "0"])
    summary = json.loads((run / "summary.json").read_text())
    assert summary["success_rate"] >= 0.9, summary["success_rate"]
