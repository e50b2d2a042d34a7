"""The goal-env interface every task implements and every agent uses.

An agent only ever sees a *batched* `GoalEnv`: `reset(keys[B]) -> State` and
`step(state, action[B, A], reset_keys=None) -> State`, with its capabilities declared as
attributes (`num_envs`, `num_seeds`, `host_pool`, `autoresets`, `close`); seeds are always vmapped. Pure-JAX tasks write
the single-env version (`JaxGoalTask`) and are lifted with `VmapGoalEnv`;
host-simulated tasks subclass `GoalEnv` directly (one host callback per step, for every seed).
Wrappers (`Wrapper`) forward every attribute they do not define to the inner env, and
every env and wrapper has the one `step` signature, so any of them can be wrapped again.

Observation, achieved goal and desired goal are kept apart, so MSR and HER
address the goal by name rather than by slicing a flat vector.

Episodes: an env's `step` never resets. `AutoResetGoalEnv` starts a new episode where
the previous one ended, from the `reset_keys` its `step` is given, and keeps what an
off-policy learner needs to bootstrap through a time limit in `State.final_obs` /
`State.final_achieved_goal`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class State:
    """One env (or a batch of them, with a leading axis on every field).

    `terminated` ends an episode for good (no bootstrap); `truncated` only cuts it
    (time limit: the learner bootstraps from the value of the final observation).
    """

    obs: jax.Array  # [..., obs_dim] float32
    achieved_goal: jax.Array  # [..., goal_dim]
    desired_goal: jax.Array  # [..., goal_dim]
    reward: jax.Array  # [...] float32, reward of the transition that led here
    terminated: jax.Array  # [...] bool
    truncated: jax.Array  # [...] bool
    success: jax.Array  # [...] bool, is_success(achieved_goal, desired_goal)
    step_count: jax.Array  # [...] int32, steps taken in the current episode
    sim: Any  # task-specific pytree (positions, velocities, ...)
    # Set by AutoResetGoalEnv: the observation the episode actually ended in
    # (equals obs where no episode ended on this step).
    final_obs: jax.Array
    final_achieved_goal: jax.Array

    @property
    def done(self) -> jax.Array:
        return jnp.logical_or(self.terminated, self.truncated)


@dataclasses.dataclass(frozen=True)
class GoalSpec:
    """What a task declares about its goals: the box goals are sampled from, δ, the
    paper's ε' and the two dimensions the adjacent-goal grid spans."""

    goal_low: tuple[float, ...]
    goal_high: tuple[float, ...]
    distance_threshold: tuple[float, ...]  # δ, per goal dimension, in goal units
    msr_epsilon: tuple[float, ...]  # the paper's default ε' for this task
    # Two goal dimensions spanned by the adjacent-goal grid of the evaluation.
    grid_dims: tuple[int, int] = (0, 1)
    # ε = multiplier·δ for the adjacent grid (the paper: 1 for Reach/Push; 0.01, 0.1, 1 for VVC).
    grid_multipliers: tuple[float, ...] = (1.0,)
    # (low, high) the networks map goals from to [-1, 1]; None: the goal box.
    input_box: tuple[tuple[float, ...], tuple[float, ...]] | None = None

    @property
    def goal_dim(self) -> int:
        return len(self.goal_low)

    @property
    def network_goal_box(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        return (self.goal_low, self.goal_high) if self.input_box is None else self.input_box


class GoalEnv:
    """Batched goal env, as agents see it: `reset(keys[B]) -> State`,
    `step(state, action[B, A]) -> State`, and the task's goal functions.

    Subclasses set the dimensions and `spec`, and declare what they can do through
    the capability attributes below (callers read them; nothing probes with hasattr).
    """

    obs_dim: int
    goal_dim: int
    action_dim: int
    max_episode_steps: int
    spec: GoalSpec
    # Reaching the goal ends the episode; HER recomputes terminations with it.
    terminate_on_success: bool = True
    # The one batch size the env accepts per seed (a pool of host simulators), or None for any.
    num_envs: int | None = None
    # The seeds the env is built to step at once (its pool's size / num_envs), or None for any.
    num_seeds: int | None = None
    # Its simulators run in host processes: their state is not checkpointed, and the seeds
    # share one device (the pool's callback is one program's).
    host_pool: bool = False
    # `step_autoreset` restarts ended episodes itself, more cheaply than `AutoResetGoalEnv`.
    autoresets: bool = False
    # The "data" mesh a host-simulated env's calls are split over (`split_over`), or None.
    mesh = None
    # An episode, as simulated, is a JAX function of the goal that jax.grad goes through (pure
    # JAX; MJX only where its constraint solver runs one iteration, its tolerance-stopped while
    # loop having no reverse-mode derivative; never a host simulator). `gradient_env` gives the
    # env the evaluation's return attack differentiates.
    differentiable: bool = False
    # The return attack runs without being asked (--return-attack auto): where the episodes are
    # pure JAX (point). Through MJX it takes minutes (Reach's, differentiable as simulated: 134 s
    # of the final evaluation on one H100, the rest of it 9 s), so there it waits for
    # --return-attack on.
    attack_by_default: bool = False

    def reset(self, keys: jax.Array) -> State:
        raise NotImplementedError

    def step(self, state: State, action: jax.Array, reset_keys: jax.Array | None = None) -> State:
        """One step of every env. `reset_keys[B]`: fresh keys for the episodes that end on
        this step, for a wrapper that restarts them (`AutoResetGoalEnv`); None: no restart.
        An env itself never restarts an episode in `step`, and refuses keys
        (`_no_restart`)."""
        raise NotImplementedError

    def _no_restart(self, reset_keys) -> None:
        if reset_keys is not None:
            raise ValueError(f"{type(self).__name__}.step never restarts an episode: wrap it in AutoResetGoalEnv "
                             "to step with reset_keys")

    def step_autoreset(self, state: State, action: jax.Array, reset_keys: jax.Array) -> State:
        raise NotImplementedError(f"{type(self).__name__} declares autoresets={self.autoresets}")

    def compute_reward(self, achieved_goal: jax.Array, desired_goal: jax.Array) -> jax.Array:
        raise NotImplementedError

    def is_success(self, achieved_goal: jax.Array, desired_goal: jax.Array) -> jax.Array:
        raise NotImplementedError

    def termination_info(self, state: State):
        """What a replay row keeps of why its transition ended, for `relabel` (None: nothing)."""
        return None

    def relabel(self, achieved_goal, old_goal, new_goal, reward, terminated, success, info):
        """(reward, terminated, success) of a stored transition had its goal been `new_goal`.

        The default suits tasks whose only goal-dependent termination is success (point,
        Panda): reward and success from the task's functions; a termination without success
        is goal-independent (a crash) and keeps its reward. Tasks with other goal-dependent
        ends override it (VVC)."""
        new_success = self.is_success(achieved_goal, new_goal)
        failed = terminated & ~success
        reward = jnp.where(failed, reward, self.compute_reward(achieved_goal, new_goal))
        return reward, (failed | new_success) if self.terminate_on_success else failed, new_success

    def gradient_env(self) -> GoalEnv | None:
        """The env whose episodes the return attack differentiates: this one where it is
        `differentiable`, a twin whose physics has a differentiable form that differs from it
        (MJX's solver at one Newton iteration), or None where there is none (host simulators)."""
        return self if self.differentiable else None

    def split_over(self, mesh) -> GoalEnv:
        """This env with its batch laid out over `mesh`'s "data" axis (data parallel). A JAX
        env is one program that XLA lays out itself: `self`. A host-simulated env returns a
        twin whose host calls are split, each device's envs simulated by the process owning
        that device; the original still simulates the whole batch here (the evaluation's),
        and its `close` closes the twin's simulators too."""
        return self

    def close(self) -> None:
        """Release host resources (worker processes); nothing to do for pure-JAX envs."""

    def fault_counts(self) -> dict | None:
        """What went wrong with host resources over the env's life: {"worker_deaths", "hangs",
        "restarts"}; None when nothing did (always, for pure-JAX envs)."""
        return None


class Wrapper(GoalEnv):
    """A GoalEnv around another: every attribute it does not define is the inner
    env's (as Brax's wrappers forward), the declared capabilities included."""

    def __init__(self, env: GoalEnv):
        self.env = env

    def __getattr__(self, name):
        if name == "env":  # not set yet (e.g. while unpickling)
            raise AttributeError(name)
        return getattr(self.env, name)

    terminate_on_success = property(lambda self: self.env.terminate_on_success)
    num_envs = property(lambda self: self.env.num_envs)
    num_seeds = property(lambda self: self.env.num_seeds)
    host_pool = property(lambda self: self.env.host_pool)
    autoresets = property(lambda self: self.env.autoresets)
    mesh = property(lambda self: self.env.mesh)
    differentiable = property(lambda self: self.env.differentiable)
    attack_by_default = property(lambda self: self.env.attack_by_default)

    def gradient_env(self) -> GoalEnv | None:
        return self.env.gradient_env()  # the inner env's: the attack steps episodes without a wrapper

    def reset(self, keys):
        return self.env.reset(keys)

    def step(self, state, action, reset_keys=None):
        # An inner env written as step(state, action) still wraps: the keys go on only when given.
        if reset_keys is None:
            return self.env.step(state, action)
        return self.env.step(state, action, reset_keys)

    def compute_reward(self, achieved_goal, desired_goal):
        return self.env.compute_reward(achieved_goal, desired_goal)

    def is_success(self, achieved_goal, desired_goal):
        return self.env.is_success(achieved_goal, desired_goal)

    def termination_info(self, state):
        return self.env.termination_info(state)

    def relabel(self, *args):
        return self.env.relabel(*args)

    def close(self) -> None:
        self.env.close()

    def fault_counts(self) -> dict | None:
        return self.env.fault_counts()


class JaxGoalTask:
    """Base for single-env pure-JAX tasks. Subclasses define the fields of
    `GoalEnv` and `reset_one(key) -> State`, `step_one(state, action) -> State`.

    `step_one` must compute `reward`, `success` and `terminated` from the new
    state; the time limit (`truncated`) is applied here by `step`.
    """

    obs_dim: int
    goal_dim: int
    action_dim: int
    max_episode_steps: int
    spec: GoalSpec
    terminate_on_success: bool = True
    # What steps the physics: plain JAX here; "mjx" or "mujoco" (C MuJoCo on the host) for Panda.
    physics: str = "jax"

    def reset_one(self, key: jax.Array) -> State:
        raise NotImplementedError

    def step_one(self, state: State, action: jax.Array) -> State:
        raise NotImplementedError

    def compute_reward(self, achieved_goal, desired_goal):
        raise NotImplementedError

    def is_success(self, achieved_goal, desired_goal):
        raise NotImplementedError

    def sample_goal(self, key: jax.Array) -> jax.Array:
        low = jnp.asarray(self.spec.goal_low, jnp.float32)
        high = jnp.asarray(self.spec.goal_high, jnp.float32)
        return jax.random.uniform(key, low.shape, minval=low, maxval=high)

    def gradient_task(self) -> JaxGoalTask | None:
        """This task where jax.grad goes through its episodes as simulated, else a twin whose
        physics has a differentiable form, else None (physics on the host)."""
        return self if self.physics == "jax" else None

    def with_time_limit(self, state: State) -> State:
        truncated = jnp.logical_and(state.step_count >= self.max_episode_steps, ~state.terminated)
        return state.replace(truncated=truncated)


class DistanceGoalTask(JaxGoalTask):
    """Goals reached by distance, as in panda-gym: success ‖a − d‖ < δ; reward
    −‖a − d‖ (`reward_type="dense"`) or −1[‖a − d‖ > δ] (`"sparse"`). Needs
    `self.config.reward_type` and `self.config.distance_threshold`."""

    def compute_reward(self, achieved_goal, desired_goal):
        d = jnp.linalg.norm(achieved_goal - desired_goal, axis=-1)
        if self.config.reward_type == "dense":
            return -d
        return -(d > self.config.distance_threshold).astype(jnp.float32)

    def is_success(self, achieved_goal, desired_goal):
        d = jnp.linalg.norm(achieved_goal - desired_goal, axis=-1)
        return d < self.config.distance_threshold


# The physics backends a task may run on ("auto": chosen when the env is built); the Panda
# tasks take them all, the others none (`envs.registry.TaskInfo.physics_backends`).
BACKENDS = ("auto", "mjx", "mujoco")


def check_backend(owner: str, backend: str, allowed: tuple[str, ...] = BACKENDS) -> None:
    """One-line ValueError unless `backend` is one of `allowed`."""
    if backend not in allowed:
        raise ValueError(f"{owner}: backend must be one of {', '.join(allowed)}, got {backend!r}")


def check_distance_task_config(task: str, cfg) -> None:
    """The checks every DistanceGoalTask config shares; one-line errors."""
    if cfg.reward_type not in ("dense", "sparse"):
        raise ValueError(f"{task}: reward_type must be 'dense' or 'sparse', got {cfg.reward_type!r}")
    if cfg.distance_threshold <= 0:
        raise ValueError(f"{task}: distance_threshold must be > 0, got {cfg.distance_threshold}")
    if cfg.max_episode_steps <= 0:
        raise ValueError(f"{task}: max_episode_steps must be > 0, got {cfg.max_episode_steps}")


def make_state(obs, achieved_goal, desired_goal, reward, terminated, success, step_count, sim) -> State:
    """A State with the auto-reset fields filled by their no-reset values."""
    return State(
        obs=obs,
        achieved_goal=achieved_goal,
        desired_goal=desired_goal,
        reward=jnp.asarray(reward, jnp.float32),
        terminated=jnp.asarray(terminated, bool),
        truncated=jnp.zeros_like(jnp.asarray(terminated, bool)),
        success=jnp.asarray(success, bool),
        step_count=jnp.asarray(step_count, jnp.int32),
        sim=sim,
        final_obs=obs,
        final_achieved_goal=achieved_goal,
    )


class VmapGoalEnv(GoalEnv):
    """Lifts a single-env `JaxGoalTask` to the batched `GoalEnv` interface; the
    dimensions, spec and goal functions are the task's."""

    def __init__(self, task: JaxGoalTask):
        self.task = task
        self.terminate_on_success = task.terminate_on_success
        self.differentiable = task.gradient_task() is task
        self.attack_by_default = self.differentiable and task.physics == "jax"
        # Jitted (and inlined where traced): the evaluation's rollout, at a training chunk's batch,
        # takes the chunk's trace of the step from JAX's cache (an MJX step: seconds to trace).
        self._reset = jax.jit(jax.vmap(task.reset_one), inline=True)
        self._step = jax.jit(jax.vmap(lambda s, a: task.with_time_limit(task.step_one(s, a))), inline=True)

    def __getattr__(self, name):
        if name == "task":
            raise AttributeError(name)
        return getattr(self.task, name)

    def gradient_env(self) -> GoalEnv | None:
        twin = self.task.gradient_task()
        return None if twin is None else self if twin is self.task else VmapGoalEnv(twin)

    def reset(self, keys: jax.Array) -> State:
        return self._reset(keys)

    def step(self, state: State, action: jax.Array, reset_keys: jax.Array | None = None) -> State:
        self._no_restart(reset_keys)
        return self._step(state, action)

    def compute_reward(self, achieved_goal, desired_goal):
        return self.task.compute_reward(achieved_goal, desired_goal)

    def is_success(self, achieved_goal, desired_goal):
        return self.task.is_success(achieved_goal, desired_goal)


class AutoResetGoalEnv(Wrapper):
    """Starts a new episode in every env whose episode ended on this step.

    The returned state carries the *new* episode's observation in `obs` and the
    observation the old episode ended in in `final_obs`; `reward`, `terminated`,
    `truncated` and `success` still describe the transition that just happened.
    An env that declares `autoresets` (a host pool restarts episodes inside its one
    callback) does this itself in `step_autoreset`, which is used instead.
    """

    def step(self, state: State, action: jax.Array, reset_keys: jax.Array | None = None) -> State:
        """`reset_keys[B]`: fresh keys for the episodes that restart; None: a plain step of the
        inner env (ended episodes stay ended)."""
        if reset_keys is None:
            return self.env.step(state, action)
        if self.env.autoresets:
            return self.env.step_autoreset(state, action, reset_keys)
        nxt = self.env.step(state, action)
        fresh = self.env.reset(reset_keys)
        done = nxt.done

        def pick(new, old):
            d = done.reshape(done.shape + (1,) * (new.ndim - done.ndim))
            return jnp.where(d, new, old)

        restarted = jax.tree.map(pick, fresh, nxt)
        return restarted.replace(
            reward=nxt.reward,
            terminated=nxt.terminated,
            truncated=nxt.truncated,
            success=nxt.success,
            final_obs=nxt.obs,
            final_achieved_goal=nxt.achieved_goal,
        )
