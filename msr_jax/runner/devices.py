"""The devices a run lays itself out on, and what names them.

- `seed_mesh` / `on_mesh`: the seeds split over devices (independent, nothing communicated).
- `data_mesh` / `data_shardings`: one seed's envs split over devices (data parallel).
- `on_one_device`: a tree gathered onto this process's first device (for the evaluation).
- `TraceCounter`: counts the traces, i.e. the compilations, of a function.
- `device_tag` / `machine_info`: a file-name-safe name of the accelerator, and what
  summary.json and the benchmarks record about the machine.
- `shape_for` / `DEVICE_DEFAULTS`: the run's defaults that depend on the machine, by shape
  ("cpu" or "accelerator"); the fast preset's algorithm sizes per shape are `msr_jax.presets`'.
  docs/devices.md tabulates both (tests/test_device_defaults.py reads the table).

Light on purpose: the benchmarks and `msr_jax.experiment` import it without the run loop.
"""

from __future__ import annotations

import dataclasses
import math
import os
import platform
import re

import jax
import numpy as np

from msr_jax.agents.common import seed_map
from msr_jax.runner import distributed

SHAPES = ("auto", "cpu", "accelerator")


@dataclasses.dataclass(frozen=True)
class DeviceDefaults:
    """The run's choices that follow the machine's shape (beside the fast preset's sizes)."""

    panda_backend: str  # physics of reach/push where --backend is auto
    worst_case_steps: int  # the final evaluation's worst-case search (0: off)
    eval_batch: int  # episodes per compiled evaluation rollout
    eval_compile: str  # "with-chunk", "after-lower" or "after-chunk": when the evaluation's programs compile


# On a CPU, C MuJoCo steps the arm several times faster than MJX and compiles in seconds, the
# search's compilation would double a small evaluation, and 1024 episodes fill the cores; an
# accelerator runs thousands of MJX envs at once and the search costs seconds there. A CPU
# trains on the cores that compile, so the evaluation compiles beside the chunk; an accelerator
# trains while the host compiles it. On one H100 the two orders tie on Reach's cold runs (PPO
# 54.5 / 53.9 s and 70.7 / 73.1 s, HER 73.8 / 69.2 s beside / after; default_runs-reach-nvidia-
# h100-80gb-hbm3-eval-noautotune*.json): beside, the chunk's compilation takes 10-16 s longer;
# after, the first chunks run at about half speed and the evaluation waits 8-14 s, a cost that
# does not grow with the run.
DEVICE_DEFAULTS = {
    "cpu": DeviceDefaults(panda_backend="mujoco", worst_case_steps=0, eval_batch=1024, eval_compile="with-chunk"),
    "accelerator": DeviceDefaults(panda_backend="mjx", worst_case_steps=20, eval_batch=4096,
                                  eval_compile="after-chunk"),
}


def shape_for(shape: str = "auto", platform: str | None = None) -> str:
    """"cpu" or "accelerator": `shape`, or for "auto" the kind of JAX's backend `platform`
    (default: the running one)."""
    if shape not in SHAPES:
        raise ValueError(f"shape: must be one of {', '.join(SHAPES)}, got {shape!r}")
    if shape != "auto":
        return shape
    return "cpu" if (platform or jax.default_backend()) == "cpu" else "accelerator"


def device_defaults(shape: str = "auto") -> DeviceDefaults:
    """The defaults of `shape` ("auto": this machine's)."""
    return DEVICE_DEFAULTS[shape_for(shape)]


def machine_info() -> dict:
    from msr_jax import __version__

    return {
        "msr_jax": __version__,
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [f"{d} ({d.device_kind})" for d in jax.devices()],
    }


def device_tag() -> str:
    """A file-name-safe name of this machine's accelerator (or CPU core count)."""
    kind = jax.devices()[0].device_kind if jax.default_backend() != "cpu" else f"cpu-{os.cpu_count()}core"
    return re.sub(r"[^A-Za-z0-9]+", "-", kind).strip("-").lower()


def _usable_devices(devices: str = "all") -> list:
    """The devices (of every process) a run may use: all of them, or the first `devices`."""
    check_devices(devices)
    every = jax.devices()
    return every if devices == "all" else every[: int(devices)]


def check_devices(devices: str) -> None:
    """One-line ValueError for a --devices count this machine does not have (before compiling)."""
    every = jax.devices()
    if devices != "all" and int(devices) > len(every):
        raise ValueError(f"--devices {devices}: this machine has {len(every)} {jax.default_backend()} device(s)")


def fewer_than_asked(devices: str, used: int, num_seeds: int, num_envs: int) -> str | None:
    """The line a run says when it lays itself out on fewer devices than --devices gave; None if it uses them all."""
    if devices == "all" or used >= int(devices):
        return None
    return (f"--devices {devices}: running on {used} of them, the most that divide the {num_seeds} seed(s) evenly "
            f"(or, for one seed, its {num_envs} envs)")


