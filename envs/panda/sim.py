"""The simulation both Panda tasks share: `PandaSim` steps the scene of `envs.panda.model`
on MJX or C MuJoCo (one 25 Hz control step = 5 physics steps), and `PandaTaskConfig` holds
the options both tasks take. docs/panda-model.md explains the backends and the control law.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from envs.core import check_backend, check_distance_task_config
from envs.panda.kinematics import ArmChain, ArmKinematics, linvel
from envs.panda.model import JOINT_RANGE, NEUTRAL_Q, mjcf, xml_path
from envs.panda.springs import TableSprings


@dataclasses.dataclass(frozen=True)
class PandaTaskConfig:
    """The options both Panda tasks share; `ReachConfig`/`PushConfig` set their defaults."""

    goal_range: float = 0.5
    distance_threshold: float = 0.01
    reward_type: str = "dense"  # "dense": −d ; "sparse": −1[d > δ]
    max_episode_steps: int = 50
    # Physics: "mjx", "mujoco" (C MuJoCo on host threads, one callback per step)
    # or "auto" (resolved when the env is built: "mujoco" on CPU, "mjx" otherwise).
    backend: str = "auto"
    mujoco_threads: int = 0  # host threads of the "mujoco" backend (0: one per CPU)
    # False: the scene in which the robot passed through the table (no springs; only the
    # cube touched it), to compare with what was measured on it.
    table_contacts: bool = True
    task_name: ClassVar[str] = "panda"

    def __post_init__(self):
        check_distance_task_config(self.task_name, self)
        check_backend(self.task_name, self.backend)
        if self.mujoco_threads < 0:
            raise ValueError(f"{self.task_name}: mujoco_threads must be >= 0 (0: one per CPU), "
                             f"got {self.mujoco_threads}")
        if self.goal_range <= 0:
            raise ValueError(f"{self.task_name}: goal_range must be > 0, got {self.goal_range}")


class PandaGradient:
    """`gradient_task` of the Panda tasks (a mixin: they hold their `PandaSim` as `sim`)."""

    def gradient_task(self):
        sim = self.sim.differentiable_form()
        if sim is None or sim is self.sim:
            return None if sim is None else self
        twin = copy.copy(self)
        twin.sim = sim
        return twin


def resolve_backend(backend: str) -> str:
    """"auto" -> C MuJoCo on a CPU JAX backend (several times faster there),
    MJX on an accelerator (where it runs thousands of envs in parallel)."""
    if backend == "auto":
        return "mujoco" if jax.default_backend() == "cpu" else "mjx"
    check_backend("panda", backend)
    return backend


class PandaSim:
    """The model of one scene and the control step both tasks use.

    The per-env simulation state kept in `State.sim` is small and the same for
    both backends: ``qpos``, ``qvel`` and the constraint solver's warm start
    ``qacc_warmstart``. `backend` "mjx" rebuilds an `mjx.Data` from them on a
    template each step (everything else in it is recomputed by `mjx.forward`);
    "mujoco" steps C MuJoCo on the host (`envs.panda.host`). "auto" picks by
    `jax.default_backend()`.
    """

    def __init__(self, task: str, xml: str | None = None, substeps: int | None = None,
                 backend: str = "mjx", threads: int = 0, table_contacts: bool = True):
        import mujoco

        self.task = task
        self.backend = resolve_backend(backend)
        if xml is None and not table_contacts:
            xml = mjcf(task, table_contacts=False)
        self.mj_model = (
            mujoco.MjModel.from_xml_string(xml) if xml is not None else mujoco.MjModel.from_xml_path(xml_path(task))
        )
        self.substeps = int(substeps if substeps is not None else round(0.04 / self.mj_model.opt.timestep))
        self.ee_site = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_SITE, "ee")
        self.arm_jnt = np.array(
            [mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_JOINT, f"joint{i + 1}") for i in range(7)]
        )
        self.arm_qpos = self.mj_model.jnt_qposadr[self.arm_jnt]
        self.arm_dof = self.mj_model.jnt_dofadr[self.arm_jnt]
        assert (self.arm_qpos == np.arange(7)).all() and (self.arm_dof == np.arange(7)).all()
        self.q_low = jnp.asarray([r[0] for r in JOINT_RANGE], jnp.float32)
        self.q_high = jnp.asarray([r[1] for r in JOINT_RANGE], jnp.float32)
        # neutral pose and its end-effector position (C MuJoCo, once)
        d = mujoco.MjData(self.mj_model)
        d.qpos[:7] = NEUTRAL_Q
        mujoco.mj_kinematics(self.mj_model, d)
        self.qpos0 = jnp.asarray(d.qpos, jnp.float32)
        self.ee_pos0 = jnp.asarray(d.site_xpos[self.ee_site], jnp.float32)
        self.nq, self.nv = self.mj_model.nq, self.mj_model.nv
        mm = self.mj_model
        assert mm.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST and not mm.dof_damping.any()
        assert (mm.actuator_trnid[:, 0] == self.arm_jnt).all() and (mm.actuator_gear[:, 0] == 1).all()
        self.springs = TableSprings.of(mm, self.arm_jnt)
        self.arm = ArmChain(mm, self.ee_site)
        assert (self.arm.joints == self.arm_jnt).all()
        if self.backend == "mujoco":
            from envs.panda.host import HostPhysics

            self.host = HostPhysics(mm, self.substeps, threads, self.springs)
            self._physics = self._host_physics
            return
        from mujoco import mjx

        assert mm.nsensor == 0  # `forward` leaves out mjx.forward's sensor stages
        self.mx = mjx.put_model(mm)
        self.template = mjx.make_data(self.mx)
        self._kv = jnp.asarray(-mm.actuator_biasprm[:, 2], jnp.float32)  # position actuator: biasprm = (0, -kp, -kv)
        self._force_hi = jnp.asarray(mm.actuator_forcerange[:, 1] * (1 - 1e-6), jnp.float32)
        self._joint_force_hi = jnp.asarray(mm.jnt_actfrcrange[self.arm_jnt, 1] * (1 - 1e-6), jnp.float32)
        self._physics = self._mjx_physics

    def differentiable_form(self) -> PandaSim | None:
        """This sim where jax.grad goes through its step (MJX whose solver runs one iteration),
        else a copy whose MJX solver stops after one Newton iteration: MJX runs more as a while
        loop that stops on its tolerance, which has no reverse-mode derivative, and one iteration
        is its only fixed trip count. None for C MuJoCo, which runs on the host."""
        if self.backend != "mjx":
            return None
        if self.mx.opt.iterations == 1:
            return self
        twin = copy.copy(self)
        twin.mx = self.mx.replace(opt=self.mx.opt.replace(iterations=1))
        twin._physics = twin._mjx_physics
        return twin

    def initial_sim(self, qpos):
        return {
            "qpos": jnp.asarray(qpos, jnp.float32),
            "qvel": jnp.zeros((self.nv,), jnp.float32),
            "qacc_warmstart": jnp.zeros((self.nv,), jnp.float32),
        }

    def substep(self, d):
        """One physics step: MuJoCo's implicitfast, with the servo damping taken
        implicitly only where the actuator force is not clamped.

        (`mjx.step` with implicitfast also differentiates clamped actuators, which
        divides the acceleration of a saturated joint by 1 + dt·kv/I, i.e. makes
        force-limited joints up to ~2x slower than the force allows.) Done as
        `forward` + `mjx.euler` on a per-env copy of the model whose arm
        ``dof_damping`` is kv on unclamped joints and 0 on clamped ones: the Euler
        integrator integrates ``dof_damping`` implicitly, through M + dt·diag(b),
        and the damping is not otherwise used after `forward`. This matches C
        MuJoCo's implicitfast ``mj_step`` (tests/test_panda.py compares them)."""
        from mujoco import mjx

        d = self.forward(d)
        force = d.actuator_force
        total = d.qfrc_actuator[:7]
        free = (jnp.abs(force) < self._force_hi) & (jnp.abs(total) < self._joint_force_hi)
        damping = self.mx.dof_damping.at[:7].set(jnp.where(free, self._kv, 0.0))
        return mjx.euler(self.mx.replace(dof_damping=damping), d)

    def forward(self, d):
        """`mjx.forward` (the scene has no sensors) with the table top's springs
        (`envs.panda.springs`) applied after the position stage, from its kinematics, as the C
        MuJoCo backend applies them before each ``mj_step``."""
        from mujoco import mjx

        d = mjx.fwd_position(self.mx, d)
        if self.springs is not None:
            arm = self.springs.qfrc(jnp, d.site_xpos, d.qvel, d.xaxis, d.xanchor)
            d = d.replace(qfrc_applied=d.qfrc_applied.at[:7].set(arm))
        d = mjx.fwd_acceleration(self.mx, mjx.fwd_actuation(self.mx, mjx.fwd_velocity(self.mx, d)))
        return mjx.solve(self.mx, d)

    def control_step(self, sim, action):
        """One 25 Hz control step: returns (new sim, `ArmKinematics` at the new state)."""
        a = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
        q = sim["qpos"][:7]
        target = jnp.clip(q + 0.05 * a, self.q_low, self.q_high)
        return self._physics(sim, target)

    def _mjx_physics(self, sim, target):
        """`mjx_substeps`, then the arm's kinematics at the new state (`ArmChain`: `mjx.kinematics`
        of the whole scene was a quarter of a training chunk's program)."""
        d = self.mjx_substeps(sim, target)
        ee, axis, anchor = self.arm(d.qpos)
        return self.sim_of(d), ArmKinematics(d.qpos, d.qvel, ee, linvel(d.qvel[:7], ee, axis, anchor))

    @staticmethod
    def sim_of(d) -> dict:
        """The per-env state kept in `State.sim`, from an `mjx.Data`."""
        return {"qpos": d.qpos, "qvel": d.qvel, "qacc_warmstart": d.qacc_warmstart}

    def mjx_substeps(self, sim, target):
        """The `mjx.Data` after `substeps` MJX steps with the joint targets held in ``ctrl`` (its
        kinematics those of the last step's start)."""
        d = self.template.replace(
            qpos=sim["qpos"], qvel=sim["qvel"], qacc_warmstart=sim["qacc_warmstart"], ctrl=target
        )
        return jax.lax.fori_loop(0, self.substeps, lambda _, dd: self.substep(dd), d)

    def _host_physics(self, sim, target):
        """`host.HostPhysics.advance`, its kinematics (C MuJoCo's, of every site and joint) cut to the arm's."""
        new, kin = self.host.advance(sim, target)
        return new, self.arm_of_scene(kin)

    def arm_of_scene(self, kin) -> ArmKinematics:
        """`ArmKinematics` from the kinematics of the whole scene (`kin`: an `mjx.Data` or a
        `host.HostKinematics`: their ``site_xpos``, ``xaxis`` and ``xanchor``)."""
        ee = kin.site_xpos[self.ee_site]
        return ArmKinematics(kin.qpos, kin.qvel, ee, linvel(kin.qvel[:7], ee, kin.xaxis[self.arm_jnt],
                                                             kin.xanchor[self.arm_jnt]))
