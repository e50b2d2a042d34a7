"""Bad input in our words: one line (or one ValueError) that names the option or argument, what
it needs and what it got; an option typed for a field the run does not read is refused whatever
its value; config.json's fields that contradict each other are refused."""

import copy
import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import train
from msr_jax import config_json, msr_loss

ROOT = Path(__file__).resolve().parents[1]
V2 = json.loads((ROOT / "tests" / "data" / "v2-config.json").read_text())


def _refused(argv, capsys) -> str:
    with pytest.raises(SystemExit) as exit_:
        train.main([*argv, "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert exit_.value.code == 2 and len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize("argv, said", [
    (["--algo.msr.beta", "0.1"], "error: --algo.msr.beta: MSR is off (add --msr)"),  # β's default, typed
    (["--algo.msr.strength", "0.001"], "error: --algo.msr.strength: MSR is off (add --msr)"),
    (["--algo.msr.no-widen-goal-box"], "error: --algo.msr.widen-goal-box: MSR is off (add --msr)"),
    (["--algo", "sac", "--algo.her-ratio", "0.8"], "error: --algo.her-ratio: GC-SAC does not relabel"),
    (["--vvc.timeout", "truncate"], "error: --vvc.timeout: options of the vvc task, not of point"),
    (["--msr", "--algo.msr.adversarial-steps", "1"], "error: --algo.msr.adversarial-steps: the uniform sampler"),
])
def test_an_option_the_run_does_not_read_is_refused_even_at_its_default(argv, said, capsys, tmp_path):
    assert _refused([*argv, "--run-dir", str(tmp_path / "r")], capsys).startswith(said)
    assert not (tmp_path / "r").exists()
    # the same options where the run reads them are taken
    exp, _ = train.parse(["--msr", "--algo.msr.beta", "0.1", "--algo.msr.sampler", "adversarial",
                          "--algo.msr.adversarial-steps", "1", "--algo", "her", "--algo.her-ratio", "0.8"])
    assert exp.algo.msr.beta == 0.1 and exp.algo.her_ratio == 0.8


@pytest.mark.parametrize("argv, said", [
    (["--total-steps", "24000.5"], "error: --total-steps: an integer (or None), got 24000.5"),
    (["--seed", "1.5"], "error: --seed: an integer, got 1.5"),
    (["--num-seeds", "x"], "error: --num-seeds: an integer, got x"),
    (["--algo.lr", "abc"], "error: --algo.lr: a number, got abc"),
    (["--time-budget", "soon"], "error: --time-budget: a number (or None), got soon"),
])
def test_a_value_not_of_its_options_type_is_said_in_our_words(argv, said, capsys):
    assert _refused(argv, capsys) == said


def test_a_whole_number_in_another_form_is_the_integer_it_is():
    exp, _ = train.parse(["--total-steps", "1e5", "--algo.chunk-steps", "2.5e4", "--seed", "3.0"])
    assert (exp.algo.total_steps, exp.algo.chunk_steps, exp.run.seed) == (100_000, 25_000, 3)


def test_config_json_whose_algo_contradicts_its_her_flag_is_refused():
    data = copy.deepcopy(V2)
    assert data["algo"] == "her" and data["experiment"]["algo"]["her"] is True
    data["algo"] = "sac"
    with pytest.raises(ValueError, match=r"^algo: 'sac' contradicts experiment\.algo\.her = true"):
        config_json.from_json(data)


def test_a_list_of_the_wrong_kind_is_said_in_plain_words():
    data = copy.deepcopy(V2)
    data["experiment"]["algo"]["hidden"] = "x"
    with pytest.raises(ValueError) as err:
        config_json.from_json(data)
    assert "must be a list of integers" in str(err.value), err.value


def test_the_adversarial_steps_help_says_what_k_is(capsys):
    with pytest.raises(SystemExit):
        train.main(["--msr", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    at = out.index("--algo.msr.adversarial-steps")
    assert "K, the adversarial sampler's signed-gradient steps" in out[at:at + 300]


# --------------------------------------------------------------------------- the library and adapters


def test_msr_loss_refuses_perturbations_without_an_offset():
    def policy(p, o, g):
        return g, jnp.zeros_like(g)

    with pytest.raises(ValueError, match=r"perturbations must have shape \[N, M, G\] with N >= 1 .* got shape "
                                         r"\(0, 4, 2\)"):
        msr_loss(policy, None, jnp.zeros((4, 1)), jnp.zeros((4, 2)), None, perturbations=jnp.ones((0, 4, 2)))


def test_the_gymnasium_and_sb3_adapters_name_themselves_the_argument_and_the_shapes():
    from envs.adapters.gymnasium import GoalVectorEnv

    for bad in (2.5, "4", True):
        with pytest.raises(ValueError, match=rf"^GoalVectorEnv: num_envs must be an integer >= 1, got {bad!r}"):
            GoalVectorEnv("point", num_envs=bad)
    venv = GoalVectorEnv("point", num_envs=4)
    with pytest.raises(ValueError, match=r"GoalVectorEnv.compute_reward: achieved_goal and desired_goal must have "
                                         r"one shape \[\.\.\., 2\], got \(4, 3\) and \(4, 2\)"):
        venv.compute_reward(np.zeros((4, 3)), np.zeros((4, 2)))
    np.testing.assert_allclose(venv.compute_reward(np.zeros((4, 2)), np.ones((4, 2))), -np.sqrt(2.0) * np.ones(4),
                               rtol=1e-6)
    venv.close()
    from envs.adapters import sb3
    with pytest.raises(ValueError, match=r"^GoalSB3VecEnv: num_envs must be an integer"):
        sb3.GoalSB3VecEnv("point", num_envs=2.5)
    vec = sb3.GoalSB3VecEnv("point", num_envs=2)
    vec.reset()
    vec.step_async(np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"^GoalSB3VecEnv: actions must have shape \(2, 2\)"):
        vec.step_wait()
    vec.close()


def test_the_brax_adapter_refuses_an_action_of_another_shape_and_a_concrete_nan():
    import jax

    from envs.adapters.brax import BraxGoalEnv

    env = BraxGoalEnv.make("point")
    state = env.reset(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"^BraxGoalEnv.step: action must have shape \(2,\) .* got shape \(3,\)"):
        env.step(state, jnp.zeros(3))
    with pytest.raises(ValueError, match=r"^BraxGoalEnv.step: NaN in the action"):
        env.step(state, jnp.array([0.0, jnp.nan]))
    assert np.isfinite(float(env.step(state, jnp.zeros(2)).reward))
