"""Goal-conditioned tasks behind one interface (`envs.core`), and the registry
that maps task names to them. Agents import only `envs.core`."""

from __future__ import annotations

from envs import xla_cpu

xla_cpu.apply()  # before any jax backend starts

from envs.core import AutoResetGoalEnv, GoalEnv, GoalSpec, JaxGoalTask, State, VmapGoalEnv  # noqa: E402

TASKS = ("point", "point_sparse", "reach", "push", "vvc")


def make_env(name: str, **options) -> GoalEnv:
    """The batched env for a task name. Options go to the task's config.

    ``backend`` (physics) is a Panda option; every task accepts ``"auto"``, so
    callers can pass it through without knowing the task."""
    if name not in ("reach", "push") and options.pop("backend", "auto") != "auto":
        raise ValueError(f"backend: only the Panda tasks (reach, push) have a physics backend, not {name!r}")
    if name in ("point", "point_sparse"):
        from envs.point import PointConfig, PointTask

        if name == "point_sparse":
            options = {"reward_type": "sparse", **options}
        return VmapGoalEnv(PointTask(PointConfig(**options)))
    if name in ("reach", "push"):
        from envs.panda import make as make_panda

        return VmapGoalEnv(make_panda(name, **options))
    if name == "vvc":
        from envs.vvc.pool import VVCConfig, VVCEnv

        return VVCEnv(VVCConfig(**options))
    raise ValueError(f"unknown task {name!r}; choose one of {', '.join(TASKS)}")


__all__ = ["AutoResetGoalEnv", "GoalEnv", "GoalSpec", "JaxGoalTask", "State", "VmapGoalEnv", "TASKS", "make_env"]
