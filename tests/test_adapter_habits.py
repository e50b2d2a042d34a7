"""The gymnasium and SB3 adapters keep their ecosystems' habits: fresh entropy for an
unseeded reset and any non-negative int seed, no stepping a closed env, actions of the
declared shape only (and no NaN), gymnasium's `final_obs`/`final_info` with their masks,
SB3's Monitor `episode` info, and `gymnasium.make` / `make_vec` ids."""

import subprocess
import sys

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from envs.adapters.gymnasium import GoalGymEnv, GoalVectorEnv


def _one_line(excinfo):
    return "\n" not in str(excinfo.value)


def _toward_goal(obs, movers):
    """Point's greedy policy for the envs in `movers` (the others stand still)."""
    a = np.clip((obs["desired_goal"] - obs["achieved_goal"]) / 0.1, -1.0, 1.0).astype(np.float32)
    a[~movers] = 0.0
    return a


# ----------------------------------------------------------------------------- 1. seeding

def test_unseeded_resets_draw_fresh_goals_and_np_random_seed_replays_them():
    a, b = GoalVectorEnv("point", num_envs=4), GoalVectorEnv("point", num_envs=4)
    goals_a, goals_b = a.reset()[0]["desired_goal"], b.reset()[0]["desired_goal"]
    assert not np.allclose(goals_a, goals_b)  # two unseeded envs: two draws of entropy
    # the entropy drawn is the seed gymnasium reports; seeding with it replays the reset
    replay = GoalVectorEnv("point", num_envs=4)
    np.testing.assert_array_equal(replay.reset(seed=a.np_random_seed)[0]["desired_goal"], goals_a)
    one, two = GoalGymEnv("point"), GoalGymEnv("point")
    assert not np.allclose(one.reset()[0]["desired_goal"], two.reset()[0]["desired_goal"])
    # a seeded reset stays deterministic across envs, and a later unseeded one continues it
    a_seeded, b_seeded = a.reset(seed=7)[0], b.reset(seed=7)[0]
    np.testing.assert_array_equal(a_seeded["desired_goal"], b_seeded["desired_goal"])
    np.testing.assert_array_equal(a.reset()[0]["desired_goal"], b.reset()[0]["desired_goal"])
    assert a.np_random_seed == 7


def test_any_non_negative_int_seed_and_no_negative_one():
    a, b = GoalVectorEnv("point", num_envs=3), GoalVectorEnv("point", num_envs=3)
    for seed in (2**64, 2**200):
        np.testing.assert_array_equal(a.reset(seed=seed)[0]["desired_goal"], b.reset(seed=seed)[0]["desired_goal"])
    assert not np.allclose(a.reset(seed=2**64)[0]["desired_goal"], a.reset(seed=0)[0]["desired_goal"])
    single = GoalGymEnv("point")
    np.testing.assert_array_equal(single.reset(seed=2**64)[0]["desired_goal"],
                                  GoalGymEnv("point").reset(seed=2**64)[0]["desired_goal"])
    for env in (a, single):
        with pytest.raises(ValueError, match="seed") as excinfo:
            env.reset(seed=-1)
        assert _one_line(excinfo)


# ----------------------------------------------------------------------------- 2. close

def test_no_step_after_close_and_close_twice_is_harmless():
    venv = GoalVectorEnv("point", num_envs=2)
    venv.reset(seed=0)
    venv.close()
    venv.close()
    with pytest.raises(RuntimeError, match=r"GoalVectorEnv: step\(\) after close\(\)") as excinfo:
        venv.step(np.zeros((2, 2), np.float32))
    assert _one_line(excinfo)
    env = GoalGymEnv("point")
    env.reset(seed=0)
    env.close()
    env.close()
    with pytest.raises(RuntimeError, match=r"GoalGymEnv: step\(\) after close\(\)") as excinfo:
        env.step(np.zeros(2, np.float32))
    assert _one_line(excinfo)


# ----------------------------------------------------------------------------- 3. actions

