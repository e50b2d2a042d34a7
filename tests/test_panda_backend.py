"""The C MuJoCo ("mujoco") physics backend of Panda Reach and Push against MJX:
parity of trajectories, auto-reset and terminations, jit + lax.scan + vmap over
seeds, one host callback per step, determinism.

Compiling an MJX rollout takes ~20-35 s per task on a 2-core CPU, so the two
MJX rollouts (the parity reference) compile in parallel threads, once, in a
module fixture; the mujoco backend compiles in ~1 s.

Parity tolerances, from measurement (50 steps of uniform random actions; 32
envs with MJX at XLA's default optimisation level, and the 4 envs here at level
0): the arm follows the same trajectory in both backends to float32 rounding
(the JAX state is float32, C MuJoCo steps in float64, and MJX at the two XLA
levels alone differs by ~5e-6 m): ee position max |Δ| 1.5e-6 m, ee velocity
1.1e-5 m/s; tolerances 2e-5 m and 2e-4 m/s. The cube, where the fingers never
touch it: MJX lets the cube, which starts exactly on the table, sink 0.33 mm in
the first step and spring back over ~5 steps (C MuJoCo: 4 µm), so 5e-4 m over
the episode and 2e-5 m once settled (step 10 on; measured 5e-7). Where the
fingers strike the cube, the two backends' capsule-box contacts differ and the
trajectories part (measured up to 1.5 cm after a glancing strike that set the
cube spinning), so there only the arm before the strike is compared, and that
both backends see a strike.
"""

from __future__ import annotations

import concurrent.futures

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs.panda as panda
from envs import AutoResetGoalEnv, make_env
from envs.panda import model, sim
from envs.panda.host import HostPhysics
from envs.panda.push import PushConfig
from envs.panda.reach import ReachConfig

B, T = 4, 50
EE_TOL, EE_VEL_TOL = 2e-5, 2e-4
CUBE_TOL, CUBE_SETTLED_TOL, SETTLED_FROM = 5e-4, 2e-5, 10
TOUCH = 1e-3  # cube xy moved this far in either backend: the fingers struck it


def _rollout_fn(env):
    def rollout(keys, actions):
        def body(s, a):
            s = env.step(s, a)
            return s, {"obs": s.obs, "qpos": s.sim["qpos"], "reward": s.reward, "success": s.success}

        return jax.lax.scan(body, env.reset(keys), actions)[1]

    return jax.jit(rollout)


def _actions(seed=0, batch=B, steps=T):
    return jnp.asarray(np.random.default_rng(seed).uniform(-1, 1, (steps, batch, 7)), jnp.float32)


def _numpy(tree):
    return jax.tree.map(np.asarray, tree)


# XLA:CPU at optimisation level 0 compiles the MJX rollouts ~2x faster; its
# float32 results differ from the default level's by ~5e-6 m, within EE_TOL.
MJX_COMPILE = {"xla_backend_optimization_level": 0}


@pytest.fixture(scope="module")
def trajectories():
    """{(task, backend): the same 50-step random-action rollout from the same start},
    plus each env's reset state and, for "mujoco", a second run of the rollout."""
    keys = jax.random.split(jax.random.PRNGKey(0), B)
    actions = _actions()

    def run(job):
        task, backend = job
        env = make_env(task, backend=backend)
        fn = _rollout_fn(env)
        if backend == "mjx":
            fn = fn.lower(keys, actions).compile(compiler_options=MJX_COMPILE)
        out = {"reset": _numpy(jax.jit(env.reset)(keys)), **_numpy(fn(keys, actions))}
        if backend == "mujoco":
            out["again"] = _numpy(fn(keys, actions))
        return job, out

    jobs = [(t, b) for t in ("reach", "push") for b in ("mjx", "mujoco")]
    with concurrent.futures.ThreadPoolExecutor(2) as pool:  # the MJX compiles overlap
        return dict(pool.map(run, jobs))


# --- configuration --------------------------------------------------------------


def test_backend_is_a_typed_config_field_resolved_at_construction():
    assert ReachConfig().backend == PushConfig().backend == "auto"
    assert sim.resolve_backend("auto") == ("mujoco" if jax.default_backend() == "cpu" else "mjx")
    assert sim.resolve_backend("mjx") == "mjx"
    env = make_env("reach", backend="mujoco", mujoco_threads=1)
    assert env.task.sim.backend == "mujoco" and env.task.config.backend == "mujoco"
    assert panda.make("push").sim.backend == sim.resolve_backend("auto")
    for bad in ({"backend": "bullet"}, {"backend": "MJX"}, {"mujoco_threads": -1}):
        for task in ("reach", "push"):
            with pytest.raises(ValueError, match=task):
                make_env(task, **bad)


def test_both_backends_have_one_state_layout(trajectories):
    """A state (or checkpoint) of one backend steps in the other."""
    for task in ("reach", "push"):
        a, b = trajectories[task, "mujoco"]["reset"], trajectories[task, "mjx"]["reset"]
        assert jax.tree.structure(a) == jax.tree.structure(b)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            assert x.shape == y.shape and x.dtype == y.dtype
            np.testing.assert_array_equal(x, y)


