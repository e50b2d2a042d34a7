"""Panda Reach and Push (SPEC §3.1): panda-gym v3 semantics, MuJoCo physics on
MJX or C MuJoCo.

Importing this package makes sure the XLA CPU flags MJX needs are in
``XLA_FLAGS`` (`ensure_xla_flags`, on top of `envs.xla_cpu`, which
``envs/__init__`` applies): with jaxlib 0.10.2's default CPU
pipeline MJX runs ~50x slower and can deadlock at batch >= 192. The flags only
take effect if no JAX backend has been initialised yet, so import `envs.panda`
(or call `ensure_xla_flags()`) before the first JAX computation; a warning
says so otherwise.

Scene: our own MJCF (`envs.panda.model`, files under ``envs/panda/assets``),
`xml_path("reach" | "push")`.

Physics backends (``backend`` in `ReachConfig` / `PushConfig`, ``make_env("reach",
backend=...)``, ``train.py --backend``): the same MJCF, state and task logic
(observations, rewards, goals, terminations, the control law below) in JAX;
only the physics steps differ.

* ``"mjx"``: `mujoco.mjx` inside the jitted step; for accelerators (thousands
  of envs per device).
* ``"mujoco"``: C MuJoCo on host threads (`envs.panda.host`): ONE
  `jax.pure_callback` per env step for the whole batch (under `jax.vmap` over
  envs and seeds alike), which loads the float32 JAX states into a
  `mujoco.batch.Batch`, runs the 5 substeps with the joint targets held, and
  returns the new states and the kinematics the tasks read. The env stays pure
  (works in jit and `lax.scan`, checkpoints, vmaps) and deterministic at any
  thread count (``mujoco_threads``, 0 = one per CPU). On a 2-core CPU it steps
  1.8-3.6x (Reach) and 2.9-11x (Push) as many envs per second as MJX over
  batches 1-1024, at 0.34-1.1x the rate of bare `mujoco.rollout` physics, and
  compiles in 1-4 s instead of 17-47 s
  (benchmarks/results/throughput-{reach,push}-cpu-2core.json). A host callback
  costs ~0.25 ms there, which dominates at batch 1.
* ``"auto"`` (default): ``"mujoco"`` if `jax.default_backend()` is "cpu", else
  ``"mjx"``; resolved when the env is built (`model.resolve_backend`).

The two agree to float32 rounding on the arm (ee trajectories within ~1e-6 m
over an episode of random actions) and on an untouched cube once it has settled
(MJX lets the cube, which starts exactly on the table, sink 0.33 mm in the
first step and spring back over ~5 steps; C MuJoCo 4 µm). Where the fingers
strike the cube their contact models differ (MJX's capsule-box and box-box
collision functions are not C MuJoCo's), and the cube's trajectories part (by
1.5 cm after one strike measured): the same task, not the same numbers
(tests/test_panda_backend.py).

Control (like panda-gym's joints control): the action in [-1, 1]^7 is
clipped; the joint target is the measured joint angles + 0.05·a (clipped to
the joint range, as the actuators' ctrlrange would) and is held for one 25 Hz
control step (0.04 s) by MuJoCo position actuators (kp, kv; ``forcerange``
±[87, 87, 87, 87, 12, 120, 120] N·m, ``forcelimited``). Gravity acts; the
arm's own weight is compensated through the actuators (``gravcomp`` +
``actuatorgravcomp``), so the servo holds the arm still at zero action and
gravity holding counts against the joints' force limits (joint
``actuatorfrcrange``), as PyBullet's motors must hold the arm too. Reset: the
neutral pose q = [0, 0.41, 0, −1.85, 0, 2.26, 0.79] at rest (cube at rest).

Time stepping: timestep 0.008 s × 5 substeps per control step (panda-gym:
0.002 s × 20), ``implicitfast`` integrator: the servo damping is integrated
implicitly, so one set of gains is stable in every arm configuration (the
joint-1 inertia varies ~9x over the joint range). With explicit Euler at
0.005-0.008 s the arm kept oscillating by up to 1e-2 rad/step at zero action
even near the neutral pose; with implicitfast it stays still. MuJoCo's C
implicitfast leaves clamped (saturated) actuators out of the implicit term,
`mjx.step` does not (a saturated joint then accelerates up to ~2x slower than
its force limit allows), so `model.PandaSim.substep` runs ``mjx.forward`` +
``mjx.euler`` with the servo damping moved to a per-env ``dof_damping`` that
is zero on clamped joints; this reproduces C MuJoCo's ``mj_step`` (checked in
the tests). Newton solver: Reach has only the joint-limit constraints
(solreflimit 0.016 s, one iteration); Push 10 iterations (fewer let a
servo-driven finger launch the cube). Contacts use MuJoCo's default soft
contact (solref 0.02 s = 2.5 timesteps).

Servo calibration: PyBullet's POSITION_CONTROL motor is a velocity constraint
solved each 0.002 s substep with target velocity 0.1·(q* − q)/0.002, i.e. the
error shrinks by 10 % per substep: an unsaturated joint covers
(1 − 0.9^20)·0.05 ≈ 0.044 rad per agent step under a held +1, whatever its
inertia. We give every joint the same second-order response, kp_i = W² I_i and
kv_i = 2ζW I_i, with I_i the joint's neutral-pose inertia (armature included,
`model.neutral_inertia`) and ζ = 1 (critically damped). W was chosen by
sweeping (W, ζ) ∈ {60, 70, 72, 75, 80, 90, 100} × {1, 1.2, 1.3} and measuring,
in MJX and C MuJoCo, the joint travel per agent step under a held ±1 action from
the neutral pose, one joint at a time: W = 70 rad/s gives 0.032-0.044 rad on
the first step and 0.037-0.046 rad/step after (joints 5-7: 0.043, PyBullet's
value); W = 80 overshot to 0.052 on joint 2. The exception is joint 2 lifting
the arm (−1): 0.021 rad on the first step, because 87 N·m minus the gravity
load leaves ~40 N·m to accelerate ~2.4 kg·m² (a force-limit effect PyBullet's
motor has as well), then 0.037-0.039. Armature (0.3 kg·m² on joints 1-4, 0.1
on 5-7, roughly the Panda's reflected rotor inertia) narrows the inertia range
the fixed gains must cover.
"""

