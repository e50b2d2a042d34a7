"""Panda Reach and Push on MJX (envs.panda): the model facts of docs/tasks.md, the
servo, the goal-env semantics, and numerical health.

Compiling an MJX rollout takes ~20-40 s on CPU, so each task has one jitted
50-step rollout of a batch of 16 envs (module fixtures) that every test reuses:
actions are ``clip(A[t] + K[t] · (Qref[w] − q) / 0.05, −1, 1)``, i.e. open-loop
actions (K = 0) or tracking of joint waypoints (K = 1), where the waypoint index
w advances once the arm is within 0.02 rad of ``Qref[w]``.
"""

from __future__ import annotations

import math
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs.panda as panda
from envs.core import State, VmapGoalEnv
from envs.panda import model
from envs.panda.kinematics import quat_rotate
from envs.panda.push import PushConfig, PushTask, quat_to_euler_xyz
from envs.panda.reach import ReachConfig, ReachTask
from envs.panda.sim import PandaSim

B, T = 16, 50
LO, HI = (np.array(r, np.float64) for r in zip(*model.JOINT_RANGE))
Q0 = np.array(model.NEUTRAL_Q)
EE0 = np.array(model.EE_NEUTRAL)


class Harness:
    def __init__(self, task):
        self.task = task
        self.env = VmapGoalEnv(task)
        self.reset = jax.jit(self.env.reset)
        env = self.env

        def rollout(state, A, Qref, K):
            def body(carry, x):
                s, wp = carry
                a_open, k = x
                q = s.sim["qpos"][:, :7]
                qref = jnp.take_along_axis(Qref, wp[None, :, None], axis=0)[0]
                # next waypoint once this one is within 0.02 rad on every joint
                wp = jnp.minimum(wp + (jnp.abs(qref - q).max(-1) < 0.02), Qref.shape[0] - 1)
                qref = jnp.take_along_axis(Qref, wp[None, :, None], axis=0)[0]
                a = jnp.clip(a_open + k * (qref - q) / 0.05, -1.0, 1.0)
                s = env.step(s, a)
                out = {
                    "obs": s.obs,
                    "ag": s.achieved_goal,
                    "dg": s.desired_goal,
                    "reward": s.reward,
                    "terminated": s.terminated,
                    "truncated": s.truncated,
                    "success": s.success,
                    "step_count": s.step_count,
                    "qpos": s.sim["qpos"],
                    "qvel": s.sim["qvel"],
                }
                return (s, wp), out

            (state, _), out = jax.lax.scan(body, (state, jnp.zeros(B, jnp.int32)), (A, K))
            return state, out

        self._rollout = jax.jit(rollout)

    def start(self, seed=0):
        return self.reset(jax.random.split(jax.random.PRNGKey(seed), B))

    def run(self, state, A=None, Qref=None, K=None):
        A = np.zeros((T, B, 7), np.float32) if A is None else A
        Qref = np.zeros((T, B, 7), np.float32) if Qref is None else Qref
        K = np.zeros((T, B, 1), np.float32) if K is None else K
        state, out = self._rollout(state, jnp.asarray(A, jnp.float32), jnp.asarray(Qref, jnp.float32),
                                   jnp.asarray(K, jnp.float32))
        return state, {k: np.asarray(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def reach():
    return Harness(ReachTask(ReachConfig(backend="mjx")))  # C MuJoCo: tests/test_panda_backend.py


@pytest.fixture(scope="module")
def push():
    return Harness(PushTask(PushConfig(backend="mjx")))


# --- facts of the model (C MuJoCo) --------------------------------------------


def dh_fk(q):
    """Grasp-point position from the modified-DH table of docs/tasks.md, independent of the MJCF."""

    def rx(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])

    def rz(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])

    def tr(x, y, z):
        t = np.eye(4)
        t[:3, 3] = x, y, z
        return t

    t = tr(*model.BASE_POS)
    for (a, d, alpha), qi in zip(model.DH, q):
        t = t @ rx(alpha) @ tr(a, 0, 0) @ rz(qi) @ tr(0, 0, d)
    t = t @ tr(0, 0, 0.107) @ rz(-math.pi / 4) @ tr(0, 0, 0.105)
    return t[:3, 3]


def test_xla_cpu_flags_go_only_to_the_jaxlib_that_knows_them(monkeypatch):
    from envs import xla_cpu

    assert xla_cpu.needed("0.10.2") and xla_cpu.needed("0.4.38")
    # jaxlib 0.11 aborts at start-up on an unknown --xla_cpu_use_fusion_emitters.
    assert not xla_cpu.needed("0.11.2") and not xla_cpu.needed("1.0.0")
    monkeypatch.setattr(xla_cpu.metadata, "version", lambda name: "0.11.2")
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    assert xla_cpu.apply()
    assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=2"


def test_xla_flags_are_set_where_this_jaxlib_takes_them():
    from envs import xla_cpu

    flags = os.environ.get("XLA_FLAGS", "")
    for f in xla_cpu.FLAGS:
        assert (f in flags) == xla_cpu.needed()
    assert xla_cpu.apply()  # idempotent, and in effect: nothing had to be added late
    for f in xla_cpu.FLAGS:
        assert os.environ.get("XLA_FLAGS", "").count(f.split("=")[0]) == int(xla_cpu.needed())
    assert set(xla_cpu.FLAGS) == {
        "--xla_cpu_use_fusion_emitters=false",
        "--xla_cpu_enable_concurrency_optimized_scheduler=false",
    }


