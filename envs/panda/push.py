"""`push`: push a 4 cm, 1 kg cube to a goal on the table (panda-gym v3 PandaPush, joints control).

Observation [ee_pos, ee_linvel, obj_pos, obj_euler_xyz, obj_linvel, obj_angvel]
(18, world frame; Euler angles as PyBullet's getEulerFromQuaternion: roll,
pitch, yaw with R = Rz(yaw) Ry(pitch) Rx(roll)); achieved goal = cube position.
Paper defaults: cube starts at (0, 0, 0.02) (``obj_xy_range`` 0), goal
x, y ~ U[−0.25, 0.25] (``goal_range`` 0.5), z = 0.02; sparse reward
−1[d > 0.05], success d < 0.05, 50 steps, success terminates.
`PushConfig.panda_gym()` gives panda-gym's own defaults (goal and cube xy
ranges 0.3). Physics and control: see `envs.panda`.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp

from envs.core import DistanceGoalTask, GoalSpec, State, make_state
from envs.panda.kinematics import quat_rotate
from envs.panda.model import CUBE_HALF, CUBE_START
from envs.panda.sim import PandaGradient, PandaSim, PandaTaskConfig


@dataclasses.dataclass(frozen=True)
class PushConfig(PandaTaskConfig):
    """goal x, y ~ U[−r/2, r/2] with r = ``goal_range``, z = 0.02; sparse reward, δ 0.05."""

    distance_threshold: float = 0.05
    reward_type: str = "sparse"
    obj_xy_range: float = 0.0  # cube start x, y ~ U[−r/2, r/2] (0: fixed at (0, 0))
    task_name: ClassVar[str] = "push"

    def __post_init__(self):
        super().__post_init__()
        if not 0 <= self.obj_xy_range <= 0.5:
            raise ValueError(f"push: obj_xy_range must be in [0, 0.5] (the table), got {self.obj_xy_range}")

    @classmethod
    def panda_gym(cls, **overrides) -> PushConfig:
        """panda-gym v3's PandaPush defaults."""
        return cls(**{"goal_range": 0.3, "obj_xy_range": 0.3, "distance_threshold": 0.05, "reward_type": "sparse",
                      **overrides})


def quat_to_euler_xyz(q):
    """(w, x, y, z) -> (roll, pitch, yaw), PyBullet's getEulerFromQuaternion convention."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return jnp.stack([roll, pitch, yaw], axis=-1)


class PushTask(PandaGradient, DistanceGoalTask):
    def __init__(self, config: PushConfig = PushConfig()):
        self.config = config
        self.sim = PandaSim("push", backend=config.backend, threads=config.mujoco_threads,
                            table_contacts=config.table_contacts)
        self.physics = self.sim.backend
        self.obs_dim = 18
        self.goal_dim = 3
        self.action_dim = 7
        self.max_episode_steps = config.max_episode_steps
        self.terminate_on_success = True
        r, delta, z = config.goal_range, config.distance_threshold, CUBE_HALF
        self.spec = GoalSpec(
            goal_low=(-r / 2, -r / 2, z),
            goal_high=(r / 2, r / 2, z),
            distance_threshold=(delta,) * 3,
            # ε' = δ on x and y; the task fixes the goal's z (the cube rests on the table), so MSR
            # does not perturb it, as the adjacent grid does not.
            msr_epsilon=(delta, delta, 0.0),
            grid_dims=(0, 1),
        )
        self._obj_qpos = 7  # freejoint after the 7 arm joints: pos (3), quat (4)
        self._obj_dof = 7  # linear velocity (world, 3), angular velocity (body frame, 3)

    def sample_object(self, key: jax.Array) -> jax.Array:
        h = self.config.obj_xy_range / 2
        xy = jax.random.uniform(key, (2,), minval=-h, maxval=h) + jnp.asarray(CUBE_START[:2], jnp.float32)
        return jnp.concatenate([xy, jnp.asarray(CUBE_START[2:], jnp.float32)])

    def _observe(self, ee_pos, ee_vel, qpos, qvel):
        i, j = self._obj_qpos, self._obj_dof
        obj_pos, obj_quat = qpos[i : i + 3], qpos[i + 3 : i + 7]
        obj_linvel = qvel[j : j + 3]
        obj_angvel = quat_rotate(obj_quat, qvel[j + 3 : j + 6])  # body -> world frame
        obs = jnp.concatenate([ee_pos, ee_vel, obj_pos, quat_to_euler_xyz(obj_quat), obj_linvel, obj_angvel])
        return obs.astype(jnp.float32), obj_pos

    def reset_one(self, key: jax.Array) -> State:
        k_goal, k_obj = jax.random.split(key)
        goal = self.sample_goal(k_goal)
        obj = self.sample_object(k_obj)
        qpos = self.sim.qpos0.at[self._obj_qpos : self._obj_qpos + 3].set(obj)
        qpos = qpos.at[self._obj_qpos + 3 : self._obj_qpos + 7].set(jnp.array([1.0, 0.0, 0.0, 0.0]))
        sim = self.sim.initial_sim(qpos)
        obs, obj_pos = self._observe(self.sim.ee_pos0, jnp.zeros(3, jnp.float32), qpos, sim["qvel"])
        return make_state(obs, obj_pos, goal, 0.0, False, self.is_success(obj_pos, goal), 0, sim=sim)

    def step_one(self, state: State, action: jax.Array) -> State:
        sim, d = self.sim.control_step(state.sim, action)
        obs, obj_pos = self._observe(d.ee_pos, d.ee_linvel, d.qpos, d.qvel)
        reward = self.compute_reward(obj_pos, state.desired_goal)
        success = self.is_success(obj_pos, state.desired_goal)
        return make_state(obs, obj_pos, state.desired_goal, reward, success, success, state.step_count + 1, sim=sim)
