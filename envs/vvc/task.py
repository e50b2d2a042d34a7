"""VVC task rules in JAX: goals, observation scaling, reward,
success and the terminations, as pure functions of the host's flight state.

The host (`jsbsim_sim`) only flies the aircraft; everything that depends on the
goal or on the episode's history is computed here, so that HER can relabel with
`compute_reward` / `is_success` and the termination rules are testable on
constructed states without a simulator.

Reward on the next state:  r = −0.5·(angle/180)^0.5 − 0.5·min(|Δv|/100, 1)^0.5,
angle = the angle (deg) between the velocity vectors (v cosμ sinχ, v cosμ cosχ,
v sinμ) of the state and of the goal. On the step where a termination fires its
own reward is added (FlyCraft's convention, `termination_reward="add"`) or
replaces the dense one (`"replace"`): success 0; timeout −1; crash, extreme
state, moving away, continuous roll and negative-g bank −(1 − γ^(T − t))/(1 − γ)
with t the step count after the step, T = 400, γ = 0.995.

Terminations, the first that fires wins, in this order: success (|Δv| < 10 and
angle < 3°), crash (h < 0 or ground contact in any substep, or a non-finite
simulation), extreme state (v > 400 or |p| > 300), timeout (t ≥ 400: a
*truncation*; or FlyCraft's t ≥ 399 as a termination, `VVCRules.timeout`),
moving away (μ and χ errors each grew on 20 consecutive steps; an error ≤ 1°
resets its count), continuous roll (> 720° rolled in one
direction), negative-g bank (|φ| > 60° with nz < 0 for 20 consecutive steps).
The history rules follow FlyCraft's definitions (counters start at −1 against
a previous error of −360°; a roll step of |Δφ| < 0.01° resets the roll sum).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from envs.core import State

# Observation [φ, θ, ψ, v, μ, χ, p, h] and its fixed scaling bounds (deg, m/s, deg/s, m).
OBS_LOW = (-180.0, -90.0, -180.0, 0.0, -90.0, -180.0, -300.0, 0.0)
OBS_HIGH = (180.0, 90.0, 180.0, 1000.0, 90.0, 180.0, 300.0, 20000.0)
GOAL_SLICE = slice(3, 6)  # achieved goal = raw[..., GOAL_SLICE] = (v, μ, χ)
# FlyCraft's bounds of a goal, those of (v, μ, χ) in the observation: its wrappers scale by them
FLYCRAFT_GOAL_LOW, FLYCRAFT_GOAL_HIGH = OBS_LOW[GOAL_SLICE], OBS_HIGH[GOAL_SLICE]
GOAL_LOW = (150.0, -30.0, -60.0)
GOAL_HIGH = (250.0, 30.0, 60.0)
DELTA = (10.0, 3.0, 3.0)  # success thresholds (v m/s, angle deg, angle deg)
MSR_EPSILON = (1.0, 0.3, 0.3)  # ε' = 0.1·δ

# Termination codes (State.sim.termination), in the order the rules are checked.
NONE, SUCCESS, CRASH, EXTREME, TIMEOUT, MOVE_AWAY, ROLL, NEG_G = range(8)
TERMINATION_NAMES = (
    "none", "success", "crash", "extreme_state", "timeout", "moving_away", "continuous_roll", "negative_g_bank",
)  # fmt: skip


# How the episode's time limit ends it: "truncate" at step T (bootstrapped: the state is not
# terminal) or "terminate" at step T − 1 as FlyCraft does (its timeout fires at
# step_cnt >= T − 1 and reports terminated, so SB3 never bootstraps there).
TIMEOUTS = ("truncate", "terminate")
# What HER makes of a relabelled row: "task" redoes the task's rules for the new goal (success
# ends it; crash-like ends keep their penalty; see `relabel`); "sb3" is SB3's HerReplayBuffer
# over FlyCraft: the dense reward for the new goal alone, the stored termination kept;
# "sb3_scaled" is what the authors' runs computed: the same, with the dense reward taken of the
# [0, 1]-scaled goals their buffer holds as if they were m/s and degrees (a bug: such rewards
# lie in about [−0.05, 0] where the real ones reach −1).
RELABELS = ("task", "sb3", "sb3_scaled")


@dataclasses.dataclass(frozen=True)
class VVCRules:
    max_episode_steps: int = 400
    gamma: float = 0.995
    v_threshold: float = 10.0
    angle_threshold: float = 3.0
    v_max: float = 400.0
    p_max: float = 300.0
    crash_altitude_m: float = 0.0
    move_away_steps: int = 20  # 2 s at 10 Hz
    move_away_ignore_deg: float = 1.0
    roll_limit_deg: float = 720.0
    roll_still_deg: float = 0.01
    neg_g_steps: int = 20
    neg_g_phi_deg: float = 60.0
    timeout_reward: float = -1.0
    success_reward: float = 0.0
    termination_reward: str = "add"  # "add" (FlyCraft) or "replace" the dense reward
    timeout: str = "truncate"  # see TIMEOUTS
    relabel: str = "task"  # see RELABELS

    def __post_init__(self):
        if self.timeout not in TIMEOUTS:
            raise ValueError(f"vvc: timeout must be one of {', '.join(TIMEOUTS)}, got {self.timeout!r}")
        if self.relabel not in RELABELS:
            raise ValueError(f"vvc: relabel must be one of {', '.join(RELABELS)}, got {self.relabel!r}")
        if self.termination_reward not in ("add", "replace"):
            raise ValueError(
                f"VVCRules: termination_reward must be 'add' or 'replace', got {self.termination_reward!r}"
            )
        if not 0.0 < self.gamma < 1.0:
            raise ValueError(f"VVCRules: gamma must be in (0, 1), got {self.gamma}")


@struct.dataclass
class VVCSim:
    """Per-env task state carried in `State.sim` (leading batch axis on every field)."""

    raw: jax.Array  # [8] f32: unscaled [φ, θ, ψ, v, μ, χ, p, h]
    nz: jax.Array  # f32, load factor (g)
    mu_count: jax.Array  # i32, steps the μ error grew in a row (FlyCraft: starts at −1)
    chi_count: jax.Array  # i32
    prev_mu_err: jax.Array  # f32 (starts at −360)
    prev_chi_err: jax.Array  # f32
    roll_dir: jax.Array  # i32: −1 / +1 direction of the current roll, 0 none
    roll_sum: jax.Array  # f32, degrees rolled in roll_dir
    neg_g_count: jax.Array  # i32, steps with |φ| > 60° and nz < 0 in a row
    termination: jax.Array  # i32, code of the rule that ended the last transition (NONE if none)
    needs_reset: jax.Array  # bool: the host sim is still in the ended episode; reset it first next step
    reset_seed: jax.Array  # u32, seed for that reset
    restarted: jax.Array  # bool: the host worker was restarted during the last step


# ----------------------------------------------------------------------------- goal functions


def velocity_vector(goal: jax.Array) -> jax.Array:
    """(v, μ, χ) → (east, north, up) velocity; angles in degrees."""
    v, mu, chi = goal[..., 0], jnp.deg2rad(goal[..., 1]), jnp.deg2rad(goal[..., 2])
    return jnp.stack([v * jnp.cos(mu) * jnp.sin(chi), v * jnp.cos(mu) * jnp.cos(chi), v * jnp.sin(mu)], axis=-1)


def velocity_angle(achieved_goal: jax.Array, desired_goal: jax.Array) -> jax.Array:
    """Angle (deg) between the two velocity vectors; atan2 form, accurate near 0 in float32."""
    a, b = velocity_vector(achieved_goal), velocity_vector(desired_goal)
    cross = jnp.linalg.norm(jnp.cross(a, b), axis=-1)
    return jnp.rad2deg(jnp.arctan2(cross, jnp.sum(a * b, axis=-1)))


def compute_reward(achieved_goal: jax.Array, desired_goal: jax.Array) -> jax.Array:
    """Dense VVC reward of being at `achieved_goal` when the goal is `desired_goal` (any batch shape)."""
    angle = velocity_angle(achieved_goal, desired_goal)
    dv = jnp.abs(achieved_goal[..., 0] - desired_goal[..., 0])
    return -0.5 * jnp.sqrt(angle / 180.0) - 0.5 * jnp.sqrt(jnp.minimum(dv / 100.0, 1.0))


def is_success(achieved_goal, desired_goal, v_threshold: float = 10.0, angle_threshold: float = 3.0) -> jax.Array:
    dv = jnp.abs(achieved_goal[..., 0] - desired_goal[..., 0])
    return jnp.logical_and(dv < v_threshold, velocity_angle(achieved_goal, desired_goal) < angle_threshold)


def sample_goal(key: jax.Array) -> jax.Array:
    """One goal, uniform in the goal box."""
    low, high = jnp.asarray(GOAL_LOW, jnp.float32), jnp.asarray(GOAL_HIGH, jnp.float32)
    return jax.random.uniform(key, (3,), minval=low, maxval=high)


def flycraft_scaled(goal: jax.Array) -> jax.Array:
    """A goal as FlyCraft's wrappers store it: min-max scaled to [0, 1] by its bounds, clipped."""
    low, high = jnp.asarray(FLYCRAFT_GOAL_LOW, jnp.float32), jnp.asarray(FLYCRAFT_GOAL_HIGH, jnp.float32)
    return jnp.clip((goal - low) / (high - low), 0.0, 1.0)