def test_actions_of_any_other_shape_are_refused():
    venv = GoalVectorEnv("point", num_envs=4)
    venv.reset(seed=0)
    for bad in (np.zeros((2, 4), np.float32), np.zeros(8, np.float32), np.zeros((4, 2, 1), np.float32)):
        with pytest.raises(ValueError, match=r"\(4, 2\)") as excinfo:
            venv.step(bad)
        assert str(bad.shape) in str(excinfo.value) and _one_line(excinfo)
    venv.step(np.zeros((4, 2), np.float32))
    env = GoalGymEnv("point")
    env.reset(seed=0)
    for bad in (np.zeros((1, 2), np.float32), np.zeros(3, np.float32)):
        with pytest.raises(ValueError, match=r"\(2,\)") as excinfo:
            env.step(bad)
        assert str(bad.shape) in str(excinfo.value) and _one_line(excinfo)
    env.step(np.zeros(2, np.float32))


def test_nan_actions_are_refused_naming_the_envs_and_leave_the_state_alone():
    venv = GoalVectorEnv("point", num_envs=4)
    before = venv.reset(seed=0)[0]
    actions = np.zeros((4, 2), np.float32)
    actions[1, 0] = actions[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"NaN.*\[1, 3\]") as excinfo:
        venv.step(actions)
    assert _one_line(excinfo)
    obs = venv.step(np.zeros((4, 2), np.float32))[0]
    assert all(np.isfinite(v).all() for v in obs.values())
    np.testing.assert_array_equal(obs["desired_goal"], before["desired_goal"])
    env = GoalGymEnv("point")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN") as excinfo:
        env.step(np.array([0.0, np.nan], np.float32))
    assert _one_line(excinfo)
    assert np.isfinite(env.step(np.zeros(2, np.float32))[0]["observation"]).all()


# ----------------------------------------------------------------------------- 4. final_obs / final_info

def test_final_obs_and_final_info_as_gymnasiums_same_step_autoreset_gives_them():
    venv = GoalVectorEnv("point", num_envs=4)
    assert venv.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    obs, _ = venv.reset(seed=1)
    movers = np.array([True, True, False, False])  # two reach their goals, two hit the time limit
    ended = np.zeros(4, bool)
    for _ in range(venv.env.max_episode_steps):
        obs, _, terminated, truncated, info = venv.step(_toward_goal(obs, movers & ~ended))
        done = terminated | truncated
        if not done.any():
            assert "final_obs" not in info and "final_info" not in info
            continue
        for key in ("final_obs", "final_info"):
            np.testing.assert_array_equal(info[f"_{key}"], done)
        assert info["final_obs"].dtype == object
        assert all((info["final_obs"][i] is None) == (not done[i]) for i in range(4))
        final = info["final_info"]
        np.testing.assert_array_equal(final["_is_success"], done)
        assert final["is_success"].dtype == bool
        np.testing.assert_array_equal(final["is_success"][done], terminated[done])  # point: success ends it
        ended |= done
    assert ended.all()


def test_our_infos_match_sync_vector_env_over_our_single_env():
    ours = GoalVectorEnv("point", num_envs=2)
    sync = SyncVectorEnv([lambda: GoalGymEnv("point") for _ in range(2)], autoreset_mode=AutoresetMode.SAME_STEP)
    ours.reset(seed=0)
    sync.reset(seed=0)
    zero = np.zeros((2, 2), np.float32)
    for _ in range(ours.env.max_episode_steps):  # standing still: both truncate together at the end
        mine, theirs = ours.step(zero)[4], sync.step(zero)[4]
    assert set(theirs) <= set(mine)
    for key in ("_final_obs", "_final_info"):
        np.testing.assert_array_equal(mine[key], theirs[key])
    assert set(mine["final_info"]) == set(theirs["final_info"]) == {"is_success", "_is_success"}
    for key in ("is_success", "_is_success"):
        assert mine["final_info"][key].dtype == theirs["final_info"][key].dtype
        np.testing.assert_array_equal(mine["final_info"][key], theirs["final_info"][key])
    assert set(mine["final_obs"][0]) == set(theirs["final_obs"][0])
    sync.close()


