"""The `point` task and the env interface wrappers."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import AutoResetGoalEnv, Wrapper, make_env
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


def test_an_auto_reset_env_can_be_wrapped_again_and_stepped():
    class Halved(Wrapper):  # any wrapper on top of the auto-reset one: here, half the action
        def step(self, state, action, reset_keys=None):
            return super().step(state, 0.5 * action, reset_keys)

    auto = AutoResetGoalEnv(make_env("point", max_episode_steps=5))
    outer = Halved(auto)
    s = auto.reset(jax.random.split(jax.random.PRNGKey(3), 4)).replace(desired_goal=jnp.full((4, 2), 5.0))
    o = s
    for t in range(5):
        keys = jax.random.split(jax.random.PRNGKey(10 + t), 4)
        last = o
        o, s = outer.step(o, jnp.full((4, 2), 0.2), keys), auto.step(s, jnp.full((4, 2), 0.1), keys)
    # Through the outer wrapper, the same steps: the episodes hit the time limit and restarted.
    assert o.truncated.all() and (o.step_count == 0).all() and not np.allclose(o.desired_goal, 5.0)
    for a, b in zip(jax.tree.leaves(o), jax.tree.leaves(s), strict=True):
        np.testing.assert_array_equal(a, b)
    # Without keys a step restarts nothing (the episode stays ended), through any wrapper.
    plain = Wrapper(outer).step(last, jnp.full((4, 2), 0.2))
    assert plain.truncated.all() and (plain.step_count == 5).all()
    # An env itself never restarts an episode: it refuses keys rather than ignoring them.
    with pytest.raises(ValueError, match="never restarts an episode"):
        auto.env.step(last, jnp.zeros((4, 2)), jax.random.split(jax.random.PRNGKey(0), 4))


@pytest.mark.parametrize("bad", [dict(dim=4), dict(reward_type="x"), dict(distance_threshold=0.0),
                                 dict(max_speed=-1.0), dict(max_episode_steps=0)])
def test_invalid_point_config_is_rejected(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        PointConfig(**bad)


def test_unknown_task_is_rejected():
    with pytest.raises(ValueError, match="unknown task"):
        make_env("nope")


# --------------------------------------------------------------------------- goal inputs


def test_goal_inputs_map_each_box_dimension_to_minus_one_one_and_a_fixed_one_to_its_offset():
    from msr_jax.networks import goal_inputs

    box = ((-0.25, -0.25, 0.02), (0.25, 0.25, 0.02))  # Push: z fixed by the task
    goal = jnp.array([[0.25, -0.25, 0.02], [0.0, 0.125, 0.0199], [0.0, 0.0, 0.021]])
    x = goal_inputs(jnp.zeros((3, 1)), goal, box)[:, 1:]
    np.testing.assert_allclose(x[:, :2], [[1.0, -1.0], [0.0, 0.5], [0.0, 0.0]], atol=1e-6)
    # A relabelled goal a millimetre off the fixed z stays a millimetre off, not 1e5 box widths.
    np.testing.assert_allclose(x[:, 2], [0.0, -0.0001, 0.001], atol=1e-7)
    # Unbounded dimensions pass through as they are.
    free = goal_inputs(jnp.zeros((3, 1)), goal, ((-jnp.inf,) * 3, (jnp.inf,) * 3))[:, 1:]
    np.testing.assert_array_equal(free, goal)


def test_a_push_actor_is_smooth_in_the_goals_fixed_dimension():
    # Before: z scaled by 1/(high − low) ~ 1/1e-8 made a fresh actor's output jump between
    # z = 0.02 and 0.0199964 (0.0005 → 0.33) and MSR's KL with it.
    import jax

    from msr_jax.networks import SquashedGaussianActor

    box = ((-0.25, -0.25, 0.02), (0.25, 0.25, 0.02))
    actor = SquashedGaussianActor(7, (64, 64), goal_box=box)
    obs = jnp.zeros((2, 18))
    goals = jnp.array([[0.1, 0.1, 0.02], [0.1, 0.1, 0.0199964]])
    params = actor.init(jax.random.PRNGKey(0), obs, goals)
    mean, _ = actor.apply(params, obs, goals)
    assert float(jnp.abs(mean[0] - mean[1]).max()) < 1e-4


def test_orthogonal_init_draws_flaxs_matrices_one_qr_at_a_time_under_vmap():
    """Seeds vmapped: the same matrices as flax's initializer, but through unbatched QRs
    (jaxlib's batched CPU QR waits on XLA's thread pool, and two at once deadlock 2 cores)."""
    import flax.linen as nn

    from msr_jax.networks import orthogonal

    keys = jax.random.split(jax.random.PRNGKey(0), 5)
    ours = jax.jit(jax.vmap(lambda k: orthogonal(1.4)(k, (16, 8))))
    drawn = np.asarray(ours(keys))
    for i, k in enumerate(keys):
        np.testing.assert_array_equal(drawn[i], np.asarray(nn.initializers.orthogonal(1.4)(k, (16, 8))))
    qr = [line for line in ours.lower(keys).as_text().splitlines() if "geqrf" in line]
    assert qr and all('num_batch_dims = "0"' in line for line in qr)
