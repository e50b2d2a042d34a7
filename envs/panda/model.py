"""Our own MJCF of the Franka Panda scene of panda-gym v3, built from its facts
(modified-DH kinematics, link masses, table, cube, friction, force limits) with
primitive geometry only (`envs.panda.sim.PandaSim` steps it). docs/panda-model.md
gives the derivation of every piece and the calibration of the constants below.
Regenerate the assets after editing this file:
``python -c "from envs.panda.model import write_assets; write_assets()"``.
"""

from __future__ import annotations

import math
import os

import numpy as np

ASSETS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets")
TASKS = ("reach", "push")

# --- facts of panda-gym v3's Panda -------------------------------------------------------
BASE_POS = (-0.6, 0.0, 0.0)
# (a_{i-1}, d_i, alpha_{i-1}) for joints 1..7 (modified DH, Craig)
DH = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
)
FLANGE_D = 0.107
HAND_YAW = -math.pi / 4
GRASP_D = 0.105
JOINT_RANGE = (
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
)
FORCE_LIMIT = (87.0, 87.0, 87.0, 87.0, 12.0, 120.0, 120.0)
NEUTRAL_Q = (0.0, 0.41, 0.0, -1.85, 0.0, 2.26, 0.79)
EE_NEUTRAL = (0.0384, 0.0, 0.1974)
TABLE_POS = (-0.3, 0.0, -0.2)
TABLE_HALF = (0.55, 0.35, 0.2)
FLOOR_Z = -0.4
CUBE_HALF = 0.02
CUBE_MASS = 1.0
CUBE_START = (0.0, 0.0, 0.02)
FRICTION_FINGER = 0.5
FRICTION_CUBE_TABLE = 0.25

# --- simulation choices (docs/panda-model.md, "Backends, control, time stepping") ---
TIMESTEP = 0.008  # s
SUBSTEPS = 5  # × TIMESTEP = 0.04 s = one 25 Hz control step
INTEGRATOR = "implicitfast"
SOLREF_LIMIT = (2 * TIMESTEP, 1.0)  # joint-limit constraint: stiff (MuJoCo's minimum, 2 timesteps)
# Newton solver (iterations, line-search iterations, tolerance) of Push. A stiff
# servo-driven finger against a 1 kg cube needs ~10 iterations to converge (with 4 the cube
# could be launched; 10 matched 30 in scripted pushes). Reach has no contact in the solver
# (the table pushes the arm back through springs, TABLE_STIFFNESS): one Newton step solves
# its joint limits and the tolerance stops it there.
SOLVER = (10, 8, 1e-6)
SOLVER_NO_CONTACTS = (1, 4, 1e-6)
# Armature (reflected rotor inertia) per joint, kg·m²: evens out the joint-space
# inertia over configurations so one set of servo gains is stable everywhere.
ARMATURE = (0.3, 0.3, 0.3, 0.3, 0.1, 0.1, 0.1)
# Servo: kp_i = W² I_i, kv_i = 2 ζ W I_i with I_i = M_ii(neutral) + armature_i,
# (constant natural frequency W and damping ratio ζ for every joint; the calibration
# is in docs/panda-model.md). The gains are baked into the
# MJCF by `servo_gains()`.
SERVO_OMEGA = 70.0  # rad/s
SERVO_ZETA = 1.0

# Link inertials: mass (kg) and centre of mass (link frame) from panda.urdf;
# approximate bounding-box size (m, link frame) for the box inertia.
_LINKS = (
    # name, mass, com, box
    ("link1", 2.70, (0.0, -0.04, -0.05), (0.11, 0.17, 0.25)),
    ("link2", 2.73, (0.0, -0.04, 0.06), (0.11, 0.22, 0.17)),
    ("link3", 2.04, (0.01, 0.01, -0.05), (0.17, 0.11, 0.22)),
    ("link4", 2.08, (-0.03, 0.03, 0.02), (0.17, 0.17, 0.11)),
    ("link5", 3.00, (0.0, 0.04, -0.12), (0.11, 0.20, 0.30)),
    ("link6", 1.30, (0.04, 0.0, 0.0), (0.17, 0.11, 0.10)),
    ("link7", 0.20, (0.0, 0.0, 0.08), (0.10, 0.10, 0.10)),
)
# hand (0.81 kg, com z 0.04) + two closed fingers (0.1 kg each, com z 0.0784), hand frame
_HAND_MASS = 1.01
_HAND_COM = (0.0, 0.0, (0.81 * 0.04 + 0.2 * 0.0784) / 1.01)
_HAND_BOX = (0.06, 0.21, 0.11)