def scale_obs(raw: jax.Array) -> jax.Array:
    low, high = jnp.asarray(OBS_LOW, jnp.float32), jnp.asarray(OBS_HIGH, jnp.float32)
    return (raw - low) / (high - low)


def termination_penalty(rules: VVCRules, step_count: jax.Array) -> jax.Array:
    """−(1 − γ^(T − t))/(1 − γ): the discounted sum of −1 over the steps left."""
    left = jnp.maximum(rules.max_episode_steps - step_count, 0).astype(jnp.float32)
    return -(1.0 - rules.gamma**left) / (1.0 - rules.gamma)


# Terminations that do not depend on the goal: HER keeps them (and their penalty) on a new goal.
GOAL_INDEPENDENT = (CRASH, EXTREME, ROLL, NEG_G)


def relabel(rules: VVCRules, achieved_goal, old_goal, new_goal, reward, code, terminated):
    """(reward, terminated, success) of a stored transition (termination `code`, its
    `reward` got on `old_goal`, `terminated` as stored) had its goal been `new_goal`.

    `rules.relabel == "task"`, by the rules' order: success first; then a goal-independent
    end or the timeout as stored, with the reward that termination added; "moving away"
    was measured against the old goal over 20 steps, which one row cannot redo for another
    goal, so it does not end the episode. `"sb3"`: the dense reward on the new goal and the
    stored `terminated`, whatever ended the row (SB3's HerReplayBuffer over FlyCraft's
    `compute_reward`); `"sb3_scaled"`: the same on the scaled goals (`RELABELS`)."""
    new_success = is_success(achieved_goal, new_goal, rules.v_threshold, rules.angle_threshold)
    if rules.relabel != "task":
        a, g = (achieved_goal, new_goal) if rules.relabel == "sb3" else (flycraft_scaled(achieved_goal),
                                                                           flycraft_scaled(new_goal))
        return compute_reward(a, g), jnp.asarray(terminated, bool), new_success
    kept = jnp.isin(code, jnp.asarray((*GOAL_INDEPENDENT, TIMEOUT)))
    dense_old, dense_new = compute_reward(achieved_goal, old_goal), compute_reward(achieved_goal, new_goal)
    bonus = reward - dense_old if rules.termination_reward == "add" else reward  # what the end added
    new_code = jnp.where(new_success, SUCCESS, jnp.where(kept, code, NONE))
    new_bonus = jnp.where(new_success, rules.success_reward, bonus)
    ended = new_code != NONE
    if rules.termination_reward == "add":
        new_reward = dense_new + jnp.where(ended, new_bonus, 0.0)
    else:
        new_reward = jnp.where(ended, new_bonus, dense_new)
    return new_reward, ended & ((new_code != TIMEOUT) | (rules.timeout == "terminate")), new_success


