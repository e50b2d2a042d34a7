"""Our goal tasks as a Stable-Baselines3 `VecEnv`, for SB3's own agents (the paper's stack).

    from stable_baselines3 import SAC, HerReplayBuffer
    from envs.adapters.sb3 import GoalSB3VecEnv

    venv = GoalSB3VecEnv("reach", num_envs=4)
    model = SAC("MultiInputPolicy", venv, replay_buffer_class=HerReplayBuffer)
    model.learn(10_000)

SB3 takes only its own `VecEnv` (not a gymnasium vector env), so this wraps
`envs.adapters.gymnasium.GoalVectorEnv` in SB3's conventions: `step_wait` returns
(obs, rewards, dones, infos) with one info dict per env, `terminal_observation` and
`TimeLimit.truncated` where an episode ended (the returned observation already starts
the next one), and `is_success`. `env_method("compute_reward", achieved, desired, infos)`
is the task's own batched reward, which is what `HerReplayBuffer` relabels with. Needs
the `baselines` extra (stable-baselines3, torch).
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from envs.adapters.gymnasium import GoalVectorEnv


class GoalSB3VecEnv(VecEnv):
    """`num_envs` envs of a task (a name of `envs.registry`, or a `GoalVectorEnv`) as an SB3 VecEnv."""

    def __init__(self, env: str | GoalVectorEnv = "reach", num_envs: int | None = None, *, backend: str = "auto",
                 **options):
        self.venv = env if isinstance(env, GoalVectorEnv) else GoalVectorEnv(env, num_envs, backend=backend, **options)
        super().__init__(self.venv.num_envs, self.venv.single_observation_space, self.venv.single_action_space)
        self._actions = None

    def reset(self):
        seed = self._seeds[0] if self._seeds and self._seeds[0] is not None else None
        obs, _ = self.venv.reset(seed=seed)
        self._reset_seeds()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        obs, rewards, terminated, truncated, info = self.venv.step(self._actions)
        dones = terminated | truncated
        infos = [{"is_success": bool(info["is_success"][i])} for i in range(self.num_envs)]
        for i in np.flatnonzero(dones):
            infos[i]["terminal_observation"] = info["final_obs"][i]
            infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        return obs, rewards, dones, infos

    def compute_reward(self, achieved_goal, desired_goal, info=None) -> np.ndarray:
        return self.venv.compute_reward(achieved_goal, desired_goal, info)

    def _indices(self, indices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        return [indices] if isinstance(indices, int) else list(indices)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
        """The envs share one batched task: each index gets the one call's result."""
        result = getattr(self, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._indices(indices)]

    def get_attr(self, attr_name: str, indices=None) -> list:
        value = getattr(self.venv, attr_name)
        return [value for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value, indices=None) -> None:
        raise AttributeError(f"GoalSB3VecEnv: the envs share one batched task; {attr_name!r} cannot be set per env")

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._indices(indices)]

    def get_images(self):
        return []  # our tasks do not render

    def close(self) -> None:
        self.venv.close()
