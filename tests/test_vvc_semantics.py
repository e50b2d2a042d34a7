"""VVC's rule options (`envs.vvc.env.VVCSemantics`) against values worked out by hand:
the timeout as a truncation at step 400 or FlyCraft's termination at 399, and HER's relabelled
reward and termination for each way a stored row can have ended, under each relabel rule."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from envs.vvc import task
from envs.vvc.env import FLYCRAFT, VVCConfig, VVCEnv, VVCSemantics

GAMMA, T = 0.995, 400


def dense_by_hand(ag, g):
    """−0.5·(angle/180)^0.5 − 0.5·min(|Δv|/100, 1)^0.5, the angle from unit vectors by arccos."""

    def unit(v, mu, chi):
        mu, chi = math.radians(mu), math.radians(chi)
        return np.array([math.cos(mu) * math.sin(chi), math.cos(mu) * math.cos(chi), math.sin(mu)])

    angle = math.degrees(math.acos(min(1.0, float(unit(*ag) @ unit(*g)))))
    return -0.5 * math.sqrt(angle / 180.0) - 0.5 * math.sqrt(min(abs(ag[0] - g[0]) / 100.0, 1.0))


def penalty_by_hand(t):
    return -sum(GAMMA**k for k in range(T - t))  # −1 on every step left, discounted


def scaled(g):  # FlyCraft's min-max scaling of (v, μ, χ) over [0, 1000] × [−90, 90] × [−180, 180]
    return (g[0] / 1000.0, (g[1] + 90.0) / 180.0, (g[2] + 180.0) / 360.0)


def test_dense_reward_by_hand_matches_the_task():
    ag, g = (200.0, 10.0, 20.0), (180.0, -10.0, -20.0)
    got = float(task.compute_reward(jnp.array([ag]), jnp.array([g]))[0])
    assert abs(got - dense_by_hand(ag, g)) < 1e-5


# ----------------------------------------------------------------------------- the timeout


def _after(rules, t_before, goal=(230.0, 20.0, 40.0)):
    """The transition from step `t_before` in level flight at 200 m/s (no other rule fires)."""
    raw0 = np.array([[0, 2, 0, 200, 0, 0, 0, 5000]], np.float32)
    s = task.initial_state(rules, raw0, jnp.ones(1), jnp.asarray([goal], jnp.float32), jnp.zeros(1, jnp.uint32))
    s = s.replace(step_count=jnp.full((1,), t_before, jnp.int32))
    return task.transition(rules, s, raw0, jnp.ones(1), jnp.zeros(1, bool), jnp.ones(1, bool))


@pytest.mark.parametrize("timeout", ["truncate", "terminate"])
def test_the_timeout_rule(timeout):
    rules = task.VVCRules(timeout=timeout)
    dense = dense_by_hand((200.0, 0.0, 0.0), (230.0, 20.0, 40.0))
    last = T - 1 if timeout == "terminate" else T  # the step the timeout fires on
    before = _after(rules, last - 2)
    assert int(before.sim.termination[0]) == task.NONE and not bool(before.done[0])
    assert abs(float(before.reward[0]) - dense) < 1e-5
    end = _after(rules, last - 1)
    assert int(end.sim.termination[0]) == task.TIMEOUT and int(end.step_count[0]) == last
    assert abs(float(end.reward[0]) - (dense - 1.0)) < 1e-5  # FlyCraft adds −1 to the dense reward
    # FlyCraft's timeout is a termination (SB3 stores it as one and never bootstraps); ours truncates
    assert bool(end.terminated[0]) == (timeout == "terminate")
    assert bool(end.truncated[0]) == (timeout == "truncate")


def test_a_success_on_the_last_step_is_a_success():
    end = _after(task.VVCRules(timeout="terminate"), T - 2, goal=(200.0, 0.0, 0.0))
    assert int(end.sim.termination[0]) == task.SUCCESS and bool(end.terminated[0])


# ----------------------------------------------------------------------------- HER relabelling

AG = (200.0, 10.0, 20.0)  # the achieved goal after the stored step
OLD = (240.0, -25.0, 50.0)  # the goal it was stored with
NEAR = (205.0, 11.0, 21.0)  # a new goal it meets: |Δv| 5 < 10, angle ≈ 1.3° < 3
FAR = (180.0, -10.0, -20.0)  # a new goal it does not
t = 120  # the step count after the stored step


def stored(code):
    """(reward, terminated) of the stored row, by the rules' defaults (dense + what the end adds)."""
    bonus = {task.NONE: 0.0, task.SUCCESS: 0.0, task.TIMEOUT: -1.0}.get(code, penalty_by_hand(t))
    return dense_by_hand(AG, OLD) + bonus, code not in (task.NONE, task.TIMEOUT)