@pytest.mark.parametrize("task", ["reach", "push"])
def test_assets_are_the_generator_output_and_load(task):
    path = panda.xml_path(task)
    with open(path) as fh:
        assert fh.read() == model.mjcf(task), ("assets are stale: "
                                               "python -c 'from envs.panda.model import write_assets; write_assets()'")
    m = mujoco.MjModel.from_xml_path(path)
    assert [m.joint(i).name for i in range(7)] == [f"joint{i}" for i in range(1, 8)]
    np.testing.assert_allclose(m.jnt_range[:7], model.JOINT_RANGE)
    assert m.jnt_limited[:7].all()
    np.testing.assert_allclose(m.actuator_forcerange[:, 1], model.FORCE_LIMIT)
    np.testing.assert_allclose(m.actuator_forcerange[:, 0], -np.array(model.FORCE_LIMIT))
    assert m.actuator_forcelimited.all()
    np.testing.assert_allclose(m.jnt_actfrcrange[:7, 1], model.FORCE_LIMIT)
    # link0 (the fixed base) is fused into the world
    np.testing.assert_allclose(m.body("link1").pos, (-0.6, 0, 0.333), atol=1e-12)
    np.testing.assert_allclose(m.geom("table").size, (0.55, 0.35, 0.2))
    np.testing.assert_allclose(m.geom("table").pos, (-0.3, 0, -0.2))
    np.testing.assert_allclose(m.opt.gravity, (0, 0, -9.81))
    assert m.opt.timestep * round(0.04 / m.opt.timestep) == pytest.approx(0.04)
    assert m.site("ee") is not None
    # primitive geometry only
    allowed = {mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CAPSULE,
               mujoco.mjtGeom.mjGEOM_CYLINDER}
    assert set(int(t) for t in m.geom_type) <= {int(a) for a in allowed}


@pytest.mark.parametrize("task", ["reach", "push"])
def test_ee_at_neutral_pose(task):
    m = mujoco.MjModel.from_xml_path(panda.xml_path(task))
    d = mujoco.MjData(m)
    d.qpos[:7] = Q0
    mujoco.mj_kinematics(m, d)
    assert np.abs(d.site("ee").xpos - EE0).max() < 1e-3
    # the MJCF chain is the DH chain, anywhere in the joint range
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(LO, HI)
        d.qpos[:7] = q
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(d.site("ee").xpos, dh_fk(q), atol=1e-9)


def _pairs(m):
    out = set()
    for i in range(m.ngeom):
        for j in range(i + 1, m.ngeom):
            if m.geom_bodyid[i] == m.geom_bodyid[j]:
                continue
            if (m.geom_contype[i] & m.geom_conaffinity[j]) or (m.geom_contype[j] & m.geom_conaffinity[i]):
                out.add(frozenset((m.geom(i).name, m.geom(j).name)))
    return out


CUBE_PAIRS = {frozenset(p) for p in (("fingers", "object"), ("table", "object"), ("floor", "object"))}


def test_collision_pairs_and_friction():
    reach_m = mujoco.MjModel.from_xml_path(panda.xml_path("reach"))
    assert _pairs(reach_m) == set()  # the robot meets the table through springs, not contacts
    m = mujoco.MjModel.from_xml_path(panda.xml_path("push"))
    assert _pairs(m) == CUBE_PAIRS
    fr = lambda a, b: max(m.geom(a).friction[0], m.geom(b).friction[0])  # noqa: E731  (MuJoCo: max)
    condim = lambda a, b: max(m.geom(a).condim[0], m.geom(b).condim[0])  # noqa: E731  (MuJoCo: max)
    assert fr("fingers", "object") == pytest.approx(0.5) and condim("fingers", "object") == 3
    assert fr("table", "object") == pytest.approx(0.25) and condim("table", "object") == 3
    assert m.body("object").mass[0] == pytest.approx(1.0)
    np.testing.assert_allclose(m.geom("object").size, (0.02, 0.02, 0.02))
    assert m.jnt_type[m.joint("object").id] == mujoco.mjtJoint.mjJNT_FREE
    # the scene kept for comparison: only the cube touches anything, and nothing pushes the arm
    old = {t: mujoco.MjModel.from_xml_string(model.mjcf(t, table_contacts=False)) for t in ("reach", "push")}
    assert _pairs(old["reach"]) == set() and _pairs(old["push"]) == CUBE_PAIRS
    springs = lambda mm: [mm.site(i).name for i in range(mm.nsite) if mm.site(i).name.startswith("table_spring")]  # noqa: E731
    assert springs(old["reach"]) == springs(old["push"]) == [] and len(springs(reach_m)) == len(springs(m)) == 6
    assert reach_m.opt.iterations == old["reach"].opt.iterations == 1
    assert old["push"].opt.iterations == m.opt.iterations == 10


