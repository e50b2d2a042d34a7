"""VVC on JSBSim's F-16: physics of the start, task rules, the pool-backed env."""

from __future__ import annotations

import os
import signal
import threading
import time

import jax
import jax.numpy as jnp
import jsbsim  # noqa: F401  (a dependency: fail loudly if it is missing)
import numpy as np
import pytest

from envs.core import AutoResetGoalEnv
from envs.hostpool import HostPool
from envs.vvc import task
from envs.vvc.env import VVCConfig, VVCEnv
from envs.vvc.jsbsim_sim import F16Config, F16Sim, F16SimFactory, fcs_commands, initial_result

NEUTRAL = np.zeros(3)
V, MU, CHI, PHI, H = 3, 4, 5, 0, 7


@pytest.fixture(scope="module")
def sim():
    s = F16Sim(F16Config())
    yield s
    s.close()


def fly(sim, action, n):
    return np.stack([sim.step(np.asarray(action, np.float64))["raw"] for _ in range(n)])


# ----------------------------------------------------------------------------- aircraft


def test_trimmed_start(sim):
    r = sim.reset(0)
    raw = r["raw"]
    assert abs(raw[V] - 200.0) < 0.01 and abs(raw[H] - 5000.0) < 0.01
    assert abs(raw[MU]) < 1e-3 and abs(raw[CHI]) < 1e-3 and abs(raw[PHI]) < 1e-3 and abs(raw[2]) < 1e-3
    assert r["ok"] and not r["crashed"]
    # The trim JSBSim 1.3.3 finds for the F-16 at 5000 m, 200 m/s (docs/tasks.md).
    assert sim.throttle_trim == pytest.approx(0.366, abs=0.002)
    assert sim.trim_commands["fcs/pitch-trim-cmd-norm"] == pytest.approx(-0.072, abs=0.002)


def test_neutral_commands_hold_v_mu_chi_for_10_s(sim):
    start = sim.reset(0)["raw"]
    traj = fly(sim, NEUTRAL, 100)
    assert np.abs(traj[:, V] - start[V]).max() < 0.2
    assert np.abs(traj[:, MU] - start[MU]).max() < 0.02  # degrees
    assert np.abs(traj[:, CHI] - start[CHI]).max() < 0.02
    assert np.abs(traj[:, H] - start[H]).max() < 5.0


def test_pull_raises_mu_and_roll_changes_chi(sim):
    sim.reset(0)
    pull = fly(sim, [0.0, 0.3, 0.0], 30)
    # The load command 0.3 is elevator −0.3 (a pull): μ ≈ +10.9° after 3 s (docs/tasks.md).
    assert pull[-1, MU] == pytest.approx(10.9, abs=0.5)
    sim.reset(0)
    push = fly(sim, [0.0, -0.5, 0.0], 30)
    assert push[-1, MU] < -3.0
    sim.reset(0)
    roll = fly(sim, [0.3, 0.0, 0.0], 10)
    assert 20.0 < roll[-1, PHI] < 70.0 and roll[-1, 6] > 20.0  # ~45 °/s
    turn = fly(sim, NEUTRAL, 40)
    assert abs(turn[-1, PHI] - roll[-1, PHI]) < 10.0  # the FCS holds the bank
    assert turn[-1, CHI] > 3.0  # a right bank turns the track right
    sim.reset(0)
    fast = fly(sim, [0.0, 0.0, 1.0], 50)
    assert fast[-1, V] > 210.0


def test_action_mapping():
    T = 0.366
    assert fcs_commands([0, 0, 0], T) == (0.0, 0.0, T)
    assert fcs_commands([1, 1, 1], T) == (1.0, -1.0, 1.0)
    ail, ele, thr = fcs_commands([-1, -1, -1], T)
    assert ail == -1.0 and abs(ele - 4 / 9) < 1e-12 and thr == 0.0
    assert fcs_commands([5, np.nan, -3], T) == (1.0, 0.0, 0.0)  # clipped, NaN → 0


