"""The arm's forward kinematics after a control step: the grasp point and the arm joints' axes
and anchors, which are all the tasks read.

`mjx.kinematics` computes every body of the scene (fingers, cube, table) and is, traced, about
a quarter of a Reach training chunk's program; the chain from the world to the grasp point is
seven hinges. `ArmChain` computes that chain the way MuJoCo's ``mj_kinematics`` does (each body
from its parent's frame, each hinge turning it about its axis through its anchor, the
quaternion normalised), from the model's constants.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class ArmKinematics(NamedTuple):
    """What the tasks read after a control step."""

    qpos: jax.Array  # [nq]
    qvel: jax.Array  # [nv]
    ee_pos: jax.Array  # [3] the grasp point (site "ee"), world frame
    ee_linvel: jax.Array  # [3] its world-frame linear velocity


def quat_rotate(q, v):
    """Rotates vector v by unit quaternion q = (w, x, y, z)."""
    w, u = q[..., :1], q[..., 1:]
    t = 2 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def quat_mul(a, b):
    """The Hamilton product a ⊗ b of quaternions (w, x, y, z)."""
    aw, av, bw, bv = a[..., :1], a[..., 1:], b[..., :1], b[..., 1:]
    return jnp.concatenate([aw * bw - jnp.sum(av * bv, axis=-1, keepdims=True),
                            aw * bv + bw * av + jnp.cross(av, bv)], axis=-1)


def linvel(qvel, point, axis, anchor):
    """[3] world-frame velocity of `point` on the last link of a chain of hinges (`axis`, `anchor`
    [n, 3], their rates `qvel` [n])."""
    return jnp.sum(qvel[:, None] * jnp.cross(axis, point - anchor), axis=0)


class ArmChain:
    """`chain(qpos) -> (site position [3], hinge axes [n, 3], hinge anchors [n, 3])` for the
    bodies from the world to `site`'s body, each with at most one hinge joint (the model's
    constants read once)."""

    def __init__(self, mj_model, site: int):
        import mujoco

        m = mj_model
        bodies, b = [], int(m.site_bodyid[site])
        while b > 0:
            bodies.append(b)
            b = int(m.body_parentid[b])
        bodies.reverse()
        joints = []
        for b in bodies:
            if m.body_mocapid[b] >= 0 or m.body_jntnum[b] > 1:
                raise ValueError(f"ArmChain: body {b} is mocap or has {m.body_jntnum[b]} joints")
            j = int(m.body_jntadr[b]) if m.body_jntnum[b] else -1
            if j >= 0 and m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
                raise ValueError(f"ArmChain: joint {j} is not a hinge")
            joints.append(j)
        f32 = np.float32
        self.body_pos = [np.asarray(m.body_pos[b], f32) for b in bodies]
        self.body_quat = [np.asarray(m.body_quat[b], f32) for b in bodies]
        self.hinges = [None if j < 0 else (np.asarray(m.jnt_pos[j], f32), np.asarray(m.jnt_axis[j], f32),
                                           int(m.jnt_qposadr[j]), f32(m.qpos0[m.jnt_qposadr[j]]))
                       for j in joints]
        self.site_pos = np.asarray(m.site_pos[site], f32)
        self.joints = np.asarray([j for j in joints if j >= 0])

    def __call__(self, qpos):
        pos, quat = jnp.zeros(3, jnp.float32), jnp.asarray([1.0, 0.0, 0.0, 0.0], jnp.float32)
        axes, anchors = [], []
        for body_pos, body_quat, hinge in zip(self.body_pos, self.body_quat, self.hinges, strict=True):
            pos, quat = pos + quat_rotate(quat, body_pos), quat_mul(quat, body_quat)
            if hinge is not None:
                jnt_pos, jnt_axis, adr, q0 = hinge
                anchor, axis = pos + quat_rotate(quat, jnt_pos), quat_rotate(quat, jnt_axis)
                half = 0.5 * (qpos[adr] - q0)
                quat = quat_mul(quat, jnp.concatenate([jnp.cos(half)[None], jnp.sin(half) * jnt_axis]))
                pos = anchor - quat_rotate(quat, jnt_pos)  # the rotation is about the anchor
                axes.append(axis)
                anchors.append(anchor)
            quat = quat / jnp.linalg.norm(quat)
        return pos + quat_rotate(quat, self.site_pos), jnp.stack(axes), jnp.stack(anchors)