# --- parity with MJX --------------------------------------------------------------


def test_reach_parity(trajectories):
    mjx, mj = trajectories["reach", "mjx"], trajectories["reach", "mujoco"]
    ee = np.abs(mj["obs"][..., :3] - mjx["obs"][..., :3]).max()
    vel = np.abs(mj["obs"][..., 3:6] - mjx["obs"][..., 3:6]).max()
    print(f"reach parity: ee max |Δ| {ee:.2e} m, ee velocity {vel:.2e} m/s")
    assert ee < EE_TOL and vel < EE_VEL_TOL
    assert np.abs(mj["obs"][-1, :, :3] - mj["obs"][0, :, :3]).max() > 0.05  # the arm did move
    np.testing.assert_allclose(mj["reward"], mjx["reward"], atol=2 * EE_TOL)


def test_push_parity(trajectories):
    mjx, mj = trajectories["push", "mjx"], trajectories["push", "mujoco"]
    cube0 = np.asarray(model.CUBE_START)
    moved_each = [np.linalg.norm(o["obs"][..., 6:8] - cube0[:2], axis=-1) for o in (mj, mjx)]  # [T, B]
    moved = np.maximum(*moved_each)
    touched = moved.max(0) > TOUCH
    np.testing.assert_array_equal(*(m.max(0) > TOUCH for m in moved_each))  # the same envs strike it
    # steps before the first strike, per env (all T where never struck)
    before = np.where(touched, (moved > TOUCH).argmax(0), T)
    ee = np.abs(mj["obs"][..., :3] - mjx["obs"][..., :3]).max(-1)
    vel = np.abs(mj["obs"][..., 3:6] - mjx["obs"][..., 3:6]).max(-1)
    arm = np.arange(T)[:, None] < before[None, :]
    print(f"push parity: ee max |Δ| {ee[arm].max():.2e} m, ee velocity {vel[arm].max():.2e} m/s, "
          f"{touched.sum()} of {B} envs struck the cube")
    assert ee[arm].max() < EE_TOL and vel[arm].max() < EE_VEL_TOL
    free = ~touched
    assert free.sum() >= 2
    cube = np.abs(mj["obs"][:, free, 6:9] - mjx["obs"][:, free, 6:9]).max(-1)
    print(f"push parity: untouched cube max |Δ| {cube.max():.2e} m, "
          f"from step {SETTLED_FROM} {cube[SETTLED_FROM:].max():.2e} m")
    assert cube.max() < CUBE_TOL and cube[SETTLED_FROM:].max() < CUBE_SETTLED_TOL
    # rewards and successes follow the cube
    np.testing.assert_array_equal(mj["reward"][:, free], mjx["reward"][:, free])


# --- the env under the mujoco backend ------------------------------------------------


@pytest.mark.parametrize("task", ["reach", "push"])
def test_autoreset_and_terminations(task):
    """Episodes of 5 steps: truncation, restart at the neutral pose, final obs kept;
    and a goal reached at once terminates (success) and restarts."""
    env = AutoResetGoalEnv(make_env(task, backend="mujoco", max_episode_steps=5))
    n, steps = 3, 12

    def run(state, actions, keys):
        def body(s, x):
            a, k = x
            s = env.step(s, a, jax.random.split(k, n))
            return s, s

        return jax.lax.scan(body, state, (actions, keys))[1]

    s0 = env.reset(jax.random.split(jax.random.PRNGKey(1), n))
    goal = np.asarray(s0.desired_goal).copy()
    goal[0] = np.asarray(s0.achieved_goal)[0]  # env 0: already at the goal
    s0 = s0.replace(desired_goal=jnp.asarray(goal))
    actions = _actions(1, n, steps).at[:, 0].set(0.0)  # env 0 holds still
    out = jax.jit(run)(s0, actions, jax.random.split(jax.random.PRNGKey(2), steps))
    term, trunc, count = (np.asarray(x) for x in (out.terminated, out.truncated, out.step_count))
    assert term[0, 0] and not trunc[0, 0] and count[0, 0] == 0  # success ends env 0's first episode
    # envs 1, 2 (random goals, random arm motion): truncated every 5 steps, counters restart
    never_done = ~(term[:, 1:] | trunc[:, 1:])
    assert not term[:, 1:].any()
    np.testing.assert_array_equal(trunc[:, 1], (np.arange(1, steps + 1) % 5) == 0)
    np.testing.assert_array_equal(count[:, 1], np.arange(1, steps + 1) % 5)
    assert never_done.sum() == 2 * (steps - 2)
    # a restarted episode starts at rest at the neutral pose; the old one's last obs is kept
    od = env.obs_dim
    obs, final = np.asarray(out.obs), np.asarray(out.final_obs)
    done = term | trunc
    reset_obs = np.asarray(jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 1)).obs)[0]
    np.testing.assert_array_equal(obs[done], np.broadcast_to(reset_obs, (done.sum(), od)))
    assert np.abs(final[done][:, :3] - reset_obs[:3]).max() > 1e-3  # random actions moved the arm before the end
    np.testing.assert_array_equal(final[~done], obs[~done])
    np.testing.assert_allclose(np.asarray(out.sim["qpos"])[done][:, :7],
                               np.broadcast_to(model.NEUTRAL_Q, (done.sum(), 7)), atol=1e-6)
    assert not np.asarray(out.sim["qvel"])[done].any()