# Capsules (parent-frame segments) of the links, at the Panda's link radii.
_LINK_VIS = (
    ((0.0, 0.0, -0.19), (0.0, 0.0, 0.0), 0.06),  # link1
    ((0.0, 0.0, 0.0), (0.0, -0.316, 0.0), 0.06),  # link2
    ((0.0, 0.0, -0.12), (0.0825, 0.0, 0.0), 0.06),  # link3
    ((0.0, 0.0, 0.0), (-0.0825, 0.12, 0.0), 0.06),  # link4
    ((0.0, 0.0, -0.26), (0.0, 0.0, 0.0), 0.05),  # link5
    ((0.0, 0.0, 0.0), (0.088, 0.0, 0.0), 0.05),  # link6
    ((0.0, 0.0, 0.0), (0.0, 0.0, FLANGE_D), 0.04),  # link7
)


def _f(x) -> str:
    return " ".join(f"{round(float(v), 12) + 0.0:.10g}" for v in np.atleast_1d(x))


def _box_inertia(mass, box):
    lx, ly, lz = box
    return (mass / 12 * (ly**2 + lz**2), mass / 12 * (lx**2 + lz**2), mass / 12 * (lx**2 + ly**2))


def _body_frame(a, d, alpha):
    pos = (a, -math.sin(alpha) * d, math.cos(alpha) * d)
    quat = (math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0)
    return pos, quat


# Collision bits. Two geoms collide where one's contype shares a bit with the
# other's conaffinity: bit CUBE is set in the contype of what touches the cube
# (fingers, table, floor) and in the cube's conaffinity. So MuJoCo (and MJX, whose cost
# grows with every pair) checks exactly fingers–cube, cube–table and cube–floor; no
# self-collision (PyBullet's default, which panda-gym keeps).
CUBE_BIT = 2
# The robot and the table top: a one-sided spring at each end of the capsules of link 6, the
# hand and the fingers (TABLE_GEOMS), not a contact. Each end is a site, sized as its capsule's
# radius; where its sphere is below z = 0 the top pushes it up with TABLE_STIFFNESS N/m of
# depth and TABLE_DAMPING N·s/m of downward speed, never pulling (envs.panda.springs: the
# law, added to both backends' steps). MJX runs every contact and every solver row at every
# step, touching or not, and the trip count of its solver loop is the batch's slowest env's:
# as contacts (frictionless, on a plane) they ran Reach at 0.54x the speed without them on one
# H100; a spring is a few fused multiply-adds outside the solver. The lowest point of a capsule
# is always one of its ends, so its two ends' springs hold the whole capsule. The constants:
# held actions press the arm onto the table with the servos' full force; undamped, the arm
# bounced off the table for ten steps, and from 5e4 N/m the pressed wrist rang; damped, it stops
# where it lands. With damping from 1000 N·s/m the explicit step rings the wrist instead
# (tests/test_panda.py). Links 1-5 and 7 stay above the table top while these do (sampled
# there); the robot has no floor contact, 40 cm down beside or behind the table, far from every
# goal. Beyond the table's edge the arm stops at the top's height too, where panda-gym's falls
# past it: no goal lies there. The cube keeps the table box and its friction.
TABLE_GEOMS = ("link6", "hand", "fingers")
TABLE_STIFFNESS = 4e4
TABLE_DAMPING = 400.0
TABLE_SPRING = "table_spring"  # name prefix of the springs' sites


# The hand's capsules (hand frame), as _LINK_VIS's: the hand, and the two closed fingers as one
# (pads meeting at y = 0, 0.0584-0.112 m along the hand z; ±1.5 cm, tip at the grasp point + 7 mm).
_HAND_VIS = {"hand": ((0.0, -0.075, 0.033), (0.0, 0.075, 0.033), 0.033),
             "fingers": ((0.0, 0.0, 0.0734), (0.0, 0.0, 0.097), 0.015)}


