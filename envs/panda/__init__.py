"""Panda Reach and Push: panda-gym v3 semantics (joint control, gripper blocked),
MuJoCo physics on MJX or on C MuJoCo host threads.

`make("reach" | "push", backend=...)` gives the single-env task; `backend` is
"mjx" (inside the jitted step, for accelerators), "mujoco" (C MuJoCo on host
threads behind one batched callback per env step, the env staying pure) or
"auto" ("mujoco" on a CPU JAX backend, "mjx" otherwise). The scene is our own
MJCF (`model`, files under `assets/`). docs/panda-model.md explains the model,
the two backends, the control law, the time stepping and how the servo was
calibrated.
"""

from __future__ import annotations

from envs.panda.model import TASKS, xml_path


def make(task_name: str, **options):
    """The single-env `JaxGoalTask` for "reach" or "push"; options go to its config
    (``backend="mjx" | "mujoco" | "auto"`` picks the physics)."""
    if task_name == "reach":
        from envs.panda.reach import ReachConfig, ReachTask

        return ReachTask(ReachConfig(**options))
    if task_name == "push":
        from envs.panda.push import PushConfig, PushTask

        return PushTask(PushConfig(**options))
    raise ValueError(f"envs.panda: unknown task {task_name!r}; choose one of {', '.join(TASKS)}")


__all__ = ["TASKS", "make", "xml_path"]