def test_resets_are_identical_and_leave_no_trace(sim):
    sim.reset(0)
    ref = fly(sim, [0.2, 0.1, 0.3], 20)
    rng = np.random.default_rng(0)
    for _ in range(5):
        sim.reset(0)
        fly(sim, rng.uniform(-1, 1, 3), 30)
    sim.reset(0)
    np.testing.assert_array_equal(fly(sim, [0.2, 0.1, 0.3], 20), ref)


def test_crash_is_detected_although_jsbsim_keeps_running():
    s = F16Sim(F16Config(altitude_m=300.0))
    s.reset(0)
    crashed = False
    for _ in range(200):
        r = s.step(np.array([0.0, -1.0, 1.0]))  # full push, full throttle
        if r["crashed"]:
            crashed = True
            break
    assert crashed and r["ok"]
    s.close()


# ----------------------------------------------------------------------------- rules (pure JAX)


def _angle_np(a, d):
    def vec(g):
        v, mu, chi = g[..., 0], np.deg2rad(g[..., 1]), np.deg2rad(g[..., 2])
        return np.stack([v * np.cos(mu) * np.sin(chi), v * np.cos(mu) * np.cos(chi), v * np.sin(mu)], -1)

    x, y = vec(a), vec(d)
    c = (x * y).sum(-1) / np.linalg.norm(x, axis=-1) / np.linalg.norm(y, axis=-1)
    return np.rad2deg(np.arccos(np.clip(c, -1, 1)))


def test_a_diverging_simulation_is_flagged_and_never_overflows_float32(sim):
    class Node:
        def __init__(self, v):
            self.v = v

        def get_double_value(self):
            return self.v

    sim.reset(0)
    good = sim.step(NEUTRAL)
    nodes = sim._obs_nodes
    try:
        # Finite in float64 but beyond float32 (what a blown-up JSBSim state returned in training).
        sim._obs_nodes = [Node(1e300 if i == 3 else 0.0) for i in range(len(nodes))]
        out = sim._observe(crashed=False, ok=True)
    finally:
        sim._obs_nodes = nodes
    assert not out["ok"] and np.all(np.isfinite(out["raw"]))
    np.testing.assert_array_equal(out["raw"], good["raw"])  # the last good state is kept
    sim.reset(0)


def test_reward_and_success_match_a_hand_computation():
    rng = np.random.default_rng(1)
    n = 512
    desired = rng.uniform(task.GOAL_LOW, task.GOAL_HIGH, (n, 3))
    achieved = desired + rng.normal(0, [20, 5, 5], (n, 3)) * rng.uniform(0, 2, (n, 1))
    angle = _angle_np(achieved.astype(np.float64), desired)
    dv = np.abs(achieved[:, 0] - desired[:, 0])
    hand = -0.5 * (angle / 180.0) ** 0.5 - 0.5 * np.minimum(dv / 100.0, 1.0) ** 0.5
    got = np.asarray(task.compute_reward(jnp.asarray(achieved, jnp.float32), jnp.asarray(desired, jnp.float32)))
    np.testing.assert_allclose(got, hand, atol=2e-4)
    succ = np.asarray(task.is_success(jnp.asarray(achieved, jnp.float32), jnp.asarray(desired, jnp.float32)))
    clear = (np.abs(dv - 10) > 1e-3) & (np.abs(angle - 3) > 1e-3)
    np.testing.assert_array_equal(succ[clear], ((dv < 10) & (angle < 3))[clear])
    assert 0 < succ.sum() < n
    # a single worked example: 10° apart in χ only, 50 m/s slower
    r = task.compute_reward(jnp.array([150.0, 0.0, 10.0]), jnp.array([200.0, 0.0, 0.0]))
    assert abs(float(r) - (-0.5 * (10 / 180) ** 0.5 - 0.5 * 0.5**0.5)) < 1e-5
    # jit / vmap safe, any batch shape
    f = jax.jit(jax.vmap(task.compute_reward))
    assert f(jnp.zeros((4, 2, 3)) + 200, jnp.zeros((4, 2, 3)) + 200).shape == (4, 2)


RULES = task.VVCRules()
START = np.asarray(initial_result(F16Config())["raw"], np.float32)


