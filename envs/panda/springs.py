"""The table top's springs (`envs.panda.model.TABLE_GEOMS`): the force law both backends add to
the arm before each physics step, one law for NumPy (C MuJoCo, float64) and JAX (MJX).

An end of a capsule of link 6, the hand or the fingers is a site whose size is the capsule's
radius. Where its sphere reaches below the table top (z = 0) by `depth`, the top pushes it up
with ``max(k · depth + c · (its downward speed), 0)`` N: a spring with one-sided damping, as
contact forces are (the damping never pulls). A capsule's lowest point is always at one of its
ends, so its two ends hold all of it. The generalised force is ``Σ_s f_s (∂z_s/∂q)``, where
the column j of ∂p_s/∂q is ``axis_j × (p_s − anchor_j)`` on the joints that move s.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from envs.panda.model import TABLE_DAMPING, TABLE_SPRING, TABLE_STIFFNESS


@dataclasses.dataclass(frozen=True)
class TableSprings:
    """The springs of a scene (`of`), and their generalised force (`qfrc`)."""

    site: np.ndarray  # [S] site ids
    radius: np.ndarray  # [S]
    joint: np.ndarray  # [7] the arm's joint ids (its dofs are 0..6, hinges)
    chain: np.ndarray  # [S, 7] 1.0 where arm joint j moves site s
    stiffness: float = TABLE_STIFFNESS
    damping: float = TABLE_DAMPING

    @classmethod
    def of(cls, m, arm_jnt: np.ndarray) -> TableSprings | None:
        """The springs of MuJoCo model `m` (its sites named TABLE_SPRING...), None if it has none."""
        import mujoco

        site = [s for s in range(m.nsite) if mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SITE, s).startswith(TABLE_SPRING)]
        if not site:
            return None
        chain = [[_moves(m, j, m.site_bodyid[s]) for j in arm_jnt] for s in site]
        return cls(np.asarray(site, np.int32), m.site_size[site, 0].copy(), np.asarray(arm_jnt), np.asarray(chain))

    def pressed(self, site_xpos):
        """[...] whether any spring of a scene is below the table top (its force is zero elsewhere)."""
        return (site_xpos[..., self.site, 2] < self.radius).any(-1)

    def qfrc(self, xp, site_xpos, qvel, xaxis, xanchor):
        """[..., 7] the springs' generalised force on the arm, from the kinematics of one scene
        or a batch (leading axes): ``site_xpos`` [..., nsite, 3], ``qvel`` [..., nv], ``xaxis``
        and ``xanchor`` [..., njnt, 3]. `xp`: numpy or jax.numpy."""
        p = site_xpos[..., self.site, :]  # [..., S, 3]
        axis, anchor = xaxis[..., self.joint, :], xanchor[..., self.joint, :]  # [..., 7, 3]
        arm = xp.cross(axis[..., None, :, :], p[..., :, None, :] - anchor[..., None, :, :])  # [..., S, 7, 3]
        dz = arm[..., 2] * self.chain.astype(p.dtype)  # [..., S, 7]: ∂z_s/∂q_j
        down = -xp.einsum("...sj,...j->...s", dz, qvel[..., :7])
        depth = self.radius.astype(p.dtype) - p[..., 2]
        force = xp.where(depth > 0, xp.maximum(self.stiffness * depth + self.damping * down, 0.0), 0.0)
        return xp.einsum("...s,...sj->...j", force, dz)


def _moves(m, jnt: int, body: int) -> float:
    """1.0 if joint `jnt` is on the chain from the world to `body`."""
    b = body
    while b > 0:
        if m.jnt_bodyid[jnt] == b:
            return 1.0
        b = m.body_parentid[b]
    return 0.0
