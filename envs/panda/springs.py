"""The table top's springs on MJX: the law C MuJoCo computes from the scene's tendons
(`envs.panda.model.TABLE_GEOMS`), computed here in a few vector operations instead.

Each spring is a spatial tendon from a world anchor far below the table to a site at one
end of a robot capsule, with a dead-band spring: force ``k · max(low − ℓ, 0)`` along the
tendon, ℓ the anchor–site distance. C MuJoCo adds it to the passive force; on MJX a
spatial tendon's length, Jacobian and velocity cost 1.3x the FLOPs of the forward step
they sit in (2 CPU cores), so `PandaSim` builds its MJX model without these tendons
(`mjx_spec`) and adds the same generalised force (`TableSprings.qfrc`) as ``qfrc_applied``
after the position stage, whose kinematics (sites, joint axes and anchors) it reads.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs.panda.model import TABLE_SPRING


def is_spring(name: str) -> bool:
    return name.startswith(TABLE_SPRING)


@dataclasses.dataclass(frozen=True)
class TableSprings:
    """The springs of a scene: per spring its end site, the anchor's world position, the
    stiffness and the dead band's lower length; `chain` [spring, arm joint] marks the arm
    joints that move the site (the arm's dofs are 0..6, hinges)."""

    site: np.ndarray  # [S] site ids (the same in the model without the tendons)
    anchor: np.ndarray  # [S, 3]
    stiffness: np.ndarray  # [S]
    low: np.ndarray  # [S]
    chain: np.ndarray  # [S, 7] float 0/1

    @classmethod
    def of(cls, m, arm_jnt: np.ndarray) -> TableSprings:
        import mujoco

        ids = [t for t in range(m.ntendon) if is_spring(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_TENDON, t))]
        site, anchor, chain = [], [], []
        for t in ids:
            adr, num = m.tendon_adr[t], m.tendon_num[t]
            objs = m.wrap_objid[adr : adr + num]
            if num != 2 or (m.wrap_type[adr : adr + num] != mujoco.mjtWrap.mjWRAP_SITE).any():
                raise ValueError(f"panda: table spring {t} must be a tendon between two sites")
            a, s = objs if m.site_bodyid[objs[0]] == 0 else objs[::-1]
            if m.site_bodyid[a] != 0:
                raise ValueError(f"panda: table spring {t} must start at a world site")
            site.append(s)
            anchor.append(m.site_pos[a])
            chain.append([_moves(m, j, m.site_bodyid[s]) for j in arm_jnt])
        return cls(np.asarray(site, np.int32), np.asarray(anchor, np.float32).reshape(-1, 3),
                   m.tendon_stiffness[ids].astype(np.float32), m.tendon_lengthspring[ids, 0].astype(np.float32),
                   np.asarray(chain, np.float32).reshape(-1, len(arm_jnt)))

    def qfrc(self, d, arm_jnt: np.ndarray, nv: int) -> jax.Array:
        """[nv] generalised force of the springs at the kinematics of `d` (an `mjx.Data` after
        its position stage): Σ_s f_s J_s^T u_s, J_s's column j = axis_j × (p_s − anchor_j)."""
        p = d.site_xpos[self.site]  # [S, 3]
        rel = p - self.anchor
        length = jnp.linalg.norm(rel, axis=-1)
        force = self.stiffness * jnp.maximum(self.low - length, 0.0)  # [S]
        u = rel / length[:, None]
        axis, joint = d.xaxis[arm_jnt], d.xanchor[arm_jnt]  # [7, 3]
        arm = jnp.cross(axis[None], p[:, None] - joint[None])  # [S, 7, 3]: dp_s / dq_j
        qfrc = jnp.einsum("s,sj,sjk,sk->j", force, self.chain, arm, u)
        return jnp.zeros((nv,), qfrc.dtype).at[: len(arm_jnt)].set(qfrc)


def _moves(m, jnt: int, body: int) -> float:
    """1.0 if joint `jnt` is on the chain from the world to `body`."""
    b = body
    while b > 0:
        if m.jnt_bodyid[jnt] == b:
            return 1.0
        b = m.body_parentid[b]
    return 0.0


def mjx_spec(spec):
    """`spec` (an `mujoco.MjSpec`) without the springs' tendons; its other ids are unchanged."""
    for tendon in list(spec.tendons):
        if is_spring(tendon.name):
            spec.delete(tendon)
    return spec
