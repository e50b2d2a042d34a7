"""Our goal tasks as gymnasium envs, for PyTorch-side code (SB3, CleanRL, ...).

    from envs.adapters.gymnasium import GoalVectorEnv, GoalGymEnv

    venv = GoalVectorEnv("reach", num_envs=16)          # gymnasium.vector.VectorEnv
    obs, info = venv.reset(seed=0)                       # obs: dict of [16, ...] arrays
    obs, reward, terminated, truncated, info = venv.step(venv.action_space.sample())
    env = GoalGymEnv("point")                            # one env: a gymnasium.Env

Observations are the GoalEnv dict of gymnasium-robotics and panda-gym:
`observation`, `achieved_goal`, `desired_goal`. `compute_reward(achieved_goal,
desired_goal, info)` is the task's own reward over any leading batch shape (what
HER relabelling calls). The vector env resets an ended episode in the same step
(`AutoresetMode.SAME_STEP`): the returned observation starts the new episode, and
`info["final_obs"]` (an object array, set where `info["_final_obs"]`) holds the one the
episode ended in. `info["is_success"]` is the task's success flag of the step taken.

Each call runs one jitted step of the whole batch (JAX tasks) or one round trip
through the simulator pool (`vvc`); arrays come back as NumPy.
"""

from __future__ import annotations

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from envs.core import AutoResetGoalEnv, GoalEnv, State


def _goal_env(env, num_envs: int | None, backend: str, options: dict) -> GoalEnv:
    if isinstance(env, GoalEnv):
        return env
    from envs.registry import make_env

    return make_env(env, num_envs=num_envs, backend=backend, **options)


def single_spaces(env: GoalEnv) -> tuple[spaces.Dict, spaces.Box]:
    """(observation space, action space) of one env: unbounded observations, goals in
    float32, actions in [-1, 1] as every task takes them."""
    def box(n):
        return spaces.Box(-np.inf, np.inf, (n,), np.float32)

    obs = spaces.Dict({"observation": box(env.obs_dim), "achieved_goal": box(env.goal_dim),
                       "desired_goal": box(env.goal_dim)})
    return obs, spaces.Box(-1.0, 1.0, (env.action_dim,), np.float32)


def _obs(state: State) -> dict:
    return {"observation": state.obs, "achieved_goal": state.achieved_goal, "desired_goal": state.desired_goal}


class GoalVectorEnv(gymnasium.vector.VectorEnv):
    """`num_envs` envs of a task (a name of `envs.registry` or a batched `GoalEnv`)."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, env: str | GoalEnv = "point", num_envs: int | None = None, *, backend: str = "auto",
                 **options):
        self.env = _goal_env(env, num_envs, backend, options)
        n = self.env.num_envs or num_envs
        if n is None or n < 1:
            raise ValueError(f"GoalVectorEnv: needs num_envs >= 1 (the env fixes none), got {num_envs}")
        if self.env.num_envs is not None and num_envs not in (None, self.env.num_envs):
            raise ValueError(f"GoalVectorEnv: the env is built for {self.env.num_envs} envs, got num_envs={num_envs}")
        self.num_envs = n
        self.single_observation_space, self.single_action_space = single_spaces(self.env)
        self.observation_space = batch_space(self.single_observation_space, n)
        self.action_space = batch_space(self.single_action_space, n)
        auto = AutoResetGoalEnv(self.env)
        self._reset = jax.jit(self.env.reset)
        self._step = jax.jit(auto.step)
        self._reward = jax.jit(self.env.compute_reward)
        self._key = jax.random.PRNGKey(0)
        self._state: State | None = None

    def _keys(self):
        self._key, sub = jax.random.split(self._key)
        return jax.random.split(sub, self.num_envs)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._key = jax.random.PRNGKey(seed)
        self._state = self._reset(self._keys())
        return jax.device_get(_obs(self._state)), {}

    def step(self, actions):
        if self._state is None:
            raise RuntimeError("GoalVectorEnv: call reset() before step()")
        actions = jnp.asarray(np.clip(np.asarray(actions, np.float32), -1.0, 1.0)).reshape(
            self.num_envs, self.env.action_dim)
        before = self._state
        self._state = self._step(before, actions, self._keys())
        s, desired = jax.device_get((self._state, before.desired_goal))
        terminated, truncated = np.asarray(s.terminated, bool), np.asarray(s.truncated, bool)
        info = {"is_success": np.asarray(s.success, bool)}
        done = terminated | truncated
        if done.any():
            final = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(done):
                final[i] = {"observation": s.final_obs[i], "achieved_goal": s.final_achieved_goal[i],
                            "desired_goal": desired[i]}
            info["final_obs"], info["_final_obs"] = final, done
        return _obs(s), np.asarray(s.reward, np.float32), terminated, truncated, info

    def compute_reward(self, achieved_goal, desired_goal, info=None) -> np.ndarray:
        """The task's reward of `achieved_goal` for `desired_goal` ([..., G] each)."""
        return np.asarray(self._reward(jnp.asarray(achieved_goal, jnp.float32), jnp.asarray(desired_goal, jnp.float32)))

    def close_extras(self, **kwargs) -> None:
        self.env.close()


class GoalGymEnv(gymnasium.Env):
    """One env of a pure-JAX task as a `gymnasium.Env` (what `gymnasium.utils.env_checker` and
    single-env code take); the episode ends on success (terminated) or the time limit (truncated)."""

    metadata = {"render_modes": []}

    def __init__(self, env: str | GoalEnv = "point", *, backend: str = "auto", **options):
        self._vec = GoalVectorEnv(env, 1, backend=backend, **options)
        self.observation_space = self._vec.single_observation_space
        self.action_space = self._vec.single_action_space

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, _ = self._vec.reset(seed=seed)
        return {k: v[0] for k, v in obs.items()}, {}

    def step(self, action):
        obs, reward, terminated, truncated, info = self._vec.step(np.asarray(action)[None])
        if terminated[0] or truncated[0]:
            obs = info["final_obs"][0]  # a single env hands back where the episode ended
        else:
            obs = {k: v[0] for k, v in obs.items()}
        return (obs, float(reward[0]), bool(terminated[0]), bool(truncated[0]),
                {"is_success": bool(info["is_success"][0])})

    def compute_reward(self, achieved_goal, desired_goal, info=None):
        return self._vec.compute_reward(achieved_goal, desired_goal, info)

    def close(self):
        self._vec.close()
