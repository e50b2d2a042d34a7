"""The run loop's evaluation (`msr_jax.eval.evaluator`) gives the numbers of the pure
`reference.evaluate_full` / `evaluate_policy`: the same episodes, goals and metrics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import Wrapper, make_env
from msr_jax.agents import make_train
from msr_jax.eval import reference as ev
from msr_jax.eval.evaluator import EvalConfig, Evaluator
from msr_jax.experiment import Experiment

# Counts are equal exactly; the continuous metrics to float32 rounding: the rollouts run at
# other batch sizes than in evaluate_full, and XLA's matmuls round differently per batch size.
EXACT = ("success_rate", "num_achievable", "achievable_tries", "episode_length")


class FixedBatch(Wrapper):
    num_envs = property(lambda self: 16)

    def reset(self, keys):
        assert keys.shape[0] == 16
        return self.env.reset(keys)


def _agent(task, seeds=2, algo="her"):
    exp = Experiment.from_preset(algo, task, "fast").with_algo(hidden=(16, 16))
    env = make_env(task)
    agent = make_train(exp.algo, env)
    state = jax.jit(jax.vmap(agent.init))(jax.random.split(jax.random.PRNGKey(1), seeds))
    return env, agent, agent.params_of(state)


def _compare(ref, got):
    assert set(ref) == set(got)
    for k in ref:
        a, b = np.asarray(ref[k]), np.asarray(got[k])
        if k in EXACT or k.startswith("num_achievable"):
            np.testing.assert_array_equal(a, b, err_msg=k)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, equal_nan=True, err_msg=k)


def _reference(env, agent, params, keys, E, N, mults):
    config = EvalConfig(num_episodes=E, num_goals=N, multipliers=tuple(mults))
    f = jax.jit(jax.vmap(lambda p, k: ev.evaluate_full(env, agent.act, agent.policy_dist, p, k, config, True)))
    return jax.device_get(f(params, keys))


@pytest.mark.parametrize("batch", [64, 1024])
def test_evaluator_gives_evaluate_fulls_numbers_on_point(batch):
    env, agent, params = _agent("point")
    keys = jax.random.split(jax.random.PRNGKey(7), 2)
    # A fresh policy reaches few goals: the search runs every round, counts differ per seed.
    ref, ref_grids = _reference(env, agent, params, keys, 200, 12, (1.0,))
    got, grids = jax.device_get(Evaluator(env, agent.act, agent.policy_dist, EvalConfig(num_episodes=200, num_goals=12,
                                          batch=batch))(params, keys))
    _compare(ref, got)
    for k in ("kl", "return_gap", "success"):
        np.testing.assert_allclose(ref_grids[1.0]["grids"][k], grids[1.0]["grids"][k], rtol=1e-5, atol=1e-6,
                                   equal_nan=True)
    np.testing.assert_array_equal(ref_grids[1.0]["valid"], grids[1.0]["valid"])


def test_a_perfect_policy_finds_its_goals_in_the_first_round_on_a_fixed_batch_env():
    base = make_env("point")
    env = FixedBatch(base)

    def act(params, obs, goal):
        return jnp.clip((goal - obs[..., :2]) / 0.1, -1.0, 1.0)

    def dist(params, obs, goal):
        m = act(params, obs, goal)
        return m, jnp.zeros_like(m)

    params = jnp.zeros((1, 1))  # one seed; the policy ignores it
    keys = jax.random.split(jax.random.PRNGKey(3), 1)
    config = EvalConfig(num_episodes=40, num_goals=20, multipliers=(0.1, 1.0), size=5)
    f = jax.jit(jax.vmap(lambda p, k: ev.evaluate_full(base, act, dist, p, k, config)))
    ref = jax.device_get(f(params, keys))
    got, _ = jax.device_get(Evaluator(env, act, dist, EvalConfig(num_episodes=40, num_goals=20, multipliers=(0.1, 1.0),
                                      size=5))(params, keys))
    _compare(ref, got)
    assert got["achievable_tries"][0] == 20 and got["num_achievable_x1"][0] == 20


def test_without_goals_it_is_evaluate_policy():
    env, agent, params = _agent("point")
    keys = jax.random.split(jax.random.PRNGKey(4), 2)
    ref = jax.device_get(jax.jit(jax.vmap(lambda p, k: ev.evaluate_policy(env, agent.act, p, k, 150)))(params, keys))
    evaluator = Evaluator(env, agent.act, agent.policy_dist, EvalConfig(num_episodes=150, num_goals=0, batch=64))
    got, grids = jax.device_get(evaluator(params, keys))
    assert grids is None
    for k in ref:
        np.testing.assert_array_equal(ref[k], got[k], err_msg=k)


def test_compiled_ahead_a_call_only_executes_and_gives_the_same_numbers():
    """`compile` builds every program a call runs (two multipliers, the worst-case search): the
    call then traces none of them, and its numbers are a call's without it, bit for bit."""
    env, agent, params = _agent("point", seeds=2)
    keys = jax.random.split(jax.random.PRNGKey(5), 2)
    config = EvalConfig(num_episodes=48, num_goals=5, multipliers=(1.0, 2.0), batch=32, worst_steps=2)
    ahead = Evaluator(env, agent.act, agent.policy_dist, config)
    ahead.compile(params, workers=3)  # XLA compiles three programs at once
    plan = ahead._planned(params)
    planned = [program.jitted for program, _ in plan]
    # rollout, keys, episode summary; per multiplier the grid, its KL and summary, the search and its summary
    assert len(planned) == 3 + 2 * 5
    assert set(ahead.compile_seconds) == {program.key for program, _ in plan}  # what compile_time.py reports
    assert all(set(t) == {"lower_s", "compile_s"} for t in ahead.compile_seconds.values())
    got = jax.device_get(ahead(params, keys))
    assert [jitted._cache_size() for jitted in planned] == [0] * len(planned)
    want = jax.device_get(Evaluator(env, agent.act, agent.policy_dist, config)(params, keys))
    for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(got), strict=True):
        np.testing.assert_array_equal(a, b)
    # resized (the periodic evaluation): the rollout's executable is shared, the other sizes compile at their call
    small = ahead.resized(32, 2)
    out, _ = small(params, keys)
    assert small._compiled[("rollout",)] is ahead._compiled[("rollout",)] and planned[0]._cache_size() == 0
    assert float(out["num_achievable_x1"][0]) <= 2 and set(small.timings) == {"episodes_s", "achievable_s",
                                                                             "continuity_s"}


