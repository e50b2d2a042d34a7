"""`point`: a point mass that must reach a goal. Pure JAX, fast; the CI workhorse.

The mass lives in the box [-1, 1]^D (D = 2 or 3). The action is a velocity
command in [-1, 1]^D scaled to at most `max_speed` per step (bounded velocity);
the velocity itself is part of the observation: obs = [position, velocity].
Goals are uniform in the box; success is ‖achieved − desired‖ < δ. Like
panda-gym v3, success terminates the episode and the time limit truncates it.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from envs.core import DistanceGoalTask, GoalSpec, State, check_distance_task_config, make_state


@dataclasses.dataclass(frozen=True)
class PointConfig:
    dim: int = 2
    reward_type: str = "dense"  # "dense": −d ; "sparse": −1[d > δ]
    distance_threshold: float = 0.05
    max_speed: float = 0.1  # per step, per dimension
    max_episode_steps: int = 50

    def __post_init__(self):
        if self.dim not in (2, 3):
            raise ValueError(f"point: dim must be 2 or 3, got {self.dim}")
        check_distance_task_config("point", self)
        if self.max_speed <= 0:
            raise ValueError(f"point: max_speed must be > 0, got {self.max_speed}")


class PointTask(DistanceGoalTask):
    def __init__(self, config: PointConfig = PointConfig()):
        self.config = config
        d = config.dim
        self.obs_dim = 2 * d
        self.goal_dim = d
        self.action_dim = d
        self.max_episode_steps = config.max_episode_steps
        self.terminate_on_success = True
        delta = config.distance_threshold
        self.spec = GoalSpec(
            goal_low=(-1.0,) * d,
            goal_high=(1.0,) * d,
            distance_threshold=(delta,) * d,
            msr_epsilon=(delta,) * d,  # ε' = δ, as the paper's Reach/Push
            grid_dims=(0, 1),
        )

    def reset_one(self, key: jax.Array) -> State:
        k_pos, k_goal = jax.random.split(key)
        d = self.config.dim
        pos = jax.random.uniform(k_pos, (d,), minval=-1.0, maxval=1.0)
        goal = self.sample_goal(k_goal)
        obs = jnp.concatenate([pos, jnp.zeros(d)])
        success = self.is_success(pos, goal)
        return make_state(obs, pos, goal, 0.0, False, success, 0, sim=pos)

    def step_one(self, state: State, action: jax.Array) -> State:
        vel = jnp.clip(action, -1.0, 1.0) * self.config.max_speed
        pos = jnp.clip(state.sim + vel, -1.0, 1.0)
        vel = pos - state.sim  # the walls stop the mass
        obs = jnp.concatenate([pos, vel])
        reward = self.compute_reward(pos, state.desired_goal)
        success = self.is_success(pos, state.desired_goal)
        return make_state(obs, pos, state.desired_goal, reward, success, success, state.step_count + 1, sim=pos)