def _lowest_points(m, q):
    """[n, geom] lowest z of every capsule of the arm at joint angles q[n, 7] (C MuJoCo kinematics)."""
    d = mujoco.MjData(m)
    capsule = m.geom_type == mujoco.mjtGeom.mjGEOM_CAPSULE
    radius, half = m.geom_size[:, 0], m.geom_size[:, 1]
    out = np.full((len(q), m.ngeom), np.inf)
    for k, qk in enumerate(q):
        d.qpos[:7] = qk
        mujoco.mj_kinematics(m, d)
        axis_z = d.geom_xmat[:, 8]  # z component of each geom's axis
        out[k] = np.where(capsule, d.geom_xpos[:, 2] - np.abs(axis_z) * half - radius, np.inf)
    return out


def test_links_without_table_contacts_stay_above_the_table_top():
    """Links 1-5 and 7 have no table contact: wherever the geoms that have one are above the
    table top, so are they (20 000 uniform joint configurations; link 5 by 4 mm at the least,
    link 7 by 11 mm)."""
    m = mujoco.MjModel.from_xml_path(panda.xml_path("reach"))
    low = _lowest_points(m, np.random.default_rng(0).uniform(LO, HI, (20_000, 7)))
    touching = [m.geom(n).id for n in model.TABLE_GEOMS]
    others = [m.geom(f"link{i}").id for i in (1, 2, 3, 4, 5, 7)]
    allowed = (low[:, touching] >= 0).all(1)
    assert allowed.sum() > 5_000
    above = low[allowed]
    assert above[:, others[:4]].min() > 0.02 and above[:, others[4]].min() > 0.003 and above[:, others[5]].min() > 0.01
    assert low[:, touching].min() < -0.3  # the sample does reach far below the table top


def _arm_jacobians(m, d, sites):
    """[site, 3, 7] ∂p/∂q on the arm's joints, by C MuJoCo's mj_jacSite."""
    mujoco.mj_comPos(m, d)  # mj_jac reads the dofs' motion axes
    out = np.empty((len(sites), 3, 7))
    jacp = np.empty((3, m.nv))
    for k, s in enumerate(sites):
        mujoco.mj_jacSite(m, d, jacp, None, s)
        out[k] = jacp[:, :7]
    return out


def test_the_table_tops_springs_push_where_a_capsule_is_below_it():
    """The springs' law (envs.panda.springs) against C MuJoCo's geometry: at random joint angles
    and speeds, each capsule of link 6, the hand and the fingers is pushed up by TABLE_STIFFNESS
    times the depth of its lowest point (from its geom) plus TABLE_DAMPING times that point's
    downward speed, never pulled, through the transpose of mj_jacSite's Jacobian."""
    from envs.panda.springs import TableSprings

    m = mujoco.MjModel.from_xml_path(panda.xml_path("reach"))
    d = mujoco.MjData(m)
    arm_jnt = np.arange(7)
    springs = TableSprings.of(m, arm_jnt)
    geoms = [m.geom(n).id for n in model.TABLE_GEOMS]
    rng = np.random.default_rng(2)
    q, v = rng.uniform(LO, HI, (3_000, 7)), rng.normal(0.0, 0.3, (3_000, 7))
    low = _lowest_points(m, q)[:, geoms]  # [n, 3]
    assert (low < 0).sum() > 300 and (low >= 0).all(1).mean() > 0.5  # both kinds sampled
    pushed = 0
    for k in range(len(q)):
        d.qpos[:7], d.qvel[:7] = q[k], v[k]
        mujoco.mj_kinematics(m, d)
        got = springs.qfrc(np, d.site_xpos, d.qvel, d.xaxis, d.xanchor)
        jac = _arm_jacobians(m, d, springs.site)  # [6, 3, 7]
        depth = springs.radius - d.site_xpos[springs.site, 2]
        push = model.TABLE_STIFFNESS * depth - model.TABLE_DAMPING * jac[:, 2] @ v[k]
        force = np.where(depth > 0, np.maximum(push, 0), 0)
        np.testing.assert_allclose(got, jac[:, 2].T @ force, rtol=1e-9, atol=1e-9)
        # the deepest end of each capsule is its lowest point: the spring sites are the capsules' ends
        np.testing.assert_allclose(np.maximum(depth.reshape(3, 2).max(1), 0), np.maximum(-low[k], 0), atol=1e-9)
        pushed += (force > 0).any()
    assert pushed > 100


def test_mjx_applies_the_springs_as_the_c_backend_does(reach):
    """MJX's forward with the springs (PandaSim.forward) against C MuJoCo's mj_forward with the
    springs' force applied from its own kinematics, at joint angles and speeds where some
    capsules are below the table top: the same accelerations, to float32 rounding."""
    sim = reach.task.sim
    m, d = sim.mj_model, mujoco.MjData(sim.mj_model)
    rng = np.random.default_rng(3)
    q = rng.uniform(LO, HI, (256, 7)).astype(np.float32)
    v = rng.normal(0.0, 0.3, (256, 7)).astype(np.float32)
    qacc = jax.jit(jax.vmap(lambda qk, vk: sim.forward(sim.template.replace(qpos=qk, qvel=vk)).qacc))(
        jnp.asarray(q), jnp.asarray(v))
    ref, pressed = np.empty((len(q), m.nv)), 0
    for k in range(len(q)):
        d.qpos[:7], d.qvel[:7] = q[k], v[k]
        d.qfrc_applied[:] = 0.0
        mujoco.mj_kinematics(m, d)
        d.qfrc_applied[:7] = sim.springs.qfrc(np, d.site_xpos, d.qvel, d.xaxis, d.xanchor)
        pressed += np.abs(d.qfrc_applied).max() > 1.0
        mujoco.mj_forward(m, d)
        ref[k] = d.qacc
    assert 10 < pressed < len(q) - 10
    scale = np.abs(ref).max(1, keepdims=True)
    assert (np.abs(np.asarray(qacc) - ref) <= 1e-3 * scale + 1e-3).all()


