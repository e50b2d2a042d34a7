"""Evaluation: episodes on given goals, achievable goals, adjacent-goal grid,
continuity metrics (KL / return gap / success per cell) and the plots."""

import jax
import jax.numpy as jnp
import matplotlib.image as mpimg
import numpy as np
import pytest

from envs import Wrapper, make_env
from msr_jax.eval import metrics, plots
from msr_jax.eval import reference as ev
from msr_jax.eval.metrics import EvalConfig, Grid

DELTA = 0.05  # point's δ
SPEED = 0.1  # point's max_speed
TAU = 0.3  # the designed discontinuity: goal x > TAU flips the controller


@pytest.fixture(scope="module")
def env():
    return make_env("point")


def perfect_act(params, obs, goal):
    return jnp.clip((goal - obs[..., :2]) / SPEED, -1.0, 1.0)


def perfect_dist(params, obs, goal):
    m = perfect_act(params, obs, goal)
    return m, jnp.zeros_like(m)


def _flip(goal):
    return jnp.where(goal[..., :1] > TAU, -1.0, 1.0)


def flip_act(params, obs, goal):
    """Moves to the goal, except when goal x > TAU: then it moves away from it."""
    return _flip(goal) * perfect_act(params, obs, goal)


def flip_dist(params, obs, goal):
    m = flip_act(params, obs, goal)
    return m, 0.5 * _flip(goal) * jnp.ones_like(m)  # goal-dependent std: KL direction matters


def zero_act(params, obs, goal):
    return jnp.zeros(obs.shape[:-1] + (2,))


def zero_dist(params, obs, goal):  # depends on the state, not on the goal
    return 3.0 * obs[..., :2], 0.1 * obs[..., :1] * jnp.ones((2,))


def _starts(env, n, seed, ok):
    """`n` reset keys (from 256 candidates) whose start positions satisfy `ok(pos) -> bool[...]`."""
    keys = jax.random.split(jax.random.PRNGKey(seed), 256)
    pos = np.asarray(env.reset(keys).achieved_goal)
    sel = np.flatnonzero(ok(pos))[:n]
    assert len(sel) == n
    return keys[sel], pos[sel]


# --------------------------------------------------------------------------- grid


def test_adjacent_grid_spacing_other_dims_and_clipping():
    spec = make_env("point", dim=3).spec
    g = jnp.array([0.3, -0.2, 0.7])
    goals, off = ev.adjacent_grid(g, spec, multiplier=2.0, size=11)
    eps = 2.0 * DELTA
    assert goals.shape == (121, 3) and off.shape == (121, 2)
    axis = np.linspace(-eps, eps, 11)
    np.testing.assert_allclose(np.diff(axis), eps / 5, rtol=1e-6)
    np.testing.assert_allclose(off[::11, 0], axis, atol=1e-7)  # cell (i, j) at row i*11 + j
    np.testing.assert_allclose(off[:11, 1], axis, atol=1e-7)
    np.testing.assert_allclose(goals[:, 0], 0.3 + off[:, 0], atol=1e-6)
    np.testing.assert_allclose(goals[:, 1], -0.2 + off[:, 1], atol=1e-6)
    np.testing.assert_array_equal(goals[:, 2], g[2])  # not a grid dim
    np.testing.assert_allclose(ev.grid_axes(spec, 2.0, 11), np.stack([axis, axis]), atol=1e-7)
    np.testing.assert_allclose(goals[60], g, atol=1e-7)  # the centre cell is g

    # other grid dims; ε per dim from δ; clipping to the box
    goals, off = ev.adjacent_grid(jnp.array([0.0, 0.98, -1.0]), spec, multiplier=1.0, size=5, dims=(1, 2))
    axis = np.linspace(-DELTA, DELTA, 5)
    np.testing.assert_allclose(off[::5, 0], axis, atol=1e-7)
    np.testing.assert_array_equal(goals[:, 0], 0.0)
    np.testing.assert_allclose(goals[:, 1], np.minimum(0.98 + off[:, 0], 1.0), atol=1e-6)
    np.testing.assert_allclose(goals[:, 2], np.maximum(-1.0 + off[:, 1], -1.0), atol=1e-6)
    assert goals.max() <= 1.0 and goals.min() >= -1.0


# --------------------------------------------------------------------------- episodes