def _wrap180(x):
    return (x + 180.0) % 360.0 - 180.0


# ----------------------------------------------------------------------------- transitions


def initial_sim(raw, nz, reset_seed, needs_reset) -> VVCSim:
    """Task state at the start of an episode (batched: raw [B, 8])."""
    B = raw.shape[0]
    i32 = lambda v: jnp.full((B,), v, jnp.int32)  # noqa: E731
    f32 = lambda v: jnp.full((B,), v, jnp.float32)  # noqa: E731
    return VVCSim(
        raw=jnp.asarray(raw, jnp.float32),
        nz=jnp.asarray(nz, jnp.float32),
        mu_count=i32(-1),
        chi_count=i32(-1),
        prev_mu_err=f32(-360.0),
        prev_chi_err=f32(-360.0),
        roll_dir=i32(0),
        roll_sum=f32(0.0),
        neg_g_count=i32(0),
        termination=i32(NONE),
        needs_reset=jnp.broadcast_to(jnp.asarray(needs_reset, bool), (B,)),
        reset_seed=jnp.broadcast_to(jnp.asarray(reset_seed, jnp.uint32), (B,)),
        restarted=jnp.zeros((B,), bool),
    )


def initial_state(rules: VVCRules, raw, nz, desired_goal, reset_seed, needs_reset=False) -> State:
    """A batched State at the start of an episode from the host's reset result."""
    raw = jnp.asarray(raw, jnp.float32)
    B = raw.shape[0]
    achieved = raw[:, GOAL_SLICE]
    obs = scale_obs(raw)
    sim = initial_sim(raw, jnp.broadcast_to(jnp.asarray(nz, jnp.float32), (B,)), reset_seed, needs_reset)
    return State(
        obs=obs,
        achieved_goal=achieved,
        desired_goal=jnp.asarray(desired_goal, jnp.float32),
        reward=jnp.zeros((B,), jnp.float32),
        terminated=jnp.zeros((B,), bool),
        truncated=jnp.zeros((B,), bool),
        success=is_success(achieved, desired_goal, rules.v_threshold, rules.angle_threshold),
        step_count=jnp.zeros((B,), jnp.int32),
        sim=sim,
        final_obs=obs,
        final_achieved_goal=achieved,
    )