# --- pure functions and declarations -------------------------------------------


def test_reward_success_and_spec():
    r = ReachTask.__new__(ReachTask)
    r.config = ReachConfig()
    g = jnp.zeros((4, 3))
    ag = jnp.array([[0.005, 0, 0], [0.0101, 0, 0], [0.3, 0.4, 0], [0, 0, 0]])
    np.testing.assert_allclose(r.compute_reward(ag, g), [-0.005, -0.0101, -0.5, 0.0], atol=1e-7)
    np.testing.assert_array_equal(r.is_success(ag, g), [True, False, False, True])
    r.config = ReachConfig(reward_type="sparse")
    np.testing.assert_array_equal(r.compute_reward(ag, g), [0.0, -1.0, -1.0, 0.0])
    p = PushTask.__new__(PushTask)
    p.config = PushConfig()
    ag = jnp.array([[0.049, 0, 0], [0.051, 0, 0]])
    np.testing.assert_array_equal(p.compute_reward(ag, g[:2]), [0.0, -1.0])
    np.testing.assert_array_equal(p.is_success(ag, g[:2]), [True, False])
    p.config = PushConfig(reward_type="dense")
    np.testing.assert_allclose(p.compute_reward(ag, g[:2]), [-0.049, -0.051], atol=1e-7)
    with pytest.raises(ValueError):
        ReachConfig(reward_type="shaped")
    with pytest.raises(ValueError):
        PushConfig(obj_xy_range=-1)


def test_specs(reach, push):
    s = reach.task.spec
    assert (s.goal_low, s.goal_high) == ((-0.25, -0.25, 0.0), (0.25, 0.25, 0.5))
    assert s.distance_threshold == s.msr_epsilon == (0.01,) * 3 and s.grid_dims == (0, 1)
    s = push.task.spec
    assert (s.goal_low, s.goal_high) == ((-0.25, -0.25, 0.02), (0.25, 0.25, 0.02))
    # The box fixes Push's goal z, so MSR leaves it unperturbed (eps'_z = 0).
    assert s.distance_threshold == (0.05,) * 3 and s.msr_epsilon == (0.05, 0.05, 0.0) and s.grid_dims == (0, 1)
    for h, od in ((reach, 6), (push, 18)):
        assert (h.task.obs_dim, h.task.goal_dim, h.task.action_dim, h.task.max_episode_steps) == (od, 3, 7, 50)
        assert h.task.terminate_on_success
    assert ReachConfig.panda_gym() == ReachConfig(goal_range=0.3, distance_threshold=0.05, reward_type="sparse")
    assert PushConfig.panda_gym().obj_xy_range == 0.3


def test_euler_and_angular_velocity_frames():
    rng = np.random.default_rng(0)
    for _ in range(10):
        e = rng.uniform([-3, -1.5, -3], [3, 1.5, 3])
        q = np.zeros(4)
        mujoco.mju_euler2Quat(q, e, "XYZ")  # extrinsic x, then y, then z: R = Rz Ry Rx (PyBullet)
        np.testing.assert_allclose(quat_to_euler_xyz(jnp.asarray(q)), e, atol=1e-5)
        v = rng.normal(size=3)
        out = np.zeros(3)
        mujoco.mju_rotVecQuat(out, v, q)
        np.testing.assert_allclose(quat_rotate(jnp.asarray(q, jnp.float32), jnp.asarray(v, jnp.float32)), out,
                                   atol=1e-5)


def test_make():
    t = panda.make("reach", reward_type="sparse", distance_threshold=0.05)
    assert isinstance(t, ReachTask) and t.config.reward_type == "sparse"
    with pytest.raises(ValueError):
        panda.make("pick_and_place")


# --- resets -----------------------------------------------------------------------


