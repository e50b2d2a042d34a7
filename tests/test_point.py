"""The `point` task and the env interface wrappers."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import AutoResetGoalEnv, make_env
from envs.point import PointConfig


def test_reset_samples_positions_and_goals_in_the_box():
    env = make_env("point")
    s = env.reset(jax.random.split(jax.random.PRNGKey(0), 512))
    assert s.obs.shape == (512, 4) and s.desired_goal.shape == (512, 2) and s.achieved_goal.shape == (512, 2)
    assert s.obs.dtype == jnp.float32 and s.terminated.dtype == jnp.bool_ and s.step_count.dtype == jnp.int32
    g = np.asarray(s.desired_goal)
    assert (np.abs(g) <= 1).all() and g.min() < -0.9 and g.max() > 0.9
    np.testing.assert_array_equal(s.obs[:, :2], s.achieved_goal)


def test_step_moves_at_bounded_speed_and_stops_at_walls():
    env = make_env("point")
    s = env.reset(jax.random.split(jax.random.PRNGKey(1), 8))
    s2 = env.step(s, jnp.full((8, 2), 5.0))  # clipped to 1 → 0.1 per step
    moved = np.asarray(s2.achieved_goal - s.achieved_goal)
    assert (moved <= 0.1 + 1e-6).all()
    for _ in range(30):
        s2 = env.step(s2, jnp.ones((8, 2)))
    np.testing.assert_allclose(s2.achieved_goal, 1.0)
    np.testing.assert_allclose(s2.obs[:, 2:], 0.0, atol=1e-6)  # velocity 0 against the wall


def test_dense_and_sparse_rewards_success_and_termination():
    dense, sparse = make_env("point"), make_env("point_sparse")
    a, d = jnp.array([[0.0, 0.0], [0.0, 0.0]]), jnp.array([[0.018, 0.024], [0.3, 0.4]])
    np.testing.assert_allclose(dense.compute_reward(a, d), [-0.03, -0.5], rtol=1e-6)
    np.testing.assert_allclose(sparse.compute_reward(a, d), [0.0, -1.0])  # δ = 0.05
    np.testing.assert_array_equal(sparse.is_success(a, d), [True, False])
    # Step onto a goal: success terminates, reward is the post-step reward.
    s = sparse.reset(jax.random.split(jax.random.PRNGKey(2), 1))
    goal = s.achieved_goal + 0.04
    s = s.replace(desired_goal=goal)
    s = sparse.step(s, jnp.full((1, 2), 0.5))
    assert bool(s.success[0]) and bool(s.terminated[0]) and not bool(s.truncated[0])
    assert float(s.reward[0]) == 0.0


def test_time_limit_truncates_and_auto_reset_keeps_final_obs():
    env = AutoResetGoalEnv(make_env("point", max_episode_steps=5))
    s = env.reset(jax.random.split(jax.random.PRNGKey(3), 4))
    s = s.replace(desired_goal=jnp.full((4, 2), 5.0))  # unreachable: never terminates
    for t in range(5):
        prev = s
        s = env.step(s, jnp.ones((4, 2)) * 0.1, jax.random.split(jax.random.PRNGKey(10 + t), 4))
    assert s.truncated.all() and not s.terminated.any()
    # Final obs is where the old episode ended; obs is a fresh episode's start.
    np.testing.assert_allclose(s.final_obs[:, :2], jnp.clip(prev.obs[:, :2] + 0.01, -1, 1), atol=1e-6)
    assert (s.step_count == 0).all()
    assert not np.allclose(s.desired_goal, 5.0)


@pytest.mark.parametrize("bad", [dict(dim=4), dict(reward_type="x"), dict(distance_threshold=0.0),
                                 dict(max_speed=-1.0), dict(max_episode_steps=0)])
def test_invalid_point_config_is_rejected(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        PointConfig(**bad)


def test_unknown_task_is_rejected():
    with pytest.raises(ValueError, match="unknown task"):
        make_env("nope")
