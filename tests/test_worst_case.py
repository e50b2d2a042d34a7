"""worst_case_goals: the gradient search finds a peak the paper's grid misses, stays in its box,
and is the same under jit."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msr_jax import worst_case_goals

PEAK = np.array([0.13, -0.37])  # between the grid's points (multiples of 0.2)
WIDTH, HEIGHT = 0.25, 2.0


def bump_policy(params, obs, goal):
    """Mean h * exp(-|g - c|^2 / 2 w^2) in one action dim, unit std: at g = 0 the KL to g + eps
    is 0.5 (m(0) - m(eps))^2, largest where m(eps) is, at eps = c (m(0) = 0.30 h < h / 2)."""
    del params
    mean = HEIGHT * jnp.exp(-jnp.sum((goal - PEAK) ** 2, -1, keepdims=True) / (2 * WIDTH**2)) + 0 * obs[:, :1]
    return mean, jnp.zeros_like(mean)


def bump_kl(eps):
    m = lambda g: HEIGHT * np.exp(-np.sum((np.asarray(g) - PEAK) ** 2, -1) / (2 * WIDTH**2))  # noqa: E731
    return 0.5 * (m(np.zeros(2)) - m(eps)) ** 2


def test_finds_the_peak_between_grid_points_that_the_grid_misses():
    obs, goal = jnp.zeros((1, 3, 1)), jnp.zeros((1, 2))
    found = worst_case_goals(bump_policy, None, obs, goal, 1.0, steps=200, restarts=8, key=jax.random.key(0))
    axis = np.linspace(-1, 1, 11)
    grid = max(bump_kl(np.array([a, b])) for a in axis for b in axis)
    np.testing.assert_allclose(np.asarray(found.epsilon[0]), PEAK, atol=1e-3)
    np.testing.assert_allclose(float(found.kl[0]), bump_kl(PEAK), rtol=1e-4)
    assert grid < 0.9 * bump_kl(PEAK)  # the grid's best is >10 % short of the true worst case
    assert float(found.kl[0]) == pytest.approx(float(jnp.max(found.restart_kl[0])))


@pytest.mark.parametrize("method", ["adam", "sign"])
def test_the_sign_method_finds_the_peak_too(method):
    found = worst_case_goals(bump_policy, None, jnp.zeros((1, 1, 1)), jnp.zeros((1, 2)), 1.0, steps=300,
                             restarts=8, key=jax.random.key(1), method=method)
    np.testing.assert_allclose(np.asarray(found.epsilon[0]), PEAK, atol=2e-3)


def mlp_policy(params, obs, goal):
    w1, w2 = params
    h = jnp.tanh(jnp.concatenate([obs, goal], -1) @ w1)
    out = h @ w2
    return out[:, :2], 0.3 * jnp.tanh(out[:, 2:])


def _mlp(key, obs_dim=4, g_dim=3):
    k1, k2 = jax.random.split(key)
    return (3.0 * jax.random.normal(k1, (obs_dim + g_dim, 32)), jax.random.normal(k2, (32, 4)) / 4)


def _kl_by_hand(params, obs, goal, eps):
    """Mean over the states of the closed-form Gaussian KL, in numpy float64."""
    mc, lc = (np.asarray(x, np.float64) for x in mlp_policy(params, obs, jnp.broadcast_to(goal, (len(obs), 3))))
    mp, lp = (np.asarray(x, np.float64) for x in mlp_policy(params, obs, jnp.broadcast_to(goal + eps, (len(obs), 3))))
    kl = lp - lc + (np.exp(2 * lc) + (mc - mp) ** 2) / (2 * np.exp(2 * lp)) - 0.5
    return kl.sum(-1).mean()


def test_stays_in_the_box_never_moves_a_fixed_dim_and_reports_the_kl_it_found():
    params = _mlp(jax.random.key(2))
    obs = jax.random.normal(jax.random.key(3), (5, 6, 4))
    goal = jnp.array([[0.0, 0.0, 0.5], [0.95, -0.9, 0.5], [1.3, 0.0, 0.5], [0.2, 0.1, 0.5], [-1.0, 1.0, 0.5]])
    eps = jnp.array([0.2, 0.1, 0.3])
    low, high = -jnp.ones(3), jnp.ones(3)
    found = worst_case_goals(mlp_policy, params, obs, goal, eps, steps=30, restarts=4, key=jax.random.key(4),
                             goal_low=low, goal_high=high, fixed_dims=(2,))
    e = np.asarray(found.epsilon)
    assert np.all(np.abs(e) <= np.asarray(eps) + 1e-6) and np.all(e[:, 2] == 0)
    moved = np.asarray(goal) + e
    g = np.asarray(goal)
    # inside the box widened to take in g: goal 2 (x = 1.3, outside) may not move further out
    assert np.all(moved <= np.maximum(1.0, g) + 1e-6) and np.all(moved >= np.minimum(-1.0, g) - 1e-6)
    assert e[2, 0] <= 1e-6
    for i in range(5):
        assert float(found.kl[i]) == pytest.approx(_kl_by_hand(params, obs[i], goal[i], e[i]), rel=1e-4, abs=1e-7)
    assert np.all(np.asarray(found.kl) > 0)


def test_masked_states_do_not_count_and_jit_gives_the_same():
    params = _mlp(jax.random.key(5))
    obs = jax.random.normal(jax.random.key(6), (2, 4, 4))
    goal = jnp.zeros((2, 3))
    mask = jnp.array([[True, True, False, False], [True, True, True, True]])
    run = functools.partial(worst_case_goals, mlp_policy, steps=20, restarts=3, key=jax.random.key(7))
    masked = run(params, obs, goal, 0.2, mask=mask)
    alone = run(params, obs[:1, :2], goal[:1], 0.2)  # goal 0 on its two counted states only
    # each reports the KL of goal 0's two counted states at its own eps*
    assert float(masked.kl[0]) == pytest.approx(_kl_by_hand(params, obs[0, :2], goal[0], masked.epsilon[0]), rel=1e-4)
    assert float(alone.kl[0]) == pytest.approx(_kl_by_hand(params, obs[0, :2], goal[0], alone.epsilon[0]), rel=1e-4)
    jitted = jax.jit(lambda p, o, g: run(p, o, g, 0.2, mask=mask))(params, obs, goal)
    np.testing.assert_allclose(np.asarray(jitted.epsilon), np.asarray(masked.epsilon), atol=1e-5)
    np.testing.assert_allclose(np.asarray(jitted.kl), np.asarray(masked.kl), rtol=1e-5)


@pytest.mark.parametrize("kwargs, match", [
    ({"steps": 0}, "steps must be an int >= 1"),
    ({"restarts": 1.5}, "restarts must be an int >= 1"),
    ({"method": "lbfgs"}, "method must be one of"),
    ({"fixed_dims": (3,)}, "fixed_dims must be goal dimensions"),
    ({"epsilon": -0.1}, "epsilon must be >= 0"),
    ({"mask": jnp.ones((2, 2), bool)}, r"mask must have shape \[K, T\] = \[1, 4\]"),
])
def test_bad_options_are_one_line_errors(kwargs, match):
    args = {"epsilon": 0.1, "key": jax.random.key(0), **kwargs}
    eps = args.pop("epsilon")
    with pytest.raises(ValueError, match=match):
        worst_case_goals(mlp_policy, _mlp(jax.random.key(0)), jnp.zeros((1, 4, 4)), jnp.zeros((1, 3)), eps, **args)


# --------------------------------------------------------------------------- in the evaluation


def _steer(params, obs, goal):
    """A controller that reaches its goals on `point`, with a wiggle in the goal the KL sees."""
    mean = jnp.clip((goal - obs[..., :2]) / 0.1, -1.0, 1.0) + 0.3 * jnp.sin(40.0 * goal[..., :1])
    return mean, jnp.full_like(mean, jnp.log(0.3))


def test_the_evaluation_adds_the_worst_neighbour_without_changing_the_grid():
    from envs import make_env
    from msr_jax.eval.evaluator import EvalConfig, Evaluator

    env = make_env("point")
    params, keys = jnp.zeros((2, 1)), jax.random.split(jax.random.PRNGKey(7), 2)
    act = lambda p, o, g: jnp.clip(_steer(p, o, g)[0], -1.0, 1.0)  # noqa: E731

    def evaluate(steps):
        return jax.device_get(Evaluator(env, act, _steer, EvalConfig(num_episodes=64, num_goals=6, batch=64,
                                        worst_steps=steps, worst_restarts=4))(params, keys))

    plain, _ = evaluate(0)
    got, grids = evaluate(40)
    assert set(got) == set(plain) | {"kl_worst", "return_gap_worst", "worst_adjacent_success_rate"}
    for k in plain:
        np.testing.assert_array_equal(got[k], plain[k], err_msg=k)
    cm = grids[1.0]
    delta = np.asarray(env.spec.distance_threshold)
    for s in range(2):
        valid = np.asarray(cm["valid"][s])
        assert valid.sum() == 6
        assert np.all(np.abs(cm["worst_epsilon"][s][valid]) <= delta + 1e-6)
        assert np.all(np.abs(cm["attack_epsilon"][s][valid]) <= delta + 1e-6)  # point is differentiable
        # every grid cell is a candidate of the search: its worst KL tops the grid's largest mean cell
        assert got["kl_worst"][s] >= np.nanmax(cm["grids"]["kl"][s]) > 0
        assert 0.0 <= got["worst_adjacent_success_rate"][s] <= 1.0


# --------------------------------------------------------------------------- as MSR's sampler


def test_adversarial_perturbations_raise_the_kl_stay_in_the_box_and_start_from_msrs_own():
    from msr_jax import msr_loss, sample_goal_perturbations
    from msr_jax.worst_case import adversarial_perturbations

    params = _mlp(jax.random.key(8))
    obs = jax.random.normal(jax.random.key(9), (32, 4))
    goal = jax.random.uniform(jax.random.key(10), (32, 3), minval=-1.0, maxval=1.0)
    eps, key = jnp.array([0.2, 0.1, 0.0]), jax.random.key(11)
    kw = {"epsilon": eps, "num_perturbations": 6, "goal_low": -jnp.ones(3), "goal_high": jnp.ones(3)}
    start = adversarial_perturbations(mlp_policy, params, obs, goal, key, steps=0, **kw)
    np.testing.assert_array_equal(start, sample_goal_perturbations(key, 6, (32, 3), eps))
    pushed = adversarial_perturbations(mlp_policy, params, obs, goal, key, steps=2, **kw)
    assert np.all(np.abs(np.asarray(pushed)) <= np.asarray(eps) + 1e-6)
    assert np.all(np.abs(np.asarray(goal + pushed)) <= 1.0 + 1e-6) and np.all(np.asarray(pushed)[..., 2] == 0)

    def kl(p):
        return float(msr_loss(mlp_policy, params, obs, goal, None, perturbations=p, beta=0.0, strength=1.0,
                              goal_low=kw["goal_low"], goal_high=kw["goal_high"])[1]["kl_mean"])

    assert kl(pushed) > 1.5 * kl(start)


# --------------------------------------------------------------------------- the return attack


def _point_start(n=6, seed=12):
    from envs import make_env

    env = make_env("point")
    state = env.reset(jax.random.split(jax.random.PRNGKey(seed), n))
    return env, state


def _steer_act(p, o, g):
    return jnp.clip(_steer(p, o, g)[0], -1.0, 1.0)


def test_the_surrogate_returns_gradient_through_the_simulator_matches_finite_differences():
    from msr_jax.eval.attack import surrogate_return

    env, state = _point_start()

    def value(eps):
        return surrogate_return(env, _steer_act, None, state.replace(desired_goal=state.desired_goal + eps))

    eps = jax.random.uniform(jax.random.PRNGKey(13), state.desired_goal.shape, minval=-0.03, maxval=0.03)
    grad = np.asarray(jax.grad(lambda e: jnp.sum(value(e)))(eps))
    h = 1e-3
    for d in range(2):
        bump = jnp.zeros_like(eps).at[:, d].set(h)
        fd = (np.asarray(value(eps + bump), np.float64) - np.asarray(value(eps - bump), np.float64)) / (2 * h)
        np.testing.assert_allclose(grad[:, d], fd, rtol=0.05, atol=0.05 * np.abs(fd).max())
    assert np.abs(grad).max() > 1.0  # the surrogate does move with the goal


def test_the_return_attack_lowers_the_surrogate_and_stays_in_the_box():
    from msr_jax.eval.attack import return_attack, surrogate_return
    from msr_jax.worst_case import offset_box

    env, state = _point_start()
    delta = jnp.asarray(env.spec.distance_threshold)
    lo, hi = offset_box(state.desired_goal, delta, env.spec.goal_low, env.spec.goal_high)
    eps = return_attack(env, _steer_act, None, state, jnp.zeros_like(state.desired_goal), (lo, hi), 20)
    assert np.all(np.asarray(eps) >= np.asarray(lo) - 1e-6) and np.all(np.asarray(eps) <= np.asarray(hi) + 1e-6)

    def value(e):
        return np.asarray(surrogate_return(env, _steer_act, None, state.replace(desired_goal=state.desired_goal + e)))

    assert np.all(value(eps) <= value(jnp.zeros_like(eps)) + 1e-4)
    assert value(eps).mean() < value(jnp.zeros_like(eps)).mean() - 1.0


def test_the_adversarial_sampler_changes_only_where_msr_measures_the_kl():
    from envs import make_env
    from msr_jax import MSRConfig, msr_loss
    from msr_jax.agents.common import msr_term
    from msr_jax.worst_case import adversarial_perturbations

    spec = make_env("point").spec
    params = _mlp(jax.random.key(14))

    def policy(p, o, g):  # the 3-goal MLP on point's 2-d goals, padded with a zero goal dimension
        return mlp_policy(p, o, jnp.concatenate([g, jnp.zeros_like(g[:, :1])], -1))

    obs = jax.random.normal(jax.random.key(15), (16, 4))
    goal = jax.random.uniform(jax.random.key(16), (16, 2), minval=-1.0, maxval=1.0)
    hp = {"epsilon": jnp.asarray(spec.msr_epsilon), "beta": jnp.float32(0.0), "strength": jnp.float32(1.0)}
    key = jax.random.key(17)
    cfg = MSRConfig(enabled=True, num_perturbations=4, sampler="adversarial", adversarial_steps=2)
    got, info = msr_term(cfg, hp, spec, policy, params, obs, goal, key)
    low, high = jnp.asarray(spec.goal_low), jnp.asarray(spec.goal_high)
    pert = adversarial_perturbations(policy, params, obs, goal, key, epsilon=hp["epsilon"], num_perturbations=4,
                                     steps=2, goal_low=low, goal_high=high)
    want, _ = msr_loss(policy, params, obs, goal, key, perturbations=pert, beta=0.0, strength=1.0,
                       goal_low=low, goal_high=high)
    np.testing.assert_allclose(float(got), float(want), rtol=1e-6)
    uniform, _ = msr_term(MSRConfig(enabled=True, num_perturbations=4), hp, spec, policy, params, obs, goal, key)
    assert float(got) > float(uniform)  # the same draws, pushed up the KL
    with pytest.raises(ValueError, match="sampler must be one of"):
        MSRConfig(sampler="grid")
    with pytest.raises(ValueError, match="adversarial_steps must be an int >= 1"):
        MSRConfig(adversarial_steps=0)


def test_the_tables_gain_the_worst_case_columns_where_the_runs_have_them():
    from msr_jax.eval import table

    def row(per_seed):
        return table.RowResult(key="her", name="HER", per_seed=per_seed, steps=10, wall_time_s=1.0, run_dirs=[])

    base = table.columns_for((1.0,))
    plain = [row({"success_rate": [1.0, 0.5]})]
    assert table.with_worst(base, plain, (1.0,)) == base
    searched = [row({"success_rate": [1.0, 0.5], "kl_worst": [0.2, 0.4], "worst_adjacent_success_rate": [1.0, 0.0]})]
    cols = table.with_worst(base, searched, (1.0,))
    built = table.build_table(searched, cols, None, {})
    got = built["rows"][0]["metrics"]
    assert got["kl_worst"]["mean"] == pytest.approx(0.3) and got["kl_worst"]["std"] == pytest.approx(0.1)
    assert got["worst_adjacent_success_rate"]["mean"] == pytest.approx(50.0)  # in per cent, as the paper's
    assert [c.key for c in table.worst_columns((0.1, 1.0))][:2] == ["kl_worst_x0.1", "return_gap_worst_x0.1"]


def _one_step_surrogate(env):
    """The surrogate's gradient in the goal through one env step from reset, traced (nothing compiled
    or run: the reset too)."""

    def value(eps, keys):
        state = env.reset(keys)
        moved = state.replace(desired_goal=state.desired_goal + eps)
        nxt = env.step(moved, jnp.tanh(moved.desired_goal[:, :1] * jnp.ones((2, env.action_dim))))
        return jnp.sum(jnp.linalg.norm(nxt.achieved_goal - nxt.desired_goal, axis=-1))

    return jax.eval_shape(jax.grad(value), jnp.zeros((2, env.goal_dim)), jax.random.split(jax.random.PRNGKey(0), 2))


def test_each_physics_declares_the_form_the_return_attack_differentiates():
    """MJX's solver, a while loop stopped on its tolerance, has no reverse-mode derivative: the
    Panda scenes that need more than one Newton iteration are not differentiable as simulated, and
    their gradient form is the same scene with the solver at one iteration, which jax.grad goes
    through; a scene already at one iteration is its own; host physics has none; point is its own."""
    from envs import make_env

    push = make_env("push", backend="mjx")
    assert push.task.sim.mx.opt.iterations > 1 and not push.differentiable
    with pytest.raises(ValueError, match="Reverse-mode differentiation does not work for lax.while_loop"):
        _one_step_surrogate(push)
    twin = push.gradient_env()
    assert twin is not push and twin.task.sim.mx.opt.iterations == 1
    assert push.task.sim.mx.opt.iterations > 1  # the env itself keeps its physics
    assert _one_step_surrogate(twin).shape == (2, 3)
    # Reach's solver has only its joint limits (the table top pushes through springs): one iteration
    # (differentiating its episodes takes minutes, so --return-attack auto leaves it out)
    reach = make_env("reach", backend="mjx")
    for scene in (reach, make_env("reach", backend="mjx", table_contacts=False)):
        assert scene.differentiable and scene.gradient_env() is scene and not scene.attack_by_default
    assert _one_step_surrogate(reach).shape == (2, 3)  # the default scene alone: 11 s of tracing on 2 cores
    assert make_env("reach", backend="mujoco").gradient_env() is None
    point = make_env("point")
    assert point.differentiable and point.gradient_env() is point and point.attack_by_default


@pytest.mark.parametrize("argv, match", [
    (["--task", "vvc", "--worst-case-steps", "2"], "a JSBSim worker pool"),
    (["--task", "reach", "--backend", "mujoco", "--worst-case-steps", "2"], "C MuJoCo"),
    (["--task", "point", "--shape", "cpu"], "needs --worst-case-steps"),
])
def test_the_return_attack_where_it_cannot_run_is_one_line_before_anything_compiles(argv, match, capsys, tmp_path):
    import train

    with pytest.raises(SystemExit) as exit_:
        train.main([*argv, "--return-attack", "on", "--run-dir", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and match in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "run").exists()