def test_rollout_with_goals_overwrites_goal_and_keeps_start(env):
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    goals = jnp.array([[0.5, 0.5], [-0.5, 0.2], [0.0, 0.0], [0.9, -0.9]])
    ep = jax.jit(lambda k, g: ev.rollout_with_goals(env, perfect_act, None, None, g, reset_keys=k))(keys, goals)
    T = env.max_episode_steps
    assert ep["obs"].shape == (T, 4, 4) and ep["alive"].shape == (T, 4)
    np.testing.assert_array_equal(ep["goal"], goals)
    np.testing.assert_array_equal(ep["obs"][0], env.reset(keys).obs)  # start state of the reset key
    assert bool(ep["success"].all())
    np.testing.assert_array_equal(ep["alive"].sum(0), ep["length"])
    # same keys, no goals: the env's own goals, the same episodes as from a plain reset
    own = ev.rollout_with_goals(env, perfect_act, None, jax.random.PRNGKey(5), None, num_episodes=16, trajectory=False)
    ref = metrics.scan_episodes(env, perfect_act, None, env.reset(jax.random.split(jax.random.PRNGKey(5), 16)))
    for k in ("return", "success", "length"):
        np.testing.assert_array_equal(own[k], ref[k])


class FixedBatchEnv(Wrapper):
    """A host-pool-like env that only accepts batches of `num_envs`."""

    def __init__(self, env, num_envs):
        super().__init__(env)
        self.fixed = num_envs

    num_envs = property(lambda self: self.fixed)

    def _check(self, n):
        if n != self.num_envs:
            raise ValueError(f"batch {n} != {self.num_envs}")

    def reset(self, keys):
        self._check(keys.shape[0])
        return self.env.reset(keys)

    def step(self, state, action):
        self._check(action.shape[0])
        return self.env.step(state, action)



def test_fixed_batch_env_runs_in_chunks(env):
    pool = FixedBatchEnv(env, 8)
    keys = jax.random.split(jax.random.PRNGKey(4), 13)
    goals = jax.random.uniform(jax.random.PRNGKey(5), (13, 2), minval=-1, maxval=1)
    a = ev.rollout_with_goals(pool, flip_act, None, None, goals, reset_keys=keys)
    b = ev.rollout_with_goals(env, flip_act, None, None, goals, reset_keys=keys)
    for k in b:
        np.testing.assert_allclose(a[k], b[k], atol=1e-6)
    cm = ev.continuity_metrics(pool, perfect_act, perfect_dist, None, goals[:3], jnp.ones(3, bool), keys[:3],
                               Grid(1.0, 3, goal_batch=2))  # 2 goals x 9 cells: chunks of 8, padded
    assert float(cm["num_achievable"]) == 3 and float(cm["adjacent_success_rate"]) == pytest.approx(1.0)


# --------------------------------------------------------------------------- achievable goals


def test_achievable_goals_keeps_successes_padded(env):
    f = jax.jit(lambda k: ev.achievable_goals(env, flip_act, None, k, num_goals=16, max_tries=16))
    ach = f(jax.random.PRNGKey(7))
    c = int(ach["count"])
    assert int(ach["tries"]) == 16 and 0 < c < 16  # one round; x > TAU goals fail
    assert ach["goals"].shape == (16, 2) and ach["mask"].shape == (16,)
    np.testing.assert_array_equal(ach["mask"], np.arange(16) < c)
    g = np.asarray(ach["goals"])
    assert (g[:c, 0] <= TAU).all() and (g[c:] == 0).all()
    # the reset keys give back the goals and the successes
    np.testing.assert_allclose(env.reset(ach["reset_keys"][:c]).desired_goal, g[:c])
    re = ev.rollout_with_goals(env, flip_act, None, None, None, reset_keys=ach["reset_keys"][:c], trajectory=False)
    assert bool(re["success"].all())
    # more rounds fill the buffer
    more = ev.achievable_goals(env, flip_act, None, jax.random.PRNGKey(7), 16, max_tries=160)
    assert int(more["count"]) == 16 and 16 < int(more["tries"]) <= 160 and int(more["tries"]) % 16 == 0


# --------------------------------------------------------------------------- continuity