def _capsule(name: str):
    """(end, end, radius) of robot capsule `name`, in its body's frame."""
    return _HAND_VIS[name] if name in _HAND_VIS else _LINK_VIS[[n for n, *_ in _LINKS].index(name)]


def _capsule_ends(name: str):
    """[(end point in its body's frame, radius)] of robot capsule `name` (a TABLE_GEOM)."""
    p0, p1, r = _capsule(name)
    return [(p0, r), (p1, r)]


def _col(contype: int, conaffinity: int = 0) -> str:
    return f'contype="{contype}" conaffinity="{conaffinity}"'


def _mjcf(task: str, kp, kv, table_contacts: bool = True) -> str:
    """`table_contacts` False: the scene without the table top's springs (the arm passed
    through the table), kept to compare against."""
    if task not in TASKS:
        raise ValueError(f"panda: task must be one of {TASKS}, got {task!r}")
    push = task == "push"
    cube = CUBE_BIT if push else 0
    env_col = _col(cube)
    table_col = _col(cube)

    L = []
    a = L.append
    a(f'<mujoco model="panda_{task}">')
    a('  <compiler angle="radian" autolimits="true" fusestatic="true"/>')
    it, ls_it, tol = SOLVER if push else SOLVER_NO_CONTACTS
    a(
        f'  <option timestep="{TIMESTEP}" integrator="{INTEGRATOR}" gravity="0 0 -9.81" '
        f'iterations="{it}" ls_iterations="{ls_it}" tolerance="{tol}"/>'
    )
    a("  <default>")
    a('    <geom contype="0" conaffinity="0" rgba="0.95 0.95 0.95 1"/>')
    a("  </default>")
    a("  <worldbody>")
    a(f'    <geom name="floor" type="plane" pos="0 0 {FLOOR_Z}" size="3 3 0.1" {env_col} '
      f'friction="{FRICTION_CUBE_TABLE} 0.005 0.0001" rgba="0.5 0.5 0.5 1"/>')
    a(f'    <geom name="table" type="box" pos="{_f(TABLE_POS)}" size="{_f(TABLE_HALF)}" {table_col} '
      f'friction="{FRICTION_CUBE_TABLE} 0.005 0.0001" rgba="0.6 0.5 0.4 1"/>')
    a(f'    <body name="link0" pos="{_f(BASE_POS)}">')
    a('      <geom name="link0_vis" type="cylinder" size="0.06 0.07" pos="0 0 0.07"/>')
    indent = "      "
    for i, ((dh_a, dh_d, alpha), (lo, hi), (name, mass, com, box), vis) in enumerate(
        zip(DH, JOINT_RANGE, _LINKS, _LINK_VIS)
    ):
        pos, quat = _body_frame(dh_a, dh_d, alpha)
        j = i + 1
        a(f'{indent}<body name="{name}" pos="{_f(pos)}" quat="{_f(quat)}" gravcomp="1">')
        indent += "  "
        a(f'{indent}<inertial pos="{_f(com)}" mass="{mass}" diaginertia="{_f(_box_inertia(mass, box))}"/>')
        a(
            f'{indent}<joint name="joint{j}" type="hinge" axis="0 0 1" range="{lo} {hi}" '
            f'armature="{ARMATURE[i]}" solreflimit="{_f(SOLREF_LIMIT)}" actuatorgravcomp="true" '
            f'actuatorfrcrange="{-FORCE_LIMIT[i]} {FORCE_LIMIT[i]}"/>'
        )
        p0, p1, r = vis
        a(f'{indent}<geom name="{name}" type="capsule" fromto="{_f(p0)} {_f(p1)}" size="{r}"/>')
        if table_contacts and name in TABLE_GEOMS:
            _spring_sites(a, indent, name)
    # hand: flange (+0.107 z) rotated -pi/4 about z
    hq = (math.cos(HAND_YAW / 2), 0.0, 0.0, math.sin(HAND_YAW / 2))
    a(f'{indent}<body name="hand" pos="0 0 {FLANGE_D}" quat="{_f(hq)}" gravcomp="1">')
    h = indent + "  "
    a(f'{h}<inertial pos="{_f(_HAND_COM)}" mass="{_HAND_MASS}" '
      f'diaginertia="{_f(_box_inertia(_HAND_MASS, _HAND_BOX))}"/>')
    fr = f'friction="{FRICTION_FINGER} 0.005 0.0001"'
    # hand: rests on the table, does not touch the cube (with the fingers closed and above
    # the table top it reaches the 4 cm cube only tilted)
    for name, col in (("hand", ""), ("fingers", f" {_col(cube)} {fr}")):
        p0, p1, r = _capsule(name)
        a(f'{h}<geom name="{name}" type="capsule" fromto="{_f(p0)} {_f(p1)}" size="{_f(r)}"{col}/>')
    if table_contacts:
        for name in ("hand", "fingers"):
            _spring_sites(a, h, name)
    a(f'{h}<site name="ee" pos="0 0 {GRASP_D}" size="0.005" rgba="1 0 0 1"/>')
    a(f"{indent}</body>")
    for _ in range(7):
        indent = indent[:-2]
        a(f"{indent}</body>")
    a("    </body>")
    if push:
        a(f'    <body name="object" pos="{_f(CUBE_START)}">')
        a('      <freejoint name="object"/>')
        a(
            f'      <geom name="object" type="box" size="{CUBE_HALF} {CUBE_HALF} {CUBE_HALF}" mass="{CUBE_MASS}" '
            f'{_col(0, CUBE_BIT)} friction="{FRICTION_CUBE_TABLE} 0.005 0.0001" rgba="0.1 0.9 0.1 1"/>'
        )
        a("    </body>")
    a("  </worldbody>")
    a("  <actuator>")
    for i in range(7):
        lo, hi = JOINT_RANGE[i]
        f = FORCE_LIMIT[i]
        a(
            f'    <position name="actuator{i + 1}" joint="joint{i + 1}" kp="{kp[i]:.6g}" kv="{kv[i]:.6g}" '
            f'ctrlrange="{lo} {hi}" forcelimited="true" forcerange="{-f} {f}"/>'
        )
    a("  </actuator>")
    a("</mujoco>")
    return "\n".join(L) + "\n"


