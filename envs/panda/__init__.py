"""Panda Reach and Push (SPEC §3.1): panda-gym v3 semantics, MuJoCo MJX physics.

Importing this package first makes sure the XLA CPU flags MJX needs are in
``XLA_FLAGS`` (see `ensure_xla_flags`): with jaxlib 0.10.2's default CPU
pipeline MJX runs ~50x slower and can deadlock at batch >= 192. The flags only
take effect if no JAX backend has been initialised yet, so import `envs.panda`
(or call `ensure_xla_flags()`) before the first JAX computation; a warning
says so otherwise.

Scene: our own MJCF (`envs.panda.model`, files under ``envs/panda/assets``),
`xml_path("reach" | "push")`.

Control (like panda-gym's joints control): the action in [-1, 1]^7 is
clipped; the joint target is the measured joint angles + 0.05·a (clipped to
the joint range) and is held for one 25 Hz control step (0.04 s) by MuJoCo
position actuators (kp, kv; ``forcerange`` ±[87, 87, 87, 87, 12, 120, 120]
N·m, ``forcelimited``). Gravity acts; the arm's own weight is compensated
through the actuators (``gravcomp`` + ``actuatorgravcomp``), so the servo holds
the arm still at zero action and gravity holding counts against the joints'
force limits (joint ``actuatorfrcrange``), as PyBullet's motors do.

Time stepping: ``implicitfast`` integrator, timestep 0.008 s × 5 substeps per
control step (panda-gym: 0.002 s × 20). implicitfast treats the servo damping
implicitly, so the same gains are stable in every arm configuration (the
joint-1 inertia varies ~9x over the workspace); with explicit Euler at
0.004-0.005 s the arm kept oscillating ~1e-2 rad/step at zero action in folded
poses, with implicitfast it stays still (< 1e-6 rad/step). Contacts use
MuJoCo's default soft-contact parameters (solref 0.02 = 2.5 timesteps).

Servo calibration: PyBullet's POSITION_CONTROL motor is a velocity constraint
solved each 0.002 s substep with target velocity 0.1·(q* − q)/0.002, i.e. the
error shrinks by 10 % per substep: an unsaturated joint covers
(1 − 0.9^20)·0.05 ≈ 0.044 rad in one agent step under a held +1, whatever its
inertia. We give every joint the same second-order response: kp_i = W² I_i,
kv_i = 2ζW I_i, with I_i the joint's neutral-pose inertia (armature included,
`model.neutral_inertia`) and ζ = 1 (critically damped: no overshoot at rest).
W was chosen by sweeping it in C MuJoCo and MJX and measuring the joint travel
per agent step under a held +1 action from the neutral pose, one joint at a
time: W = 80 rad/s gives 0.032-0.038 rad on the first step and 0.040-0.047
rad/step from the third step on (joints 1-4 are force-limited at the start of
each step, as in PyBullet), against PyBullet's ≈ 0.044. Armature (0.3 kg·m² on
joints 1-4, 0.1 on 5-7, roughly the Panda's reflected rotor inertia) narrows
the inertia range the fixed gains must cover. The joint-limit constraints use
solreflimit 0.016 s (two timesteps) so that a joint driven at full speed into
its limit overshoots it by < 0.02 rad.
"""

from __future__ import annotations

import os
import warnings

XLA_CPU_FLAGS = (
    "--xla_cpu_use_fusion_emitters=false",
    "--xla_cpu_enable_concurrency_optimized_scheduler=false",
)


def ensure_xla_flags() -> bool:
    """Appends `XLA_CPU_FLAGS` to ``os.environ["XLA_FLAGS"]`` (each at most once).

    Returns True if they will take effect, i.e. no JAX backend was initialised
    before; warns and returns False otherwise (the flags are still added, for
    child processes)."""
    current = os.environ.get("XLA_FLAGS", "")
    missing = [f for f in XLA_CPU_FLAGS if f.split("=")[0] not in current]
    if missing:
        os.environ["XLA_FLAGS"] = " ".join([current, *missing]).strip()
    try:
        from jax._src import xla_bridge

        initialised = bool(getattr(xla_bridge, "_backends", {}))
    except Exception:  # pragma: no cover - private API moved
        initialised = False
    if missing and initialised:
        warnings.warn(
            "envs.panda: a JAX backend was initialised before the MJX XLA CPU flags "
            f"{' '.join(missing)} were set; MJX on CPU will be very slow. Import envs.panda "
            "(or set XLA_FLAGS) before the first JAX computation.",
            RuntimeWarning,
            stacklevel=2,
        )
        return False
    return True


ensure_xla_flags()

from envs.panda.model import TASKS, xml_path  # noqa: E402


def make(task_name: str, **options):
    """The single-env `JaxGoalTask` for "reach" or "push"; options go to its config."""
    if task_name == "reach":
        from envs.panda.reach import ReachConfig, ReachTask

        return ReachTask(ReachConfig(**options))
    if task_name == "push":
        from envs.panda.push import PushConfig, PushTask

        return PushTask(PushConfig(**options))
    raise ValueError(f"envs.panda: unknown task {task_name!r}; choose one of {', '.join(TASKS)}")


__all__ = ["TASKS", "XLA_CPU_FLAGS", "ensure_xla_flags", "make", "xml_path"]