def test_goal_independent_policy_has_zero_kl_and_predicted_success(env):
    keys, pos = _starts(env, 8, 10, lambda p: (np.abs(p) < 0.9).all(-1))
    goals = jnp.asarray(pos)  # the zero policy succeeds where it starts (after one step)
    mult, size = 1.1, 11  # ε = 0.055: cells with a²+b² ≤ 20 (in steps of ε/5) are within δ
    cm = jax.jit(lambda g, k: ev.continuity_metrics(env, zero_act, zero_dist, None, g, jnp.ones(8, bool), k,
                                                    Grid(mult, size, goal_batch=3)))(goals, keys)
    assert float(cm["num_achievable"]) == 8
    np.testing.assert_array_equal(cm["grids"]["kl"], 0.0)
    assert float(cm["kl_adjacent"]) == 0.0
    a = np.arange(-5, 6)
    within = (a[:, None] ** 2 + a[None, :] ** 2) <= 20
    np.testing.assert_array_equal(cm["grids"]["success"], within.astype(np.float32))
    assert float(cm["adjacent_success_rate"]) == pytest.approx(within.mean(), abs=1e-6)
    # the same success, cell by cell, as episodes run directly on the grid goals
    grid = jax.vmap(lambda g: ev.adjacent_grid(g, env.spec, mult, size)[0])(goals)
    direct = ev.rollout_with_goals(env, zero_act, None, None, grid.reshape(-1, 2),
                                   reset_keys=jnp.repeat(keys, size * size, axis=0), trajectory=False)
    np.testing.assert_allclose(cm["grids"]["success"], direct["success"].reshape(8, size, size).mean(0), atol=1e-6)
    # return gap: the base episode ends after one step with return 0; a cell at distance d
    # returns -d after one step (success) or -T·d (time limit)
    d = np.linalg.norm(np.asarray(grid) - np.asarray(goals)[:, None], axis=-1).reshape(8, size, size)
    expect = np.where(within, -d, -env.max_episode_steps * d).mean(0)
    np.testing.assert_allclose(cm["grids"]["return_gap"], expect, atol=1e-4)


def _np_kl(m_p, s_p, m_q, s_q):
    return np.sum(s_q - s_p + (np.exp(2 * s_p) + (m_p - m_q) ** 2) / (2 * np.exp(2 * s_q)) - 0.5, axis=-1)


def _np_flip(obs, goal):
    flip = np.where(goal[..., :1] > TAU, -1.0, 1.0)
    m = flip * np.clip((goal - obs[..., :2]) / SPEED, -1.0, 1.0)
    return m, 0.5 * flip * np.ones_like(m)


def test_designed_discontinuity_gives_predicted_cells(env):
    n, size = 6, 11
    gy = np.linspace(-0.5, 0.5, n)
    goals = np.stack([np.full(n, TAU - 0.025), gy], -1).astype(np.float32)  # cells with Δx ≥ 0.03 cross TAU
    far = lambda p: (np.abs(p) < 0.9).all(-1) & (np.abs(p - [TAU, 0.0]).max(-1) > 0.6)  # noqa: E731
    keys, _ = _starts(env, n, 11, far)
    goals = jnp.asarray(goals)
    f = jax.jit(lambda g, k, d: ev.continuity_metrics(env, flip_act, flip_dist, None, g, jnp.ones(n, bool), k,
                                                      Grid(1.0, size, goal_batch=4, kl_direction=d)),
                static_argnums=2)
    cm = f(goals, keys, "perturbed||clean")
    assert float(cm["num_achievable"]) == n
    G = cm["grids"]
    fails = np.zeros((size, size), bool)
    fails[8:] = True  # rows i = Δx index; Δx = 0.03, 0.04, 0.05
    np.testing.assert_array_equal(G["success"], (~fails).astype(np.float32))
    assert float(cm["adjacent_success_rate"]) == pytest.approx(88 / 121, abs=1e-6)
    kl, gap = np.asarray(G["kl"]), np.asarray(G["return_gap"])
    assert kl[fails].min() > 10 * kl[~fails].max() and kl[5, 5] == 0.0
    assert gap[fails].max() < gap[~fails].min() - 5.0 and abs(gap[5, 5]) < 1e-6

    # exact KL(π_{g+ε} ‖ π_g) over the states of g's trajectory, computed here in numpy
    base = ev.rollout_with_goals(env, flip_act, None, None, goals, reset_keys=keys)
    obs, alive = np.asarray(base["obs"], np.float64), np.asarray(base["alive"])
    grid = np.asarray(jax.vmap(lambda g: ev.adjacent_grid(g, env.spec, 1.0, size)[0])(goals), np.float64)
    want = {}
    for direction in ev.KL_DIRECTIONS:
        per_goal = []
        for i in range(n):
            s = obs[alive[:, i], i][:, None]  # [t, 1, 4]
            p1 = _np_flip(s, grid[i][None])  # perturbed, [t, C, 2]
            p0 = _np_flip(s, np.asarray(goals[i], np.float64)[None, None])
            k = _np_kl(*p1, *p0) if direction == "perturbed||clean" else _np_kl(*p0, *p1)
            per_goal.append(k.mean(0))
        want[direction] = np.mean(per_goal, 0).reshape(size, size)
    np.testing.assert_allclose(kl, want["perturbed||clean"], rtol=1e-4, atol=1e-6)
    other = f(goals, keys, "clean||perturbed")
    np.testing.assert_allclose(other["grids"]["kl"], want["clean||perturbed"], rtol=1e-4, atol=1e-6)
    assert not np.allclose(want["perturbed||clean"], want["clean||perturbed"])