def _spring_sites(a, indent: str, name: str) -> None:
    """The sites of capsule `name`'s ends, each the size of its radius (see TABLE_GEOMS)."""
    for n, (p, r) in enumerate(_capsule_ends(name)):
        a(f'{indent}<site name="{TABLE_SPRING}_{name}{n}" pos="{_f(p)}" size="{_f(r)}" rgba="0 0 0 0"/>')


def neutral_inertia() -> np.ndarray:
    """Diagonal of the joint-space inertia (armature included) at the neutral pose."""
    import mujoco

    m = mujoco.MjModel.from_xml_string(_mjcf("reach", [1.0] * 7, [0.0] * 7))
    d = mujoco.MjData(m)
    d.qpos[:7] = NEUTRAL_Q
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    return np.diag(M)[:7].copy()


def servo_gains(omega: float = SERVO_OMEGA, zeta: float = SERVO_ZETA):
    """(kp, kv) per joint: a servo of natural frequency `omega` and damping
    ratio `zeta` on each joint's neutral-pose inertia."""
    inertia = neutral_inertia()
    return tuple(float(x) for x in omega**2 * inertia), tuple(float(x) for x in 2 * zeta * omega * inertia)


def mjcf(task: str, omega: float = SERVO_OMEGA, zeta: float = SERVO_ZETA, table_contacts: bool = True) -> str:
    """The MJCF text of the "reach" or "push" scene (`table_contacts` False: without
    the table top's springs, the arm passing through the table)."""
    kp, kv = servo_gains(omega, zeta)
    return _mjcf(task, kp, kv, table_contacts)


def write_assets() -> None:
    """Regenerates envs/panda/assets/{reach,push}.xml (run after changing this file)."""
    os.makedirs(ASSETS, exist_ok=True)
    for task in TASKS:
        with open(os.path.join(ASSETS, f"{task}.xml"), "w") as fh:
            fh.write(mjcf(task))


def xml_path(task: str) -> str:
    """Path to the MJCF of "reach" or "push"."""
    if task not in TASKS:
        raise ValueError(f"panda: task must be one of {TASKS}, got {task!r}")
    return os.path.join(ASSETS, f"{task}.xml")


if __name__ == "__main__":
    write_assets()
    print("wrote", ", ".join(xml_path(t) for t in TASKS))