def _state(goal=(230.0, 20.0, 40.0), step_count=0, **sim):
    s = task.initial_state(RULES, START[None], jnp.ones(1), jnp.asarray([goal], jnp.float32), jnp.zeros(1, jnp.uint32))
    sim = s.sim.replace(**{k: jnp.asarray([v]) for k, v in sim.items()})
    return s.replace(step_count=jnp.full((1,), step_count, jnp.int32), sim=sim)


def _next(state, *, phi=0.0, v=200.0, mu=0.0, chi=0.0, p=0.0, h=5000.0, nz=1.0, crashed=False, ok=True):
    raw = np.array([[phi, 1.9, chi, v, mu, chi, p, h]], np.float32)
    return task.transition(RULES, state, raw, jnp.array([nz]), jnp.array([crashed]), jnp.array([ok]))


def _check(nxt, code, t):
    assert int(nxt.sim.termination[0]) == code, task.TERMINATION_NAMES[int(nxt.sim.termination[0])]
    dense = float(task.compute_reward(nxt.achieved_goal, nxt.desired_goal)[0])
    penalty = -(1 - 0.995 ** (400 - t)) / (1 - 0.995)
    bonus = {task.SUCCESS: 0.0, task.TIMEOUT: -1.0, task.NONE: 0.0}.get(code, penalty)
    assert abs(float(nxt.reward[0]) - (dense + bonus)) < 1e-3
    assert bool(nxt.terminated[0]) == (code not in (task.NONE, task.TIMEOUT))
    assert bool(nxt.truncated[0]) == (code == task.TIMEOUT)


def test_each_termination_fires_in_a_constructed_case():
    s = _state(step_count=10)
    _check(_next(s), task.NONE, 11)
    _check(_next(s, v=231.0, mu=20.5, chi=40.5), task.SUCCESS, 11)
    _check(_next(s, h=-0.5), task.CRASH, 11)
    _check(_next(s, h=3.0, crashed=True), task.CRASH, 11)  # touched the ground within the step
    _check(_next(s, ok=False), task.CRASH, 11)
    _check(_next(s, v=401.0), task.EXTREME, 11)
    _check(_next(s, p=-301.0), task.EXTREME, 11)
    _check(_next(_state(step_count=399)), task.TIMEOUT, 400)
    # history rules, from counters one short of firing
    grow = dict(mu_count=19, chi_count=19, prev_mu_err=19.0, prev_chi_err=39.0)
    _check(_next(_state(step_count=50, **grow), mu=-0.5, chi=-0.5), task.MOVE_AWAY, 51)
    _check(_next(_state(step_count=50, **grow), mu=1.5, chi=-0.5), task.NONE, 51)  # μ error shrank
    _check(_next(_state(step_count=50, roll_dir=1, roll_sum=700.0), phi=25.0), task.ROLL, 51)
    _check(_next(_state(step_count=50, roll_dir=-1, roll_sum=700.0), phi=25.0), task.NONE, 51)  # other way
    _check(_next(_state(step_count=50, neg_g_count=19), phi=70.0, nz=-0.2), task.NEG_G, 51)
    _check(_next(_state(step_count=50, neg_g_count=19), phi=50.0, nz=-0.2), task.NONE, 51)
    # first rule wins: success > crash > extreme > timeout > moving away > roll > negative g
    _check(_next(s, v=231.0, mu=20.5, chi=40.5, h=-1.0), task.SUCCESS, 11)
    _check(_next(s, h=-1.0, v=500.0), task.CRASH, 11)
    _check(_next(_state(step_count=399), v=500.0), task.EXTREME, 400)
    _check(_next(_state(step_count=399, **grow), mu=-0.5, chi=-0.5), task.TIMEOUT, 400)
    both = _state(step_count=50, **grow, roll_dir=1, roll_sum=700.0)
    _check(_next(both, phi=25.0, mu=-0.5, chi=-0.5), task.MOVE_AWAY, 51)


