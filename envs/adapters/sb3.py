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
the next one), `is_success`, and the `episode` info SB3's `Monitor` / `VecMonitor` adds at
each episode end, `{"r": return, "l": length, "t": seconds since the VecEnv was made}`,
so `rollout/ep_rew_mean` is logged and `evaluate_policy` counts whole episodes without
warning (`env_is_wrapped(Monitor)` answers True: a `VecMonitor` on top would overwrite
ours, as SB3 warns). `env_method("compute_reward", achieved, desired, infos)` is the
task's own batched reward, which is what `HerReplayBuffer` relabels with.

`GoalSB3VecEnv` needs the `baselines` extra (stable-baselines3, torch); without it this
module still imports, and `EpisodeStats` / `sb3_step`, the info logic of `step_wait`,
run on NumPy alone.
"""

from __future__ import annotations

import time

import numpy as np


class EpisodeStats:
    """What SB3's `VecMonitor` counts: each env's running return and length, and the
    `episode` info `{"r", "l", "t"}` of an episode as it ends."""

    def __init__(self, num_envs: int):
        self.num_envs = num_envs
        self.t_start = time.time()
        self.reset()

    def reset(self) -> None:
        self.returns = np.zeros(self.num_envs, np.float64)
        self.lengths = np.zeros(self.num_envs, np.int64)

    def update(self, rewards: np.ndarray, dones: np.ndarray) -> dict[int, dict]:
        """Counts one step of every env; the `episode` info of each env whose episode ended on it."""
        self.returns += rewards
        self.lengths += 1
        t = round(time.time() - self.t_start, 6)
        ended = {}
        for i in np.flatnonzero(dones):
            ended[int(i)] = {"r": round(float(self.returns[i]), 6), "l": int(self.lengths[i]), "t": t}
            self.returns[i], self.lengths[i] = 0.0, 0
        return ended

    def __len__(self) -> int:
        return self.num_envs


def sb3_step(step: tuple, stats: EpisodeStats) -> tuple:
    """`GoalVectorEnv.step`'s (obs, reward, terminated, truncated, info) in SB3's
    (obs, rewards, dones, infos), with the `episode` info of every episode that ended."""
    obs, rewards, terminated, truncated, info = step
    dones = terminated | truncated
    infos = [{"is_success": bool(info["is_success"][i])} for i in range(len(dones))]
    for i, episode in stats.update(rewards, dones).items():
        infos[i]["terminal_observation"] = info["final_obs"][i]
        infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        infos[i]["episode"] = episode
    return obs, rewards, dones, infos


try:
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv
except ImportError as err:  # the helpers above still work; the VecEnv says what it needs
    _sb3_missing = err

    def __getattr__(name):
        if name == "GoalSB3VecEnv":
            raise ImportError(f"envs.adapters.sb3: GoalSB3VecEnv needs stable-baselines3 (the `baselines` extra): "
                              f"{_sb3_missing}") from _sb3_missing
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
else:
    from envs.adapters.gymnasium import GoalVectorEnv

    class GoalSB3VecEnv(VecEnv):
        """`num_envs` envs of a task (a name of `envs.registry`, or a `GoalVectorEnv`) as an SB3 VecEnv."""

        def __init__(self, env: str | GoalVectorEnv = "reach", num_envs: int | None = None, *,
                     backend: str = "auto", **options):
            self.venv = env if isinstance(env, GoalVectorEnv) else GoalVectorEnv(env, num_envs, backend=backend,
                                                                                 owner=type(self).__name__, **options)
            self.venv.owner = type(self).__name__  # the errors of its steps and rewards name this class
            super().__init__(self.venv.num_envs, self.venv.single_observation_space, self.venv.single_action_space)
            self._actions = None
            self.stats = EpisodeStats(self.venv.num_envs)

        def reset(self):
            seed = self._seeds[0] if self._seeds and self._seeds[0] is not None else None
            obs, _ = self.venv.reset(seed=seed)
            self._reset_seeds()
            self.reset_infos = [{} for _ in range(self.num_envs)]
            self.stats.reset()
            return obs

        def step_async(self, actions: np.ndarray) -> None:
            self._actions = actions

        def step_wait(self):
            return sb3_step(self.venv.step(self._actions), self.stats)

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
            """True for SB3's `Monitor` only: `step_wait` adds its `episode` info itself."""
            from stable_baselines3.common.monitor import Monitor

            return [wrapper_class is Monitor for _ in self._indices(indices)]

        def get_images(self):
            return []  # our tasks do not render

        def close(self) -> None:
            self.venv.close()
