"""Replay buffer: ring order, uniform sampling and HER "future" relabelling."""

import jax
import jax.numpy as jnp
import numpy as np

from envs import make_env
from msr_jax import replay


def _transition(E, value, end=False, goal=-5.0):
    """A vector step whose fields encode `value` (the step index) per env."""
    v = jnp.full((E,), float(value))
    return replay.Transition(
        obs=v[:, None], desired_goal=jnp.full((E, 2), goal), action=jnp.zeros((E, 1)),
        reward=-jnp.ones(E), terminated=jnp.zeros(E, bool), next_obs=v[:, None] + 0.5,
        # The achieved goal after step t is (t, t): relabelled goals reveal their source step.
        next_achieved_goal=jnp.stack([v, v], axis=-1), success=jnp.zeros(E, bool),
        episode_end=jnp.full((E,), end),
    )


def _filled(E, steps, capacity, ends=()):
    buf = replay.init(_transition(E, 0), capacity)
    for t in range(steps):
        buf = replay.add(buf, _transition(E, t, end=t in ends))
    return buf


def test_ring_buffer_overwrites_oldest_and_counts():
    buf = _filled(E=2, steps=7, capacity=5)
    assert int(buf.count) == 5 and int(buf.ptr) == 2
    stored = sorted(np.asarray(buf.data.obs[:, 0, 0]).tolist())
    assert stored == [2.0, 3.0, 4.0, 5.0, 6.0]  # steps 0 and 1 were overwritten


def test_uniform_sampling_only_returns_written_steps():
    buf = _filled(E=3, steps=4, capacity=10)
    batch = replay.sample_uniform(buf, jax.random.PRNGKey(0), 2000)
    seen = set(np.asarray(batch.obs[:, 0]).tolist())
    assert seen == {0.0, 1.0, 2.0, 3.0}


def test_future_goals_come_from_the_same_episode_and_not_the_past():
    # Episodes: steps 0..3 (end at 3), 4..8 (end at 8), 9..11 still running.
    ends = (3, 8)
    buf = _filled(E=2, steps=12, capacity=20, ends=ends)
    key = jax.random.PRNGKey(1)
    t, e, age = replay.sample_indices(buf, key, 4000)
    off = replay.future_offsets(buf, t, e, age, jax.random.PRNGKey(2), horizon=10)
    t, off = np.asarray(t), np.asarray(off)
    src = t + off
    episode_end = np.where(t <= 3, 3, np.where(t <= 8, 8, 11))
    assert (off >= 0).all() and (src <= episode_end).all()
    # Inclusive of the current step, and every later step of the episode is reachable.
    assert (off == 0).any()
    for start in (0, 4, 9):
        picks = src[t == start]
        assert set(picks.tolist()) == set(range(start, episode_end[t == start][0] + 1))


def test_future_offsets_stop_at_the_newest_step_after_wraparound():
    buf = _filled(E=1, steps=13, capacity=8)  # one long episode, slots hold steps 5..12
    t, e, age = replay.sample_indices(buf, jax.random.PRNGKey(3), 3000)
    off = replay.future_offsets(buf, t, e, age, jax.random.PRNGKey(4), horizon=50)
    step = np.asarray(buf.data.obs[:, 0, 0])[np.asarray(t)]
    assert (step + np.asarray(off) <= 12).all()
    assert ((step + np.asarray(off)) == 12).any()


