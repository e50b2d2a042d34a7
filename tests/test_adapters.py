"""Our tasks through other libraries' interfaces: gymnasium (its own env checker, the
GoalEnv dict, same-step autoreset) and Brax (its Env API, a full reset with a fresh goal,
and Brax's own PPO training on our env)."""

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from envs.adapters.gymnasium import GoalGymEnv, GoalVectorEnv


def test_one_env_passes_gymnasiums_own_env_checker():
    env = GoalGymEnv("point")
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    again, _ = env.reset(seed=3)
    assert all(np.array_equal(obs[k], again[k]) for k in obs)


def test_vector_env_resets_in_the_same_step_and_keeps_where_the_episode_ended():
    venv = GoalVectorEnv("point", num_envs=4)
    obs, _ = venv.reset(seed=0)
    assert venv.observation_space.contains(obs) and obs["observation"].shape == (4, venv.env.obs_dim)
    goals = obs["desired_goal"].copy()
    zero = np.zeros((4, venv.env.action_dim), np.float32)
    T = venv.env.max_episode_steps
    for t in range(T):  # standing still: no success, every episode hits the time limit at step T
        obs, reward, terminated, truncated, info = venv.step(zero)
        assert not terminated.any() and truncated.all() == (t == T - 1)
    final = info["final_obs"]
    assert info["_final_obs"].all()
    for i in range(4):
        # the episode ended on its own goal; the returned obs starts a new episode with a new one
        np.testing.assert_array_equal(final[i]["desired_goal"], goals[i])
        assert not np.allclose(obs["desired_goal"][i], goals[i])
        # point's dense reward, by hand: minus the distance still to go
        np.testing.assert_allclose(reward[i], -np.linalg.norm(final[i]["achieved_goal"] - goals[i]), rtol=1e-5)
    # compute_reward relabels over any batch shape with the same function
    ag = np.stack([final[i]["achieved_goal"] for i in range(4)])
    np.testing.assert_allclose(venv.compute_reward(ag[None], goals[None], None)[0], reward, rtol=1e-5)


def test_a_vector_env_needs_its_size():
    with pytest.raises(ValueError, match="needs num_envs >= 1"):
        GoalVectorEnv("point")


# ----------------------------------------------------------------------------- brax

from envs.adapters import brax as brax_adapter  # noqa: E402


def test_importing_the_brax_adapter_prints_no_warp_notice():
    """mujoco.mjx, which Brax imports, prints "Failed to import warp" (and mujoco_warp) when the
    optional warp package is absent; in a fresh process our adapter's import prints nothing."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", "import envs.adapters.brax"], capture_output=True, text=True,
                         timeout=300, cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert out.returncode == 0, out.stderr[-2000:]
    assert "warp" not in out.stdout + out.stderr and out.stdout == ""


def test_only_the_warp_notices_are_dropped(capsys):
    with brax_adapter._without_warp_notices():
        print("Failed to import warp: No module named 'warp'")
        print("kept: anything else")
        print("Failed to import mujoco_warp: No module named 'warp'")
    assert capsys.readouterr().out == "kept: anything else\n"


def test_brax_full_reset_gives_a_fresh_goal_where_brax_would_keep_the_first():
    env = brax_adapter.BraxGoalEnv.make("point", obs="dict")
    assert env.backend == "jax" and brax_adapter.BraxGoalEnv.make("reach", backend="mjx").backend == "mjx"
    wrapped = brax_adapter.wrap_env_fn(env, episode_length=5)
    state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), 3))
    first = state.obs["desired_goal"]
    step = jax.jit(wrapped.step)
    for _ in range(5):
        state = step(state, jnp.zeros((3, env.action_size)))
    assert np.asarray(state.done).all()
    assert not np.allclose(state.obs["desired_goal"], first)  # new episodes, new goals
    np.testing.assert_array_equal(state.info["final_obs"]["desired_goal"], first)


@pytest.mark.slow
def test_brax_ppo_learns_our_env():
    """Brax's own PPO on `point` through the adapter, in the shape of our fast PPO preset
    (64 envs x 64 steps, 4 minibatches, 5 epochs, tanh 64x64): from the untrained policy's
    few successes to most goals reached in 131k steps (0.89 seen here)."""
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo

    env = brax_adapter.BraxGoalEnv.make("point", obs="dict")
    seen = []
    ppo.train(
        environment=env, num_timesteps=131_072, episode_length=env.episode_length, wrap_env_fn=brax_adapter.wrap_env_fn,
        num_envs=64, unroll_length=64, batch_size=16, num_minibatches=4, num_updates_per_batch=5, learning_rate=3e-4,
        discounting=0.95, gae_lambda=0.95, clipping_epsilon=0.2, entropy_cost=0.0, max_grad_norm=0.5, num_evals=3,
        num_eval_envs=100, deterministic_eval=True, seed=0, progress_fn=lambda step, m: seen.append((step, m)),
        network_factory=functools.partial(ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=(64, 64),
                                          value_hidden_layer_sizes=(64, 64), activation=jax.nn.tanh))
    first, last = (float(m["eval/episode_success"]) for _, m in (seen[0], seen[-1]))
    assert seen[-1][0] >= 131_072 and first < 0.2  # summed over an episode; success ends it: a rate
    assert last >= 0.6 and last > first + 0.4