def test_history_rules_count_from_an_episode_start():
    # moving away: errors grow every step → fires on the 21st step (FlyCraft: counters start at −1)
    s = _state()
    for k in range(1, 22):
        s = _next(s, mu=-0.1 * k, chi=-0.1 * k)
        assert int(s.sim.termination[0]) == (task.MOVE_AWAY if k == 21 else task.NONE), k
    # continuous roll at 30°/step: > 720° after 25 steps; a still step resets the sum
    s, phi = _state(), 0.0
    for k in range(1, 26):
        phi = (phi + 30.0 + 180.0) % 360.0 - 180.0
        s = _next(s, phi=phi)
        assert int(s.sim.termination[0]) == (task.ROLL if k == 25 else task.NONE), k
    s = _next(_next(_state(roll_dir=1, roll_sum=710.0), phi=0.0), phi=5.0)
    assert float(s.sim.roll_sum[0]) == 5.0
    # negative-g bank for 20 steps; one normal step resets the count
    s = _state()
    for k in range(1, 21):
        s = _next(s, phi=120.0, nz=-0.5)
        assert int(s.sim.termination[0]) == (task.NEG_G if k == 20 else task.NONE), k
    assert int(_next(s, phi=120.0, nz=0.5).sim.neg_g_count[0]) == 0


def test_replace_mode_and_penalty_formula():
    rules = task.VVCRules(termination_reward="replace")
    s = _state(step_count=99)
    raw = np.array([[0, 1.9, 0, 200, 0, 0, 0, -1]], np.float32)
    nxt = task.transition(rules, s, raw, jnp.ones(1), jnp.zeros(1, bool), jnp.ones(1, bool))
    assert abs(float(nxt.reward[0]) - (-(1 - 0.995**300) / 0.005)) < 1e-3
    assert float(task.termination_penalty(RULES, jnp.int32(400))) == 0.0


# ----------------------------------------------------------------------------- env on the pool


@pytest.fixture(scope="module")
def env2():
    env = VVCEnv(VVCConfig(num_envs=4, num_workers=2, step_timeout=30.0))
    yield env
    env.close()


def _rollout(env, key, steps):
    return _rollout_fn(env, steps)(key)


def _rollout_fn(env, steps):
    """key -> a jitted lax.scan of auto-reset steps: noisy full roll / pull / push, and pure noise."""
    auto = AutoResetGoalEnv(env)
    bias = jnp.array([[1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 0]])[jnp.arange(env.num_envs) % 4]

    def body(state, k):
        ka, kr = jax.random.split(k)
        a = jnp.clip(bias + jax.random.uniform(ka, (env.num_envs, 3), minval=-0.5, maxval=0.5), -1.0, 1.0)
        state = auto.step(state, a, jax.random.split(kr, env.num_envs))
        return state, (state.obs, state.reward, state.done, state.final_obs, state.desired_goal, state.sim.restarted)

    @jax.jit
    def run(key):
        k0, k1 = jax.random.split(key)
        state = env.reset(jax.random.split(k0, env.num_envs))
        return jax.lax.scan(body, state, jax.random.split(k1, steps))

    return run


def test_env_interface(env2):
    assert (env2.obs_dim, env2.goal_dim, env2.action_dim, env2.max_episode_steps) == (8, 3, 3, 400)
    assert env2.spec.goal_low == (150.0, -30.0, -60.0) and env2.spec.goal_high == (250.0, 30.0, 60.0)
    assert env2.spec.distance_threshold == (10.0, 3.0, 3.0) and env2.spec.msr_epsilon == (1.0, 0.3, 0.3)
    assert env2.spec.grid_dims == (1, 2) and env2.terminate_on_success
    s = env2.reset(jax.random.split(jax.random.key(3), 4))
    assert s.obs.shape == (4, 8) and s.achieved_goal.shape == (4, 3) and s.desired_goal.shape == (4, 3)
    lo, hi = np.asarray(env2.spec.goal_low), np.asarray(env2.spec.goal_high)
    g = np.asarray(s.desired_goal)
    assert ((g >= lo) & (g <= hi)).all() and len(np.unique(g[:, 0])) == 4
    # the known initial state used for auto-resets is exactly what the workers' resets return
    np.testing.assert_array_equal(np.asarray(s.sim.raw), np.broadcast_to(env2.initial["raw"], (4, 8)))
    low, high = np.array(task.OBS_LOW), np.array(task.OBS_HIGH)
    np.testing.assert_allclose(np.asarray(s.obs[0]), (START - low) / (high - low), rtol=1e-6)
    # plain step with neutral commands
    nxt = env2.step(s, jnp.zeros((4, 3)))
    assert (np.asarray(nxt.step_count) == 1).all() and abs(float(nxt.achieved_goal[0, 0]) - 200.0) < 0.1