def transition(rules: VVCRules, state: State, raw, nz, crashed, ok) -> State:
    """The State after one agent step, given the host's new flight state.

    `raw` [B, 8], `nz` [B], `crashed` [B], `ok` [B] as returned by the host.
    Pure and batched; does not reset anything.
    """
    raw = jnp.asarray(raw, jnp.float32)
    nz = jnp.asarray(nz, jnp.float32)
    prev = state.sim
    goal = state.desired_goal
    achieved = raw[:, GOAL_SLICE]
    phi, v, mu, chi, p, h = raw[:, 0], raw[:, 3], raw[:, 4], raw[:, 5], raw[:, 6], raw[:, 7]
    t = state.step_count + 1

    # moving away: μ and χ errors both growing for `move_away_steps` steps in a row
    mu_err = jnp.abs(goal[:, 1] - mu)
    chi_err = jnp.abs(goal[:, 2] - chi)
    chi_err = jnp.minimum(chi_err, 360.0 - chi_err)

    def grow(err, prev_err, count):
        return jnp.where((err <= rules.move_away_ignore_deg) | (err <= prev_err), 0, count + 1).astype(jnp.int32)

    mu_count = grow(mu_err, prev.prev_mu_err, prev.mu_count)
    chi_count = grow(chi_err, prev.prev_chi_err, prev.chi_count)
    moving_away = (mu_count >= rules.move_away_steps) & (chi_count >= rules.move_away_steps)

    # continuous roll: degrees rolled without changing direction (shorter arc per step)
    dphi = _wrap180(phi - prev.raw[:, 0])
    still = jnp.abs(phi - prev.raw[:, 0]) < rules.roll_still_deg
    direction = jnp.where(dphi < 0.0, -1, 1).astype(jnp.int32)
    same = direction == prev.roll_dir
    roll_sum = jnp.where(still, 0.0, jnp.where(same, prev.roll_sum + jnp.abs(dphi), jnp.abs(dphi)))
    roll_dir = jnp.where(still, 0, direction).astype(jnp.int32)
    rolling = roll_sum > rules.roll_limit_deg

    # negative-g bank
    banked_neg_g = (jnp.abs(phi) > rules.neg_g_phi_deg) & (nz < 0.0)
    neg_g_count = jnp.where(banked_neg_g, prev.neg_g_count + 1, 0).astype(jnp.int32)
    neg_g = neg_g_count >= rules.neg_g_steps

    success = is_success(achieved, goal, rules.v_threshold, rules.angle_threshold)
    crash = (h < rules.crash_altitude_m) | jnp.asarray(crashed, bool) | ~jnp.asarray(ok, bool)
    extreme = (v > rules.v_max) | (jnp.abs(p) > rules.p_max)
    timeout = t >= rules.max_episode_steps - (rules.timeout == "terminate")

    code = jnp.full(t.shape, NONE, jnp.int32)
    for cond, c in reversed(((success, SUCCESS), (crash, CRASH), (extreme, EXTREME), (timeout, TIMEOUT),
                             (moving_away, MOVE_AWAY), (rolling, ROLL), (neg_g, NEG_G))):  # fmt: skip
        code = jnp.where(cond, c, code)

    penalty = termination_penalty(rules, t)
    bonus = jnp.where(code == SUCCESS, rules.success_reward, jnp.where(code == TIMEOUT, rules.timeout_reward, penalty))
    dense = compute_reward(achieved, goal)
    ended = code != NONE
    if rules.termination_reward == "add":
        reward = dense + jnp.where(ended, bonus, 0.0)
    else:
        reward = jnp.where(ended, bonus, dense)

    obs = scale_obs(raw)
    sim = prev.replace(
        raw=raw,
        nz=nz,
        mu_count=mu_count,
        chi_count=chi_count,
        prev_mu_err=mu_err,
        prev_chi_err=chi_err,
        roll_dir=roll_dir,
        roll_sum=roll_sum,
        neg_g_count=neg_g_count,
        termination=code,
        needs_reset=jnp.zeros_like(prev.needs_reset),
        restarted=jnp.zeros_like(prev.restarted),
    )
    return State(
        obs=obs,
        achieved_goal=achieved,
        desired_goal=goal,
        reward=reward.astype(jnp.float32),
        terminated=ended & ((code != TIMEOUT) | (rules.timeout == "terminate")),
        truncated=(code == TIMEOUT) & (rules.timeout == "truncate"),
        success=success,
        step_count=t.astype(jnp.int32),
        sim=sim,
        final_obs=obs,
        final_achieved_goal=achieved,
    )