def test_perfect_controller_adjacent_success_is_one(env):
    ach = ev.achievable_goals(env, perfect_act, None, jax.random.PRNGKey(12), num_goals=8)
    assert int(ach["count"]) == 8 and int(ach["tries"]) == 8  # a single round
    goals = ach["goals"].at[0].set(jnp.array([1.0, -1.0]))  # a corner goal: cells clipped into the box
    cm = jax.jit(lambda g, k: ev.continuity_metrics(env, perfect_act, perfect_dist, None, g, ach["mask"], k,
                                                    Grid(1.0, 11, goal_batch=4)))(goals, ach["reset_keys"])
    assert float(cm["num_achievable"]) == 8
    np.testing.assert_array_equal(cm["grids"]["success"], 1.0)
    assert float(cm["adjacent_success_rate"]) == pytest.approx(1.0, abs=1e-6)
    assert float(cm["grids"]["kl"][5, 5]) == 0.0 and float(cm["kl_adjacent"]) > 0.0
    assert abs(float(cm["grids"]["return_gap"][5, 5])) < 1e-6


def test_evaluate_full_flat_dict(env):
    key = jax.random.PRNGKey(13)
    f = jax.jit(lambda k: ev.evaluate_full(env, flip_act, flip_dist, None, k, EvalConfig(
        num_episodes=64, num_goals=4, multipliers=(0.1, 1.0), size=5, goal_batch=2)))
    out = {k: float(v) for k, v in jax.device_get(f(key)).items()}
    ref = ev.evaluate_policy(env, flip_act, None, jax.random.split(key)[0], 64)
    assert out["success_rate"] == pytest.approx(float(ref["success_rate"]))
    assert out["return_mean"] == pytest.approx(float(ref["return_mean"]), rel=1e-6)
    for m in ("0.1", "1"):
        assert out[f"num_achievable_x{m}"] == 4.0
        for k in ("kl_adjacent", "return_gap", "adjacent_success_rate"):
            assert np.isfinite(out[f"{k}_x{m}"])
    assert all(isinstance(v, float) for v in out.values())
    single = jax.eval_shape(lambda k: ev.evaluate_full(env, perfect_act, perfect_dist, None, k,
                                                       EvalConfig(num_episodes=32, num_goals=2, size=3)), key)
    assert all(v.shape == () for v in single.values())
    assert {"success_rate", "return_mean", "num_achievable", "kl_adjacent", "return_gap",
            "adjacent_success_rate", "achievable_tries"} <= set(single)


def test_no_achievable_goal_gives_nan(env):
    cm = ev.continuity_metrics(env, zero_act, zero_dist, None, jnp.zeros((2, 2)), jnp.zeros(2, bool),
                               jax.random.split(jax.random.PRNGKey(0), 2), Grid(1.0, 3))
    assert float(cm["num_achievable"]) == 0 and np.isnan(float(cm["kl_adjacent"]))


# --------------------------------------------------------------------------- plots


def test_plots_write_pngs(env, tmp_path):
    """Synthetic grids (the metrics are tested above)."""
    spec = env.spec
    axes = np.asarray(ev.grid_axes(spec, 1.0, 5))
    xx, yy = np.meshgrid(axes[0], axes[1], indexing="ij")
    cm = {"grids": {"kl": xx ** 2 + yy ** 2, "return_gap": -np.abs(xx) * 100, "success": (xx < 0.02).astype(float)},
          "axes": axes}
    p = plots.heatmaps(cm["grids"], cm["axes"], tmp_path / "heat.png", title="flip", dim_names=("Δx", "Δy"))
    _, off = ev.adjacent_grid(jnp.zeros(2), env.spec, 1.0, 5)
    p2 = plots.heatmaps(cm, off, tmp_path / "sub" / "heat2.png")  # cell offsets, whole result
    for path in (p, p2):
        img = mpimg.imread(path)
        assert (tmp_path / path).stat().st_size > 5000 and img.shape[:2] == (420, 1350) and img.shape[2] in (3, 4)
        assert img[..., :3].std() > 0.05  # not blank
    csv_path = tmp_path / "metrics.csv"
    rows = ["chunk,env_steps,return_mean,return_mean_std,success_rate,msr_kl"]
    rows += [f"{i},{1000 * (i + 1)},{-20 + i},{0.5},{i / 10},{0.1 / (i + 1)}" for i in range(10)]
    csv_path.write_text("\n".join(rows) + "\n")
    p3 = plots.training_curves(csv_path, tmp_path / "curves.png")
    img = mpimg.imread(p3)
    assert (tmp_path / "curves.png").stat().st_size > 5000 and img.shape[:2] == (360, 1350)
    with pytest.raises(ValueError):
        plots.training_curves(csv_path, tmp_path / "x.png", columns=("nope",))