def test_reset_and_goal_sampling(reach, push):
    keys = jax.random.split(jax.random.PRNGKey(1), 4096)
    s = jax.jit(reach.env.reset)(keys)
    obs, g = np.asarray(s.obs), np.asarray(s.desired_goal)
    np.testing.assert_allclose(obs[:, :3], np.broadcast_to(EE0, (4096, 3)), atol=1e-3)
    np.testing.assert_array_equal(obs[:, 3:], 0)
    np.testing.assert_array_equal(np.asarray(s.achieved_goal), obs[:, :3])
    lo, hi = np.array([-0.25, -0.25, 0.0]), np.array([0.25, 0.25, 0.5])
    assert (g >= lo).all() and (g <= hi).all()
    assert (g.min(0) < lo + 0.01).all() and (g.max(0) > hi - 0.01).all()
    np.testing.assert_allclose(g.mean(0), (lo + hi) / 2, atol=0.015)
    np.testing.assert_allclose(np.asarray(s.sim["qpos"]), np.broadcast_to(Q0, (4096, 7)), atol=1e-6)
    assert not np.asarray(s.sim["qvel"]).any()

    s = jax.jit(push.env.reset)(keys)
    obs, g = np.asarray(s.obs), np.asarray(s.desired_goal)
    np.testing.assert_array_equal(g[:, 2], np.float32(0.02))
    assert (np.abs(g[:, :2]) <= 0.25).all() and (np.abs(g[:, :2]).max(0) > 0.24).all()
    np.testing.assert_allclose(obs[:, 6:9], np.broadcast_to((0, 0, 0.02), (4096, 3)), atol=1e-7)
    np.testing.assert_array_equal(obs[:, 9:], 0)
    np.testing.assert_array_equal(np.asarray(s.achieved_goal), obs[:, 6:9])
    np.testing.assert_allclose(np.asarray(s.success), np.linalg.norm(g - obs[:, 6:9], axis=1) < 0.05)

    t = PushTask(PushConfig(obj_xy_range=0.3))
    s = jax.jit(jax.vmap(t.reset_one))(keys)
    xy = np.asarray(s.achieved_goal)[:, :2]
    assert (np.abs(xy) <= 0.15).all() and (np.abs(xy).max(0) > 0.14).all()
    np.testing.assert_allclose(np.asarray(s.sim["qpos"])[:, 7:10], np.asarray(s.achieved_goal))


@pytest.mark.parametrize("name", ["reach", "push"])
def test_state_fields_shapes_and_dtypes(name, reach, push):
    h = {"reach": reach, "push": push}[name]
    s0 = h.start()
    s1, _ = h.run(s0)
    od, nq, nv = h.task.obs_dim, h.task.sim.nq, h.task.sim.nv
    for s in (s0, s1):
        assert isinstance(s, State)
        expect = {
            "obs": ((B, od), jnp.float32),
            "achieved_goal": ((B, 3), jnp.float32),
            "desired_goal": ((B, 3), jnp.float32),
            "reward": ((B,), jnp.float32),
            "terminated": ((B,), jnp.bool_),
            "truncated": ((B,), jnp.bool_),
            "success": ((B,), jnp.bool_),
            "step_count": ((B,), jnp.int32),
            "final_obs": ((B, od), jnp.float32),
            "final_achieved_goal": ((B, 3), jnp.float32),
        }
        for field, (shape, dtype) in expect.items():
            x = getattr(s, field)
            assert x.shape == shape and x.dtype == dtype, (field, x.shape, x.dtype)
        assert set(s.sim) == {"qpos", "qvel", "qacc_warmstart"}
        for k, n in (("qpos", nq), ("qvel", nv), ("qacc_warmstart", nv)):
            assert s.sim[k].shape == (B, n) and s.sim[k].dtype == jnp.float32
    assert (np.asarray(s1.step_count) == T).all()


# --- servo and episodes (one compiled rollout per task) ------------------------


def test_held_action_moves_a_joint_4cm_per_step_and_limits_hold(reach):
    """Env 2j holds +1 on joint j, env 2j+1 holds −1 (50 steps, so most reach a limit
    or, joint 2 lowering the arm, the table)."""
    A = np.zeros((T, B, 7), np.float32)
    for j in range(7):
        A[:, 2 * j, j], A[:, 2 * j + 1, j] = 1.0, -1.0
    _, out = reach.run(reach.start(), A)
    q = np.concatenate([np.broadcast_to(Q0, (1, B, 7)), out["qpos"][:, :, :7]])
    clear = _table_depth(reach.task.sim.mj_model, out["qpos"][:8]) < -1e-3  # [step, env]: off the table after it
    for j in range(7):
        for env, sign in ((2 * j, 1), (2 * j + 1, -1)):
            travel = sign * np.diff(q[:9, env, j])
            # PyBullet's motor: ≈ 0.044 rad/step. From rest, the force limits cap the
            # first step of the heavy joints (joint 2 lifting the arm: ~0.02 rad).
            assert 0.015 <= travel[0] <= 0.05, (j, sign, travel)
            free = travel[1:][clear[1:, env]]
            assert len(free) >= 6 and ((free >= 0.03) & (free <= 0.05)).all(), (j, sign, travel)
            others = np.delete(q[:9, env], j, axis=1) - np.delete(Q0, j)
            assert np.abs(others).max() < 0.03, (j, sign)  # the other joints hold
    # joint 2 lowering the arm: it comes down onto the table at step 8 and stops there
    np.testing.assert_array_equal(clear[:, 2], np.arange(8) < 7)
    lowered = _table_depth(reach.task.sim.mj_model, out["qpos"][:, 2:3])[:, 0]
    assert lowered.max() < PENETRATION_TOL and lowered[7:].min() > -1e-3
    assert np.abs(np.diff(q[10:, 2, 1])).max() < 0.01
    # limits hold with a held action into them (tolerance: soft joint-limit constraint)
    assert (q >= LO - 0.01).all() and (q <= HI + 0.01).all()
    hit = (np.abs(q[-1] - LO) < 0.01) | (np.abs(q[-1] - HI) < 0.01)
    assert hit[np.arange(14), np.repeat(np.arange(7), 2)].sum() >= 3  # joints 2, 4 (both ways) and 6 get there


