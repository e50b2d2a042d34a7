"""Goal-conditioned tasks behind one interface (`envs.core`), and the registry
that maps task names to them (`envs.registry`). Agents import only `envs.core`.

Importing changes nothing outside the package: `setup()` is the one step a process
takes before JAX starts a backend (entry points call it first; `make_env` calls it too).
"""

from __future__ import annotations

from envs import xla_cpu
from envs.core import AutoResetGoalEnv, GoalEnv, GoalSpec, JaxGoalTask, State, VmapGoalEnv, Wrapper
from envs.registry import TASKS, TaskInfo, make_env, task_info


def setup() -> bool:
    """Set what this process needs before JAX starts a backend: the XLA:CPU flags of
    `envs.xla_cpu`, for the jaxlib releases that need them. Idempotent. After a backend
    has started it can only warn (the flags then reach child processes only). Returns
    whether the flags are in effect."""
    return xla_cpu.apply()


__all__ = ["AutoResetGoalEnv", "GoalEnv", "GoalSpec", "JaxGoalTask", "State", "VmapGoalEnv", "Wrapper", "TASKS",
           "TaskInfo", "make_env", "setup", "task_info"]