# ----------------------------------------------------------------------------- 5. SB3's Monitor info

def test_sb3_infos_carry_monitors_episode_return_length_and_time():
    from envs.adapters.sb3 import EpisodeStats, sb3_step

    venv = GoalVectorEnv("point", num_envs=3)
    stats = EpisodeStats(3)
    obs, _ = venv.reset(seed=2)
    stats.reset()
    movers = np.array([True, False, False])
    returns, lengths, seen = np.zeros(3), np.zeros(3, int), {}
    t_last = 0.0
    for _ in range(venv.env.max_episode_steps):
        obs, rewards, dones, infos = sb3_step(venv.step(_toward_goal(obs, movers)), stats)
        returns += rewards
        lengths += 1
        assert len(infos) == 3 and all("is_success" in info for info in infos)
        for i in range(3):
            assert ("episode" in infos[i]) == dones[i]
            if dones[i]:
                ep = infos[i]["episode"]
                assert set(ep) == {"r", "l", "t"} and isinstance(ep["l"], int)
                assert ep["l"] == lengths[i] and ep["r"] == pytest.approx(returns[i], rel=1e-5, abs=1e-5)
                assert ep["t"] >= t_last
                t_last = ep["t"]
                assert "terminal_observation" in infos[i] and "TimeLimit.truncated" in infos[i]
                seen.setdefault(i, ep)
                returns[i], lengths[i] = 0.0, 0
    assert set(seen) == {0, 1, 2}
    assert seen[0]["l"] < venv.env.max_episode_steps and infos[1]["TimeLimit.truncated"]  # env 0 reached its goal


def test_sb3_adapter_imports_without_sb3_and_says_what_its_vec_env_needs():
    import envs.adapters.sb3  # noqa: F401  (the pure helpers need no SB3)

    try:
        from stable_baselines3.common.vec_env import VecEnv
    except ImportError:  # without SB3 the VecEnv itself says, in one line, what it needs
        with pytest.raises(ImportError, match="stable.baselines3") as excinfo:
            from envs.adapters.sb3 import GoalSB3VecEnv  # noqa: F401
        assert _one_line(excinfo)
    else:  # with SB3 it is one of SB3's VecEnvs
        from envs.adapters.sb3 import GoalSB3VecEnv

        assert issubclass(GoalSB3VecEnv, VecEnv)


# ----------------------------------------------------------------------------- 6. gymnasium.make ids

def test_gymnasium_make_and_make_vec_build_our_envs():
    for name in ("Point", "PointSparse", "Reach", "Push", "VVC"):
        assert gymnasium.spec(f"msr_jax/{name}-v0").vector_entry_point is not None
    env = gymnasium.make("msr_jax/Point-v0")
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs) and "is_success" in info
    assert isinstance(reward, float) and isinstance(terminated, bool) and isinstance(truncated, bool)
    check_env(env.unwrapped, skip_render_check=True)  # with a spec: also close() twice on a fresh make
    env.close()
    venv = gymnasium.make_vec("msr_jax/Point-v0", num_envs=4)
    assert isinstance(venv, GoalVectorEnv) and venv.num_envs == 4
    obs, _ = venv.reset(seed=0)
    assert obs["desired_goal"].shape == (4, 2)
    obs, reward, _, _, info = venv.step(venv.action_space.sample())
    assert reward.shape == (4,) and venv.observation_space.contains(obs)
    venv.close()


def test_registration_builds_nothing_and_the_module_prefix_finds_it():
    code = ("import sys, gymnasium\n"
            "env = gymnasium.make('envs.adapters.gymnasium:msr_jax/Point-v0')\n"
            "env.reset(seed=0)\n"
            "assert gymnasium.spec('msr_jax/Reach-v0') is not None\n"
            "assert not [m for m in sys.modules if m.startswith(('envs.panda', 'envs.vvc'))], 'built too early'\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