def test_reach_episode_semantics(reach):
    s = reach.start(seed=3)
    goal = np.asarray(s.desired_goal).copy()
    goal[0] = EE0  # reached at once
    goal[1] = EE0 + np.array([0.3, 0.0, 0.0])  # out of reach of a zero action
    s = s.replace(desired_goal=jnp.asarray(goal, jnp.float32))
    _, out = reach.run(s)
    d = np.linalg.norm(out["ag"] - out["dg"], axis=-1)
    np.testing.assert_allclose(out["reward"], -d, atol=1e-6)
    np.testing.assert_array_equal(out["success"], d < 0.01)
    np.testing.assert_array_equal(out["terminated"], out["success"])
    np.testing.assert_array_equal(out["ag"], out["obs"][..., :3])
    assert out["success"][0, 0] and out["terminated"][0, 0] and out["reward"][0, 0] > -1e-3
    assert not out["success"][:, 1].any()
    np.testing.assert_array_equal(out["truncated"][:, 1], np.arange(1, T + 1) == T)
    np.testing.assert_array_equal(out["step_count"][:, 1], np.arange(1, T + 1))
    # zero action: the arm holds still (gravity compensated)
    assert np.abs(out["obs"][..., :3] - EE0).max() < 1e-3
    assert np.abs(out["obs"][..., 3:]).max() < 0.01


def test_random_actions_keep_limits_and_finite(reach, push):
    """500 steps × 16 envs of uniform random actions, per task (no resets)."""
    rng = np.random.default_rng(0)
    for h in (reach, push):
        s = h.start(seed=5)
        for _ in range(10):
            A = rng.uniform(-1, 1, (T, B, 7)).astype(np.float32)
            s, out = h.run(s, A)
            assert np.isfinite(out["obs"]).all() and np.isfinite(out["qpos"]).all() and np.isfinite(out["reward"]).all()
            q = out["qpos"][..., :7]
            assert (q >= LO - 0.02).all() and (q <= HI + 0.02).all()
            assert np.abs(out["obs"][..., 3:6]).max() < 5.0  # ee speed, m/s
            assert np.linalg.norm(out["obs"][..., :3] - np.array(model.BASE_POS), axis=-1).max() < 1.3


def test_ee_observation_matches_c_mujoco(reach):
    A = np.random.default_rng(1).uniform(-1, 1, (T, B, 7)).astype(np.float32)
    _, out = reach.run(reach.start(), A)
    m = reach.task.sim.mj_model
    d = mujoco.MjData(m)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for t, b in ((10, 0), (30, 5), (49, 15)):
        d.qpos[:] = out["qpos"][t, b]
        d.qvel[:] = out["qvel"][t, b]
        mujoco.mj_forward(m, d)
        mujoco.mj_jacSite(m, d, jp, jr, m.site("ee").id)
        np.testing.assert_allclose(out["obs"][t, b, :3], d.site("ee").xpos, atol=1e-4)
        np.testing.assert_allclose(out["obs"][t, b, 3:6], jp @ d.qvel, atol=1e-3)
    # the MJX step (clamp-aware implicit servo damping) reproduces C MuJoCo's mj_step
    d = mujoco.MjData(m)
    d.qpos[:7] = Q0
    for t in range(8):
        d.ctrl[:] = np.clip(d.qpos[:7] + 0.05 * np.clip(A[t, 0], -1, 1), LO, HI)
        for _ in range(reach.task.sim.substeps):
            mujoco.mj_step(m, d)
        np.testing.assert_allclose(out["qpos"][t, 0], d.qpos, atol=2e-4)
        np.testing.assert_allclose(out["qvel"][t, 0], d.qvel, atol=2e-2)



@pytest.mark.parametrize("task", ["reach", "push"])
def test_the_arm_chain_is_c_mujocos_kinematics(task):
    """`ArmChain` (the MJX path's kinematics after a control step) gives C MuJoCo's mj_kinematics
    grasp point, hinge axes and anchors to float32 round-off, over the joints' whole range."""
    sim = PandaSim(task, backend="mujoco")
    m, d = sim.mj_model, mujoco.MjData(sim.mj_model)
    chain = jax.jit(sim.arm)
    for q in np.random.default_rng(3).uniform(LO, HI, (64, 7)):
        d.qpos[:7] = q
        mujoco.mj_kinematics(m, d)
        ee, axis, anchor = chain(jnp.asarray(d.qpos, jnp.float32))
        np.testing.assert_allclose(ee, d.site_xpos[sim.ee_site], atol=2e-6)
        np.testing.assert_allclose(axis, d.xaxis[sim.arm_jnt], atol=2e-6)
        np.testing.assert_allclose(anchor, d.xanchor[sim.arm_jnt], atol=2e-6)

# --- push: the cube --------------------------------------------------------------