def test_callback_once_per_step_in_jit_scan_and_same_trajectory_with_1_or_2_workers(env2):
    steps = 150
    n0 = env2.pool.num_calls
    out2 = jax.block_until_ready(_rollout(env2, jax.random.key(7), steps))
    assert env2.pool.num_calls - n0 == steps + 1  # one reset + one callback per step
    with VVCEnv(VVCConfig(num_envs=4, num_workers=1)) as env1:
        out1 = jax.block_until_ready(_rollout(env1, jax.random.key(7), steps))
    for a, b in zip(jax.tree.leaves(out1), jax.tree.leaves(out2)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    done = np.asarray(out2[1][2])
    assert done.any()  # random stick ends episodes, and they restart
    obs, final_obs = np.asarray(out2[1][0]), np.asarray(out2[1][3])
    t, i = np.argwhere(done)[0]
    init_obs = np.asarray(task.scale_obs(jnp.asarray(START)))
    np.testing.assert_allclose(obs[t, i], init_obs, rtol=1e-6)  # the new episode starts at the trim
    assert not np.allclose(final_obs[t, i], init_obs)


def test_seeds_vmapped_over_one_pool_fly_as_their_own_runs():
    """Two seeds of 2 aircraft vmapped over one pool of 4: one callback a step for both, and each
    seed's trajectory (episodes ending and restarting) is the one a pool of its own flies from the
    same key."""
    keys, steps = jax.random.split(jax.random.key(11), 2), 150
    with VVCEnv(VVCConfig(num_envs=2, num_workers=2, step_timeout=30.0), num_seeds=2) as env:
        both = jax.block_until_ready(jax.vmap(_rollout_fn(env, steps))(keys))
        assert env.pool.num_envs == 4 and env.pool.num_calls == steps + 1
        with pytest.raises(Exception, match="outside a vmap over its 2 seeds"):  # one seed's batch alone
            jax.block_until_ready(env.reset(jax.random.split(keys[0], 2)).obs)
    for s in range(2):
        with VVCEnv(VVCConfig(num_envs=2, num_workers=1)) as alone:
            own = jax.block_until_ready(_rollout(alone, keys[s], steps))
        for a, b in zip(jax.tree.leaves(own), jax.tree.leaves(both)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[s])
    assert np.asarray(both[1][2]).any()  # episodes ended, and restarted in the shared pool


def test_killing_a_worker_mid_run_keeps_stepping_and_flags_its_envs(env2):
    pool = env2.pool
    victim, start = pool.worker_pids()[1], pool.num_calls

    def killer():
        while pool.num_calls < start + 15:
            time.sleep(0.001)
        os.kill(victim, signal.SIGKILL)

    th = threading.Thread(target=killer, daemon=True)
    th.start()
    _, (obs, reward, done, final_obs, goal, restarted) = jax.block_until_ready(_rollout(env2, jax.random.key(8), 80))
    th.join(timeout=30)
    restarted = np.asarray(restarted)
    assert restarted.sum() == 2 and restarted[:, 2:].any(axis=0).all() and not restarted[:, :2].any()
    t = int(np.argwhere(restarted[:, 2])[0, 0])
    assert np.asarray(done)[t, 2:].all()  # cut (truncated) episodes...
    np.testing.assert_allclose(np.asarray(obs)[t, 2], np.asarray(task.scale_obs(jnp.asarray(START))), rtol=1e-6)
    assert np.isfinite(np.asarray(reward)).all()
    assert victim not in pool.worker_pids()


def test_pool_memory_does_not_grow_over_10k_resets():
    import psutil

    with HostPool(F16SimFactory(), 2, num_workers=1) as pool:
        worker = psutil.Process(pool.worker_pids()[0])
        for _ in range(500):
            pool.reset()
        pool.step(np.zeros((2, 3)))
        before = worker.memory_info().rss
        for k in range(5000):  # 2 envs × 5000 = 10^4 resets
            pool.reset()
            if k % 100 == 0:
                pool.step(np.random.default_rng(k).uniform(-1, 1, (2, 3)))
        after = worker.memory_info().rss
    assert after < 1.05 * before, (before, after)


def _wait_gone(pids, timeout):
    import psutil

    def gone(p):
        try:
            return psutil.Process(p).status() == psutil.STATUS_ZOMBIE
        except psutil.NoSuchProcess:
            return True

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not all(gone(p) for p in pids):
        time.sleep(0.05)
    return [p for p in pids if not gone(p)]


def test_no_worker_left_after_close():
    env = VVCEnv(VVCConfig(num_envs=2, num_workers=2))
    env.reset(jax.random.split(jax.random.key(0), 2))
    pids = env.pool.worker_pids()
    assert len(pids) == 2
    env.close()
    assert _wait_gone(pids, timeout=10.0) == []


def test_batch_size_must_match():
    env = VVCEnv(VVCConfig(num_envs=2, num_workers=1))
    with pytest.raises(ValueError, match="num_envs=2"):
        env.reset(jax.random.split(jax.random.key(0), 3))
    env.close()


# ----------------------------------------------------------------------------- train.py


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["her", "ppo"])
def test_train_py_runs_msr_rows_on_vvc_end_to_end(tmp_path, algo):
    import json

    import train

    small = ["--total-steps", "256", "--algo.chunk-steps", "128", "--algo.hidden", "16", "16"]
    small += (["--algo.learning-starts", "64", "--algo.batch-size", "32"] if algo == "her" else
              ["--algo.n-steps", "32", "--algo.minibatch-size", "32"])
    seeds = 2 if algo == "her" else 1  # HER's two seeds share one pool of 2 × 4 aircraft
    run = tmp_path / "run"
    out = train.main(["--algo", algo, "--task", "vvc", "--msr", "--num-envs", "4", *small, "--no-progress",
                      "--eval-episodes", "4", "--continuity-goals", "0", "--num-seeds", str(seeds),
                      "--run-dir", str(run)])
    s = out["summary"]
    assert s["steps"] == 256 and 0.0 <= s["success_rate"] <= 1.0 and s["return_mean"] < 0.0
    assert len(s["per_seed"]["success_rate"]) == seeds and all(r < 0.0 for r in s["per_seed"]["return_mean"])
    rows = (run / "metrics.csv").read_text().strip().splitlines()
    header = rows[0].split(",")
    # MSR ran: the KL between the clean and the perturbed policy was measured, and is not 0.
    assert len(rows) == 3 and float(dict(zip(header, rows[-1].split(",")))["msr_kl"]) > 0.0
    # ε' = 0.1·δ per goal dimension, as the paper sets it for VVC, reached the loss.
    assert json.loads((run / "config.json").read_text())["experiment"]["algo"]["msr"]["epsilon"] is None
    epsilon = np.asarray(out["state"].msr_hp["epsilon"]).reshape(seeds, -1)
    np.testing.assert_allclose(epsilon, np.broadcast_to(0.1 * np.asarray(task.DELTA), (seeds, 3)), rtol=1e-6)


def test_jsbsim_data_is_found_beside_a_package_off_site_packages(tmp_path):
    # `pip install --target DIR` + PYTHONPATH: jsbsim's own search of site-packages fails.
    import types

    from envs.vvc.jsbsim_sim import jsbsim_root_dir

    (tmp_path / "jsbsim" / "aircraft").mkdir(parents=True)

    def not_found():
        raise OSError("Can't find the default root directory")

    fake = types.SimpleNamespace(__file__=str(tmp_path / "jsbsim" / "__init__.py"), get_default_root_dir=not_found)
    assert jsbsim_root_dir(fake) == str(tmp_path / "jsbsim")
    (tmp_path / "jsbsim" / "aircraft").rmdir()
    with pytest.raises(OSError, match="default root"):
        jsbsim_root_dir(fake)