@pytest.mark.slow
def test_evaluator_gives_evaluate_fulls_numbers_on_reach_with_host_physics():
    env, agent, params = _agent("reach", seeds=1)
    keys = jax.random.split(jax.random.PRNGKey(2), 1)
    ref, _ = _reference(env, agent, params, keys, 64, 4, (1.0,))
    got, _ = jax.device_get(Evaluator(env, agent.act, agent.policy_dist, EvalConfig(num_episodes=64, num_goals=4,
                                      batch=128))(params, keys))
    _compare(ref, got)


@pytest.mark.parametrize("batch, traces", [(16, 1), (32, 2)])
def test_the_rollout_at_a_chunks_batch_takes_the_chunks_trace_of_the_env_step(monkeypatch, batch, traces):
    """The env's step is traced once for a training chunk and an evaluation rollout of the same
    batch (an MJX step takes seconds to trace); another batch traces its own."""
    from envs.point import PointTask
    from msr_jax.agents.common import seed_map

    step_one, traced = PointTask.step_one, []
    monkeypatch.setattr(PointTask, "step_one", lambda self, s, a: (traced.append(s.obs.shape), step_one(self, s, a))[1])
    exp = Experiment.from_preset("ppo", "point", "fast").with_algo(hidden=(16, 16), num_envs=16)
    env = make_env("point")
    agent = make_train(exp.algo, env)
    state = jax.eval_shape(seed_map(agent.init), jax.random.split(jax.random.PRNGKey(0), 1))
    jax.jit(seed_map(agent.train_chunk)).trace(state)
    assert len(traced) == 1
    config = EvalConfig(num_episodes=48, num_goals=3, batch=batch)
    Evaluator(env, agent.act, agent.policy_dist, config)._planned(agent.params_of(state))
    assert len(traced) == traces, traced