def _ik(m, points, q0):
    """Damped least squares on the grasp point, keeping the neutral hand orientation."""
    d = mujoco.MjData(m)
    q = np.array(q0, float)
    sid = m.site("ee").id
    d.qpos[:7] = q
    mujoco.mj_kinematics(m, d)
    r0 = d.site_xmat[sid].reshape(3, 3).copy()
    out = []
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for p in points:
        for _ in range(100):
            d.qpos[:7] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            mujoco.mj_jacSite(m, d, jp, jr, sid)
            r = d.site_xmat[sid].reshape(3, 3)
            e = np.concatenate([p - d.site_xpos[sid], 0.5 * sum(np.cross(r[:, i], r0[:, i]) for i in range(3))])
            if np.linalg.norm(e) < 1e-6:
                break
            jac = np.vstack([jp, jr])[:, :7]
            q = np.clip(q + jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(6), e), LO, HI)
        out.append(q.copy())
    return np.array(out)


def _path(points, step=0.015):
    res = [np.asarray(points[0], float)]
    for a, b in zip(points[:-1], points[1:]):
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        res += [a + (b - a) * k / n for k in range(1, n + 1)]
    return res


def test_cube_idle_and_pushed(push):
    """Env 0 sweeps the fingers through the cube along +x, env 1 sweeps above it,
    env 2 through it with the fingertips aimed 4 mm into the table top (they slide
    on it), the others stay idle (zero action)."""
    m = push.task.sim.mj_model
    through = _path([EE0, (-0.08, 0, 0.12), (-0.08, 0, 0.022), (0.12, 0, 0.022)])
    above = _path([EE0, (-0.08, 0, 0.12), (0.12, 0, 0.12)])
    tip = 0.007  # the fingertips are 7 mm below the grasp point, hand upright
    along = _path([EE0, (-0.08, 0, 0.12), (-0.08, 0, tip - 0.004), (0.12, 0, tip - 0.004)])
    Qref = np.broadcast_to(Q0, (T, B, 7)).astype(np.float32).copy()
    K = np.zeros((T, B, 1), np.float32)
    for env, pts in ((0, through), (1, above), (2, along)):
        qs = _ik(m, pts, Q0)
        qs = np.concatenate([qs, np.repeat(qs[-1:], T - len(qs), 0)])[:T]
        Qref[:, env], K[:, env] = qs, 1.0
    _, out = push.run(push.start(seed=7), Qref=Qref, K=K)
    cube = out["obs"][..., 6:9]
    start = np.array([0.0, 0.0, 0.02])
    # idle: the cube and the arm do not drift
    idle = np.arange(3, B)
    assert np.linalg.norm(cube[:, idle] - start, axis=-1).max() < 1e-3
    assert np.abs(out["obs"][:, idle, :3] - EE0).max() < 1e-3
    # swept above: untouched
    assert np.linalg.norm(cube[:, 1] - start, axis=-1).max() < 1e-3
    assert np.abs(out["obs"][-1, 1, :3] - (0.12, 0, 0.12)).max() < 0.02  # the reference was followed
    assert out["obs"][:, 1, 2].min() > 0.09
    # swept through: pushed along +x, stays on the table, spins little
    assert cube[-1, 0, 0] > 0.08 and abs(cube[-1, 0, 1]) < 0.05
    assert (np.abs(cube[:, 0, 2] - 0.02) < 0.005).all()
    assert np.abs(out["obs"][:, 0, 15:18]).max() < 15.0  # angular velocity, rad/s
    assert np.abs(out["obs"][:, 0, 12:15]).max() > 0.2  # it did move (m/s)
    # swept along the table top: the fingers rest on it and still push the cube
    depth = _table_depth(m, out["qpos"][:, 2:3])[:, 0]
    assert depth.max() > -1e-3 and depth.max() < PENETRATION_TOL
    assert cube[-1, 2, 0] > 0.06 and abs(cube[-1, 2, 1]) < 0.05
    assert (np.abs(cube[:, 2, 2] - 0.02) < 0.005).all()
    # Push rewards follow the cube, not the hand
    d = np.linalg.norm(out["ag"] - out["dg"], axis=-1)
    np.testing.assert_array_equal(out["reward"], -(d > 0.05).astype(np.float32))
    np.testing.assert_array_equal(out["terminated"], d < 0.05)
    np.testing.assert_array_equal(out["ag"], cube)


# --- the table: the arm rests on it, the cube is pushed along it ------------------

# Held actions from the neutral pose that drive the arm into the table top: along the
# steepest descent of the grasp point, the shoulder alone, shoulder and elbow, turning
# the base, twisting the forearm or bending the wrist (so that the hand or a link meets
# the table first); the last turns the base past the table's back edge, where nothing
# stops the arm below the top. Envs 8-15 mirror them (joints 1, 3, 5, 7 negated).
_DOWN = np.array([
    [0, 1, 0, -0.7, 0, -0.14, 0],
    [0, 1, 0, 0, 0, 0, 0],
    [0, 1, 0, 1, 0, 0, 0],
    [0.5, 1, 0, 0, 0, 0, 0],
    [0, 1, 0, 0, 1, 0, 0],
    [0, 1, 0, 0, 0, 1, 0],
    [0, 0.6, 0, 0.3, 0, -1, 0],
    [-1, 1, 0, 0.5, 0, 0, 0.5],
], np.float32)
DOWN = np.concatenate([_DOWN, _DOWN * np.array([-1, 1, -1, 1, -1, 1, -1], np.float32)])
OFF_EDGE = (7, 15)
# The table top's springs (model.TABLE_STIFFNESS, 4e4 N/m) give way under the servos' full
# force: measured up to 11.8 mm into the table on both backends.
PENETRATION_TOL = 14e-3
WRIST = (5, 13)  # the wrist bent onto the table: where a stiffer spring rings (from 5e4 N/m)


