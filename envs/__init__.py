"""Goal-conditioned tasks behind one interface (`envs.core`), and the registry
that maps task names to them (`envs.registry`). Agents import only `envs.core`."""

from __future__ import annotations

from envs import xla_cpu

xla_cpu.apply()  # before any jax backend starts

from envs.core import AutoResetGoalEnv, GoalEnv, GoalSpec, JaxGoalTask, State, VmapGoalEnv, Wrapper  # noqa: E402
from envs.registry import TASKS, TaskInfo, make_env, task_info  # noqa: E402

__all__ = ["AutoResetGoalEnv", "GoalEnv", "GoalSpec", "JaxGoalTask", "State", "VmapGoalEnv", "Wrapper", "TASKS",
           "TaskInfo", "make_env", "task_info"]
