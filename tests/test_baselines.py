"""SB3 (the paper's PyTorch stack) as a client of our envs, through envs.adapters.sb3.

SB3 comes with the test extra (PyTorch's CPU build installed first, as the README's test command
does); `pytest -m baselines` runs these alone."""

import numpy as np
import pytest

pytestmark = pytest.mark.baselines


@pytest.fixture(scope="module")
def sb3():
    import stable_baselines3
    import torch

    # One intra-op thread: beside a busy core (the suite's other worker) torch's spinning OpenMP
    # threads made the SAC test 2.6x slower (37 s against 14 s), and its small nets gain nothing.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield stable_baselines3
    torch.set_num_threads(threads)


def test_vec_env_follows_sb3_conventions(sb3):
    from stable_baselines3.common.vec_env import VecEnv

    from envs.adapters.sb3 import GoalSB3VecEnv

    venv = GoalSB3VecEnv("point", num_envs=3)
    assert isinstance(venv, VecEnv) and venv.num_envs == 3
    venv.seed(5)
    obs = venv.reset()
    assert set(obs) == {"observation", "achieved_goal", "desired_goal"} and obs["desired_goal"].shape == (3, 2)
    first_goals = obs["desired_goal"].copy()
    for t in range(50):  # noqa: B007 - read after the loop; point's episodes last 50 steps at most
        obs, rewards, dones, infos = venv.step(np.zeros((3, 2), np.float32))
        if dones.all():
            break
    assert dones.all() and t == 49  # standing still: every episode runs into the time limit together
    for i, info in enumerate(infos):
        assert info["TimeLimit.truncated"] and not info["is_success"]
        np.testing.assert_array_equal(info["terminal_observation"]["desired_goal"], first_goals[i])
    assert not np.allclose(obs["desired_goal"], first_goals)  # the next episodes, already reset
    # HER's call: one batched reward for every index asked; point's is -||ag - g||
    ag, g = np.zeros((4, 2), np.float32), np.full((4, 2), 0.3, np.float32)
    (r,) = venv.env_method("compute_reward", ag, g, [{}] * 4, indices=[0])
    np.testing.assert_allclose(r, -np.linalg.norm(g - ag, axis=-1), rtol=1e-6)
    venv.close()


def test_sb3_her_trains_on_our_reach_and_relabels_with_our_reward(sb3):
    from stable_baselines3 import SAC, HerReplayBuffer

    from envs.adapters.sb3 import GoalSB3VecEnv

    venv = GoalSB3VecEnv("reach", num_envs=2)
    model = SAC("MultiInputPolicy", venv, replay_buffer_class=HerReplayBuffer,
                replay_buffer_kwargs={"n_sampled_goal": 4, "goal_selection_strategy": "future"},
                learning_starts=200, batch_size=64, gamma=0.95, policy_kwargs={"net_arch": [64, 64]}, seed=0)
    model.learn(2_000)
    assert model.num_timesteps >= 2_000 and model.replay_buffer.size() * venv.num_envs >= 2_000
    batch = model.replay_buffer.sample(512, env=None)
    desired = batch.observations["desired_goal"].numpy()
    achieved_next = batch.next_observations["achieved_goal"].numpy()
    rewards = batch.rewards.numpy().ravel()
    # Reach's dense reward, by hand: -||achieved(s') - g|| for the (relabelled) goal g
    np.testing.assert_allclose(rewards, -np.linalg.norm(achieved_next - desired, axis=-1), rtol=1e-5, atol=1e-6)
    # "future" with k = 4 relabels 4 of 5 samples with a goal the arm reached later in the
    # episode: exactly a stored achieved goal (a sampled goal, almost surely, is none of them)
    buf = model.replay_buffer
    stored = buf.next_observations["achieved_goal"][: buf.pos].reshape(-1, desired.shape[-1])
    relabelled = (desired[:, None, :] == stored[None]).all(-1).any(-1)
    assert 0.65 < relabelled.mean() < 0.95
    venv.close()