def _counted_env(task, **options):
    """An env whose host callback counts its calls and the simulations in each."""
    env = make_env(task, backend="mujoco", **options)
    host = env.task.sim.host
    calls, inner = [], host.host_step

    def counting(packed, out=None):
        calls.append(int(np.prod(np.shape(packed)[:-1])))
        return inner(packed, out)

    host.host_step = counting  # looked up at each call
    return env, calls


def test_one_callback_per_step_inside_jit_scan_and_vmap_over_seeds():
    env, calls = _counted_env("reach")
    steps = 6

    def one_seed(key):
        k_reset, k_act = jax.random.split(key)

        def body(s, k):
            s = env.step(s, jax.random.uniform(k, (B, 7), minval=-1, maxval=1))
            return s, s.obs

        return jax.lax.scan(body, env.reset(jax.random.split(k_reset, B)), jax.random.split(k_act, steps))[1]

    seeds = jax.random.split(jax.random.PRNGKey(7), 2)
    both = np.asarray(jax.jit(jax.vmap(one_seed))(seeds))
    assert both.shape == (2, steps, B, 6)
    assert calls == [2 * B] * steps  # one call per step, with every env of both seeds
    calls.clear()
    single = jax.jit(one_seed)
    for i in range(2):  # each seed alone gives the same numbers, bit for bit
        np.testing.assert_array_equal(np.asarray(single(seeds[i])), both[i])
    assert calls == [B] * steps * 2
    assert not np.array_equal(both[0], both[1])


def test_deterministic_across_calls_and_thread_counts(trajectories):
    for task in ("reach", "push"):
        out = trajectories[task, "mujoco"]
        for k, v in out["again"].items():
            np.testing.assert_array_equal(v, out[k])
    # the host step itself: bit-identical at any thread count and batch split
    sim = panda.make("push", backend="mujoco").sim
    qpos = trajectories["push", "mujoco"]["qpos"].reshape(T * B, -1)
    rng = np.random.default_rng(9)
    qvel = rng.normal(0, 0.3, (T * B, sim.nv)).astype(np.float32)
    ctrl = (qpos[:, :7] + rng.uniform(-0.05, 0.05, (T * B, 7))).astype(np.float32)
    packed = np.concatenate([qpos, qvel, np.zeros_like(qvel), ctrl], axis=1)
    results = [HostPhysics(sim.mj_model, sim.substeps, threads, sim.springs).host_step(packed) for threads in (1, 2)]
    np.testing.assert_array_equal(results[0], results[1])
    halves = np.concatenate([sim.host.host_step(packed[: T * B // 2]), sim.host.host_step(packed[T * B // 2 :])])
    np.testing.assert_array_equal(halves, results[0])
    assert np.isfinite(results[0]).all()


def test_the_host_step_applies_the_springs_before_each_mj_step():
    """The C MuJoCo batch with the table top's springs against one MjData per scene stepped by
    hand: before each mj_step the springs' law from the kinematics at its state as qfrc_applied
    (the same float64 operations, so the same bits). Joint angles drawn uniformly put many
    scenes' arms below the table top, some above it."""
    import mujoco

    sim = panda.make("reach", backend="mujoco").sim
    m, L = sim.mj_model, sim.host.layout
    rng = np.random.default_rng(4)
    n = 24
    lo, hi = np.array(model.JOINT_RANGE).T
    qpos = rng.uniform(lo, hi, (n, 7)).astype(np.float32)
    qvel = rng.normal(0, 0.3, (n, 7)).astype(np.float32)
    ctrl = np.clip(qpos + rng.uniform(-0.05, 0.05, (n, 7)), lo, hi).astype(np.float32)
    got = sim.host.host_step(np.concatenate([qpos, qvel, np.zeros_like(qvel), ctrl], axis=1))
    d, pressed = mujoco.MjData(m), 0
    for k in range(n):
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:], d.ctrl[:] = qpos[k], qvel[k], ctrl[k]
        for _ in range(sim.substeps):
            mujoco.mj_kinematics(m, d)
            d.qfrc_applied[:7] = sim.springs.qfrc(np, d.site_xpos, d.qvel, d.xaxis, d.xanchor)
            pressed += np.abs(d.qfrc_applied).max() > 0
            mujoco.mj_step(m, d)
        np.testing.assert_array_equal(got[k, : L.nq], d.qpos.astype(np.float32))
        np.testing.assert_array_equal(got[k, L.nq : L.nq + L.nv], d.qvel.astype(np.float32))
    assert 0 < pressed < n * sim.substeps