def expected(rule, code, new, timeout="truncate"):
    """(reward, terminated, success) of the relabelled row, worked out from each rule's statement."""
    success = new == NEAR
    reward, term = stored(code)
    if timeout == "terminate" and code == task.TIMEOUT:
        term = True
    if rule == "sb3":  # SB3: compute_reward alone, the stored done
        return dense_by_hand(AG, new), term, success
    if rule == "sb3_scaled":  # the same on the scaled goals, read as m/s and degrees
        return dense_by_hand(scaled(AG), scaled(new)), term, success
    # ours: a success ends it with 0 added; crash-like ends keep their penalty, the timeout its −1;
    # moving away (measured against the old goal) does not end it
    if success:
        return dense_by_hand(AG, new), True, True
    if code in task.GOAL_INDEPENDENT:
        return dense_by_hand(AG, new) + penalty_by_hand(t), True, False
    if code == task.TIMEOUT:
        return dense_by_hand(AG, new) - 1.0, timeout == "terminate", False
    return dense_by_hand(AG, new), False, False


CASES = [(c, n) for c in (task.NONE, task.SUCCESS, task.CRASH, task.TIMEOUT, task.MOVE_AWAY) for n in (NEAR, FAR)]


@pytest.mark.parametrize("timeout", ["truncate", "terminate"])
@pytest.mark.parametrize("rule", task.RELABELS)
def test_relabelled_reward_and_termination_of_every_case(rule, timeout):
    rules = task.VVCRules(relabel=rule, timeout=timeout)
    codes = jnp.array([c for c, _ in CASES], jnp.int32)
    rewards, terms = zip(*(stored(c) for c, _ in CASES))
    terms = [tm or (timeout == "terminate" and c == task.TIMEOUT) for tm, (c, _) in zip(terms, CASES)]
    n = len(CASES)
    got_r, got_t, got_s = task.relabel(
        rules, jnp.array([AG] * n), jnp.array([OLD] * n), jnp.array([g for _, g in CASES]),
        jnp.array(rewards, jnp.float32), codes, jnp.array(terms))
    for k, (code, new) in enumerate(CASES):
        r, term, success = expected(rule, code, new, timeout)
        case = f"{task.TERMINATION_NAMES[code]} → {'near' if new == NEAR else 'far'}"
        assert abs(float(got_r[k]) - r) < 1e-3, case
        assert bool(got_t[k]) == term, case
        assert bool(got_s[k]) == success, case


def test_the_authors_scaled_relabelled_rewards_are_near_zero():
    # What their HER computed: whatever the goals, a relabelled reward above −0.05 (the real ones reach −1)
    rng = np.random.default_rng(0)
    a = rng.uniform((150, -30, -60), (250, 30, 60), (1000, 3)).astype(np.float32)
    g = rng.uniform((150, -30, -60), (250, 30, 60), (1000, 3)).astype(np.float32)
    r, _, _ = task.relabel(task.VVCRules(relabel="sb3_scaled"), a, a, g, np.zeros(1000, np.float32),
                           np.zeros(1000, np.int32), np.zeros(1000, bool))
    real = task.compute_reward(a, g)
    assert float(r.min()) > -0.06 and float(real.min()) < -0.7


# ----------------------------------------------------------------------------- the options


def test_semantics_reach_the_rules_and_the_network_box():
    env = VVCEnv(VVCConfig(num_envs=2, semantics=FLYCRAFT))  # builds no pool until it steps
    assert (env.rules.timeout, env.rules.relabel) == ("terminate", "sb3")
    assert env.spec.network_goal_box == ((0.0, -90.0, -180.0), (1000.0, 90.0, 180.0))
    assert env.spec.goal_low == task.GOAL_LOW  # the goal box (sampling, MSR's clip) is unchanged
    ours = VVCEnv(VVCConfig(num_envs=2))
    assert ours.spec.network_goal_box == (task.GOAL_LOW, task.GOAL_HIGH)
    with pytest.raises(ValueError, match="relabel"):
        VVCSemantics(relabel="her")


def test_the_paper_preset_takes_the_authors_rules_and_other_tasks_refuse_them():
    from msr_jax.config_json import from_json, to_json
    from msr_jax.experiment import Experiment

    paper = Experiment.from_preset("her", "vvc", "paper", platform="cpu")
    assert paper.vvc == FLYCRAFT and paper.run.kl_direction == "clean||perturbed"
    assert Experiment.from_preset("her", "vvc", "fast", platform="cpu").vvc == VVCSemantics()
    assert from_json(to_json(paper)).vvc == FLYCRAFT  # config.json records them
    old = to_json(paper)
    del old["experiment"]["vvc"]  # a run dir written before the option: ours
    assert from_json(old).vvc == VVCSemantics()
    with pytest.raises(ValueError, match="vvc task"):
        Experiment.from_preset("her", "point", platform="cpu").__class__(task="point", vvc=FLYCRAFT)
