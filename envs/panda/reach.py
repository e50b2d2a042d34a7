"""`reach`: move the Panda's grasp point to a goal (panda-gym v3 PandaReach, joints control).

Observation [ee_pos, ee_linvel] (6, world frame); achieved goal = ee_pos.
Paper defaults: goal x, y ~ U[−0.25, 0.25], z ~ U[0, 0.5] (``goal_range`` 0.5),
dense reward −d, success d < 0.01, 50 steps, success terminates.
`ReachConfig.panda_gym()` gives panda-gym's own defaults (goal_range 0.3,
δ 0.05, sparse). Physics and control: see `envs.panda`.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp

from envs.core import DistanceGoalTask, GoalSpec, State, make_state
from envs.panda.sim import PandaGradient, PandaSim, PandaTaskConfig


@dataclasses.dataclass(frozen=True)
class ReachConfig(PandaTaskConfig):
    """goal x, y ~ U[−r/2, r/2], z ~ U[0, r] with r = ``goal_range``; dense reward, δ 0.01."""

    task_name: ClassVar[str] = "reach"

    @classmethod
    def panda_gym(cls, **overrides) -> ReachConfig:
        """panda-gym v3's PandaReach defaults."""
        return cls(**{"goal_range": 0.3, "distance_threshold": 0.05, "reward_type": "sparse", **overrides})


class ReachTask(PandaGradient, DistanceGoalTask):
    def __init__(self, config: ReachConfig = ReachConfig()):
        self.config = config
        self.sim = PandaSim("reach", backend=config.backend, threads=config.mujoco_threads,
                            table_contacts=config.table_contacts)
        self.physics = self.sim.backend
        self.obs_dim = 6
        self.goal_dim = 3
        self.action_dim = 7
        self.max_episode_steps = config.max_episode_steps
        self.terminate_on_success = True
        r, delta = config.goal_range, config.distance_threshold
        self.spec = GoalSpec(
            goal_low=(-r / 2, -r / 2, 0.0),
            goal_high=(r / 2, r / 2, r),
            distance_threshold=(delta,) * 3,
            msr_epsilon=(delta,) * 3,
            grid_dims=(0, 1),
        )

    def reset_one(self, key: jax.Array) -> State:
        goal = self.sample_goal(key)
        ee = self.sim.ee_pos0
        obs = jnp.concatenate([ee, jnp.zeros(3, jnp.float32)])
        sim = self.sim.initial_sim(self.sim.qpos0)
        return make_state(obs, ee, goal, 0.0, False, self.is_success(ee, goal), 0, sim=sim)

    def step_one(self, state: State, action: jax.Array) -> State:
        sim, d = self.sim.control_step(state.sim, action)
        ee = d.ee_pos
        obs = jnp.concatenate([ee, d.ee_linvel]).astype(jnp.float32)
        reward = self.compute_reward(ee, state.desired_goal)
        success = self.is_success(ee, state.desired_goal)
        return make_state(obs, ee, state.desired_goal, reward, success, success, state.step_count + 1, sim=sim)