from __future__ import annotations

import os
import warnings

from envs import xla_cpu  # envs/__init__ has applied the flags already

XLA_CPU_FLAGS = xla_cpu.FLAGS


def ensure_xla_flags() -> bool:
    """Makes sure `XLA_CPU_FLAGS` are in ``os.environ["XLA_FLAGS"]`` (each at most
    once, via `envs.xla_cpu.apply`, which leaves a flag alone if the user set it
    either way).

    Returns True if they take effect, i.e. they were there before a JAX backend
    started; warns and returns False otherwise (they are still added, for child
    processes). With a jaxlib that needs none of them (>= 0.11) it returns True."""
    if not xla_cpu.needed():
        return True
    before = os.environ.get("XLA_FLAGS", "")
    missing = [f for f in XLA_CPU_FLAGS if f.split("=")[0] not in before]
    xla_cpu.apply()
    if missing and xla_cpu.backend_started():
        warnings.warn(
            "envs.panda: a JAX backend started before the MJX XLA:CPU flags "
            f"{' '.join(missing)} were set; MJX on CPU will be very slow and may deadlock. "
            "Import envs (or envs.panda) before the first JAX computation.",
            RuntimeWarning,
            stacklevel=2,
        )
        return False
    return True


ensure_xla_flags()

from envs.panda.model import TASKS, xml_path  # noqa: E402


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


__all__ = ["TASKS", "XLA_CPU_FLAGS", "ensure_xla_flags", "make", "xml_path"]