def test_her_relabels_with_ratio_and_recomputes_reward_and_termination():
    env = make_env("point_sparse")  # δ = 0.05, reward −1[d > δ], terminate on success
    buf = _filled(E=2, steps=30, capacity=40, ends=(9, 19, 29))
    batch = replay.sample_her(
        buf, jax.random.PRNGKey(5), 5000, horizon=50, relabel_ratio=0.8,
        relabel=env.relabel,
    )
    relabelled = np.asarray(batch.desired_goal[:, 0]) != -5.0  # original goals are (−5, −5)
    frac = relabelled.mean()
    assert 0.77 < frac < 0.84, frac
    # Relabelled goal (t', t') with t' = t → the step reached it: reward 0, terminated.
    same = np.asarray(batch.desired_goal[:, 0]) == np.asarray(batch.obs[:, 0])
    assert same.any()
    np.testing.assert_array_equal(np.asarray(batch.reward)[same], 0.0)
    assert np.asarray(batch.terminated)[same].all() and np.asarray(batch.success)[same].all()
    # A goal ≥ 1 step ahead is ≥ 1 away (well beyond δ): reward −1, not terminated.
    ahead = np.asarray(batch.desired_goal[:, 0]) > np.asarray(batch.obs[:, 0])
    np.testing.assert_array_equal(np.asarray(batch.reward)[ahead], -1.0)
    assert not np.asarray(batch.terminated)[ahead].any()
    # Goals come from the current episode only (episodes are 10 steps long here).
    g = np.asarray(batch.desired_goal[:, 0])[relabelled]
    s = np.asarray(batch.obs[:, 0])[relabelled]
    assert (g // 10 == s // 10).all() and (g >= s).all()


def test_her_keeps_goal_independent_terminations():
    env = make_env("point_sparse")
    E = 1
    buf = replay.init(_transition(E, 0), 8)
    crash = _transition(E, 0, end=True).replace(terminated=jnp.ones(E, bool), reward=jnp.full(E, -7.0))
    buf = replay.add(buf, crash)
    batch = replay.sample_her(
        buf, jax.random.PRNGKey(0), 64, horizon=5, relabel_ratio=1.0,
        relabel=env.relabel,
    )
    assert np.asarray(batch.terminated).all()
    np.testing.assert_array_equal(np.asarray(batch.reward), -7.0)


def _vvc_rows(codes, rewards, achieved, goal):
    """One env, one stored VVC transition per code (all in one 8-step-long episode)."""
    from envs.vvc import task

    E = 1
    buf = replay.init(_vvc_row(E, 0, task.NONE, 0.0, achieved, goal), len(codes) + 1)
    for i, (c, r) in enumerate(zip(codes, rewards)):
        buf = replay.add(buf, _vvc_row(E, i, c, r, achieved, goal, end=c != task.NONE))
    return buf


def _vvc_row(E, i, code, reward, achieved, goal, end=False):
    from envs.vvc import task

    return replay.Transition(
        obs=jnp.full((E, 8), float(i)), desired_goal=jnp.tile(jnp.asarray(goal, jnp.float32), (E, 1)),
        action=jnp.zeros((E, 3)), reward=jnp.full(E, reward), terminated=jnp.full(E, end and code != task.TIMEOUT),
        next_obs=jnp.zeros((E, 8)), next_achieved_goal=jnp.tile(jnp.asarray(achieved, jnp.float32), (E, 1)),
        success=jnp.full(E, code == task.SUCCESS), episode_end=jnp.full(E, end), info=jnp.full(E, code, jnp.int32),
    )


def test_her_on_vvc_redoes_goal_dependent_ends_and_keeps_the_others_with_their_reward():
    from envs.vvc import task
    from envs.vvc.env import VVCConfig, VVCEnv

    env = VVCEnv(VVCConfig(num_envs=1))  # the goal functions only: no simulator starts
    achieved, goal = (200.0, 5.0, 10.0), (160.0, -20.0, 40.0)  # far apart: no success on the old goal
    dense = float(task.compute_reward(jnp.asarray(achieved), jnp.asarray(goal)))
    penalty = float(task.termination_penalty(env.rules, jnp.int32(120)))  # −(1 − γ^280)/(1 − γ) ≈ −150
    for code, bonus in ((task.MOVE_AWAY, penalty), (task.TIMEOUT, -1.0), (task.CRASH, penalty)):
        buf = _vvc_rows([code], [dense + bonus], achieved, goal)
        # Relabelled to its own achieved goal (every future goal of this one-step episode):
        got = replay.sample_her(buf, jax.random.PRNGKey(0), 16, horizon=8, relabel_ratio=1.0, relabel=env.relabel)
        r, term, succ = (np.asarray(x) for x in (got.reward, got.terminated, got.success))
        assert succ.all() and term.all(), task.TERMINATION_NAMES[code]  # success fires first
        np.testing.assert_allclose(r, 0.0, atol=1e-4)  # dense ~0 at the goal (float32) + the success reward 0
        # The same rows on their own goal come back as stored (a timeout keeps its −1).
        kept = replay.sample_her(buf, jax.random.PRNGKey(0), 16, horizon=8, relabel_ratio=0.0, relabel=env.relabel)
        np.testing.assert_array_equal(np.asarray(kept.reward), np.float32(dense + bonus))
        assert np.asarray(kept.terminated).all() == (code != task.TIMEOUT)
    # On another goal that is not reached: moving away (measured against the old goal) no longer
    # ends the row; a timeout keeps its −1; a crash its penalty and its termination.
    other = jnp.asarray([[240.0, 20.0, -50.0]])
    new_dense = float(task.compute_reward(jnp.asarray(achieved), other[0]))
    for code, bonus, ends in ((task.MOVE_AWAY, 0.0, False), (task.TIMEOUT, -1.0, False), (task.CRASH, penalty, True)):
        r, term, succ = env.relabel(jnp.asarray([achieved]), jnp.asarray([goal]), other, jnp.asarray([dense + bonus
                                    if code != task.MOVE_AWAY else dense + penalty]), jnp.asarray([True]),
                                    jnp.asarray([False]), jnp.asarray([code], jnp.int32))
        np.testing.assert_allclose(np.asarray(r), new_dense + bonus, rtol=1e-5)
        assert bool(term[0]) == ends and not bool(succ[0])
