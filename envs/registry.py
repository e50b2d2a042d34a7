"""Task names -> how to build them and what they are, at the edge of the env layer.

Each `TaskInfo` declares what callers need before an env exists (which preset
table applies, whether the simulators run in a host pool, whether the batch is fixed
when the env is built); the env itself declares the same capabilities as attributes
(`envs.core.GoalEnv`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from envs.core import BACKENDS, GoalEnv, VmapGoalEnv
from envs.core import check_backend as check_one_of


@dataclasses.dataclass(frozen=True)
class TaskInfo:
    name: str
    family: str  # "point", "panda" or "vvc": the preset table that applies
    build: Callable[..., GoalEnv]  # (num_envs, num_seeds, backend, **options) -> env
    summary: str
    physics_backends: tuple[str, ...] = ("auto",)  # what `backend` may be
    host_pool: bool = False  # simulated in host worker processes (see GoalEnv.host_pool)
    fixed_batch: bool = False  # the env is built for one batch size, `num_envs`, of `num_seeds` seeds
    # The final evaluation's default size (episodes, achievable goals whose adjacent grids are
    # rolled out): the paper's where the env is JAX, what a host simulator finishes in minutes else.
    eval_size: tuple[int, int] = (1000, 100)


def _point(num_envs, num_seeds, backend, sparse=False, **options):
    from envs.point import PointConfig, PointTask

    return VmapGoalEnv(PointTask(PointConfig(**({"reward_type": "sparse"} if sparse else {}), **options)))


def _panda(name):
    def build(num_envs, num_seeds, backend, **options):
        from envs.panda import make

        return VmapGoalEnv(make(name, backend=backend, **options))

    return build


def _vvc(num_envs, num_seeds, backend, **options):
    from envs.vvc.env import VVCConfig, VVCEnv

    return VVCEnv(VVCConfig(**({} if num_envs is None else {"num_envs": num_envs}), **options), num_seeds=num_seeds)


TASKS: dict[str, TaskInfo] = {
    t.name: t
    for t in (
        TaskInfo("point", "point", _point, "a 2-D point mass reaching a goal, dense reward (pure JAX)"),
        TaskInfo("point_sparse", "point", lambda n, s, b, **o: _point(n, s, b, sparse=True, **o),
                 "the same with the sparse reward −1[d > δ]"),
        TaskInfo("reach", "panda", _panda("reach"), "Franka Panda Reach, panda-gym v3 semantics",
                 physics_backends=BACKENDS),
        TaskInfo("push", "panda", _panda("push"), "Franka Panda Push of a 4 cm cube", physics_backends=BACKENDS),
        TaskInfo("vvc", "vvc", _vvc, "F-16 velocity-vector control on JSBSim, in a pool of worker processes",
                 host_pool=True, fixed_batch=True, eval_size=(100, 2)),
    )
}


def task_info(name: str) -> TaskInfo:
    if name not in TASKS:
        raise ValueError(f"task: unknown task {name!r}; choose one of {', '.join(TASKS)}")
    return TASKS[name]


def check_backend(name: str, backend: str) -> None:
    info = task_info(name)
    if backend not in info.physics_backends:
        if info.physics_backends == ("auto",):
            raise ValueError(f"backend: only the Panda tasks (reach, push) have a physics backend, not {name!r}")
        check_one_of(name, backend, info.physics_backends)


def make_env(name: str, *, backend: str = "auto", num_envs: int | None = None, num_seeds: int = 1,
             **options) -> GoalEnv:
    """The batched env of a task. `num_envs` (per seed) and `num_seeds` (the seeds a vmap steps at
    once) are used where the task fixes its batch when built (`TaskInfo.fixed_batch`: a pool of
    `num_envs` × `num_seeds` host simulators); other options go to the task's config. It takes
    `envs.setup()`'s step first, where the caller did not, so the flags an env needs are set
    while no JAX backend has started (after one has, only a warning says so)."""
    from envs import xla_cpu

    xla_cpu.apply()
    info = task_info(name)
    check_backend(name, backend)
    if info.fixed_batch:
        return info.build(num_envs, num_seeds, backend, **options)
    return info.build(None, None, backend, **options)