def _table_depth(m, qpos):
    """[T, B] how deep (m) the deepest robot geom is inside the table box (< 0: the
    closest one's gap), by C MuJoCo's geometry at the given states."""
    d = mujoco.MjData(m)
    table, geoms = m.geom("table").id, [m.geom(n).id for n in model.TABLE_GEOMS]
    out = np.empty(qpos.shape[:2])
    for idx in np.ndindex(*out.shape):
        d.qpos[:] = qpos[idx]
        mujoco.mj_kinematics(m, d)
        out[idx] = -min(mujoco.mj_geomDistance(m, d, g, table, 1.0, None) for g in geoms)
    return out


def _over_table(xy):
    lo = np.array(model.TABLE_POS[:2]) - model.TABLE_HALF[:2]
    hi = np.array(model.TABLE_POS[:2]) + model.TABLE_HALF[:2]
    return ((xy >= lo) & (xy <= hi)).all(-1)


def _held_through_the_scene(m, steps=T):
    """[T, B, nq] qpos under DOWN held, by C MuJoCo's mj_step alone (no env)."""
    d = mujoco.MjData(m)
    out = np.empty((steps, B, m.nq))
    for b in range(B):
        mujoco.mj_resetData(m, d)
        d.qpos[:7] = Q0
        if m.nq > 7:
            d.qpos[7:] = (0, 0, 0.02, 1, 0, 0, 0)
        for t in range(steps):
            d.ctrl[:] = np.clip(d.qpos[:7] + 0.05 * DOWN[b], LO, HI)
            for _ in range(round(0.04 / m.opt.timestep)):
                mujoco.mj_step(m, d)
            out[t, b] = d.qpos
    return out


def test_held_actions_drive_the_arm_into_a_table_without_contacts():
    """Without the robot–table contacts (the scene before them) the held actions pass
    ≥ 4 cm into the table: what the contacts must stop."""
    m = mujoco.MjModel.from_xml_string(model.mjcf("reach", table_contacts=False))
    depth = _table_depth(m, _held_through_the_scene(m))
    assert (depth.max(0) > 0.04).all(), depth.max(0)


@pytest.fixture(scope="module")
def pressed(reach, push):
    """{(task, backend): rollout of DOWN held for 50 steps}; the C MuJoCo harnesses compile in seconds."""
    harness = {("reach", "mjx"): reach, ("push", "mjx"): push,
               ("reach", "mujoco"): Harness(ReachTask(ReachConfig(backend="mujoco"))),
               ("push", "mujoco"): Harness(PushTask(PushConfig(backend="mujoco")))}
    A = np.broadcast_to(DOWN, (T, B, 7))
    return {k: (h, h.run(h.start(), A)[1]) for k, h in harness.items()}


@pytest.mark.parametrize("backend", ["mjx", "mujoco"])
@pytest.mark.parametrize("task", ["reach", "push"])
def test_the_arm_rests_on_the_table_top(task, backend, pressed):
    h, out = pressed[task, backend]
    depth = _table_depth(h.task.sim.mj_model, out["qpos"])
    print(f"{task} {backend}: deepest into the table {depth.max() * 1e3:.1f} mm")
    assert (depth.max(0) > -1e-3).all()  # every env came down onto the table ...
    assert depth.max() < PENETRATION_TOL  # ... and none went through it
    ee = out["obs"][..., :3]
    over = _over_table(ee[..., :2])
    # the hand is held over the table most of the time (it slides on the top, which is frictionless
    # for the robot), and never below the top: past the table's edge neither, a half-space
    assert over.mean() > 0.7 and ee[..., 2].min() > -0.01
    assert not over[-1, OFF_EDGE].any()
    # the pressed wrist comes to rest: its grasp point's height over the last 10 steps
    print(f"{task} {backend}: wrist's spread {np.ptp(ee[-10:, WRIST, 2], axis=0) * 1e3} mm")
    assert np.ptp(ee[-10:, WRIST, 2], axis=0).max() < 5e-3
    assert np.isfinite(out["qvel"]).all() and np.abs(out["obs"][..., 3:6]).max() < 5.0


def test_both_backends_rest_the_arm_alike(pressed):
    """Reach (no cube): the ee paths of the two backends pressed on the table, by the same springs
    in float32 (MJX) and float64 (C MuJoCo), sliding on it; measured apart by up to 5.4 mm."""
    a, b = (pressed["reach", k][1]["obs"][..., :3] for k in ("mjx", "mujoco"))
    gap = np.abs(a - b).max()
    print(f"reach pressed on the table: ee max |mjx - mujoco| {gap * 1e3:.1f} mm")
    assert gap < 0.01