def seed_mesh(num_seeds: int, devices: str = "all"):
    """A 1-D mesh ("seed") of the devices the seeds are split over, or None for one device:
    the most devices (of `devices`, "all" or a count; of every process) that divide the seeds evenly."""
    from jax.sharding import Mesh

    usable = _usable_devices(devices)
    n = math.gcd(len(usable), num_seeds)
    return Mesh(np.array(usable[:n]), ("seed",)) if n > 1 else None


def on_mesh(fn, mesh):
    """`fn` (over a leading seed axis) with its seeds split over `mesh`: each device runs `fn`
    on its own seeds, the very program one device runs on that many, and nothing is
    communicated (seeds are independent)."""
    if mesh is None:
        return fn
    from jax.sharding import PartitionSpec

    # check_vma off: the agents' lax.cond branches mix per-seed values with constants, which is
    # fine when nothing is shared across devices.
    return jax.shard_map(fn, mesh=mesh, in_specs=PartitionSpec("seed"), out_specs=PartitionSpec("seed"),
                         check_vma=False)


def data_mesh(num_envs: int, devices: str = "all"):
    """A 1-D mesh ("data") of the devices (of every process) one seed's `num_envs` envs are
    split over (data parallel: the same program, its env-batched arrays laid out over the
    devices, the rest replicated, XLA adding the reductions), or None: the most devices (of
    `devices`) that divide the envs evenly. With several processes, every one must hold some."""
    from jax.sharding import Mesh

    usable = _usable_devices(devices)
    d = max(k for k in range(1, len(usable) + 1) if num_envs % k == 0)
    if len({dev.process_index for dev in usable[:d]}) < jax.process_count():
        raise ValueError(f"--algo.num-envs: {num_envs} envs split over {d} of the {len(usable)} devices, leaving "
                         "a process without any; give a multiple of the device count")
    return Mesh(np.array(usable[:d]), ("data",)) if d > 1 else None


def data_shardings(agent, state, mesh):
    """Shardings of a (seed-batched) TrainState over `mesh`'s "data" axis: each leaf split on
    its env axis (`agent.env_axes`), or replicated."""
    from jax.sharding import NamedSharding, PartitionSpec

    def one(axis, _):
        return NamedSharding(mesh, PartitionSpec() if axis is None else PartitionSpec(*[None] * (axis + 1), "data"))

    return jax.tree.map(one, agent.env_axes(state), state, is_leaf=lambda a: a is None)


def on_one_device(tree):
    """`tree` gathered onto this process's first device: the evaluation is compiled for one
    (every process evaluates the same; with several processes, a collective)."""
    return jax.device_put(distributed.gathered(tree), jax.local_devices()[0])


class TraceCounter:
    """Wraps a function so each trace (i.e. each compilation) is counted."""

    def __init__(self, fn):
        self.fn = fn
        self.traces = 0

    def __call__(self, *args):
        self.traces += 1
        return self.fn(*args)


__all__ = ["TraceCounter", "check_devices", "data_mesh", "data_shardings", "device_tag", "fewer_than_asked",
           "machine_info", "on_mesh", "on_one_device", "seed_mesh"]


def programs(agent, env, cfg, init_args):
    """(init, the chunk's TraceCounter, its jit, the train state's shapes, notes to say): the seeds
    laid out over a mesh of devices, or one seed's envs split over them (data parallel), or one
    device. A host-simulated env's calls are split where the agent was built
    (`msr_jax.experiment.make_agent`)."""
    mesh = seed_mesh(cfg.num_seeds, "1" if env.host_pool else cfg.devices)  # a pool's seeds: one callback
    data = None if mesh is not None or agent.env_axes is None else (
        agent.host_mesh if env.host_pool else data_mesh(agent.num_envs, cfg.devices))
    used = mesh.size if mesh is not None else data.size if data is not None else 1
    notes = [n for n in [fewer_than_asked(cfg.devices, used, cfg.num_seeds, agent.num_envs)] if n is not None]
    chunk_fn = TraceCounter(on_mesh(seed_map(agent.train_chunk), mesh))
    init_fn = on_mesh(seed_map(agent.init), mesh)
    abstract = jax.eval_shape(init_fn, *init_args)
    if data is None:
        return jax.jit(init_fn), chunk_fn, jax.jit(chunk_fn, donate_argnums=0), abstract, notes
    from jax.sharding import NamedSharding, PartitionSpec

    notes.append(f"data parallel: each seed's {agent.num_envs} envs split over {data.size} devices")
    shard = data_shardings(agent, abstract, data)
    chunk_jit = jax.jit(chunk_fn, donate_argnums=0, in_shardings=(shard,),
                        out_shardings=(shard, NamedSharding(data, PartitionSpec())))
    return jax.jit(init_fn, out_shardings=shard), chunk_fn, chunk_jit, abstract, notes
