"""VVC: fixed-wing velocity-vector control on JSBSim's F-16 (SPEC §3.2).

- `jsbsim_sim`: one aircraft on the host (numpy + jsbsim, no JAX; runs in pool workers).
- `task`: the task rules as pure JAX functions (reward, success, terminations).
- `pool`: `VVCEnv`, the batched GoalEnv behind one host callback per step.

Exports are lazy so that a pool worker importing `envs.vvc.jsbsim_sim` never
imports JAX.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "VVCConfig": "envs.vvc.pool",
    "VVCEnv": "envs.vvc.pool",
    "VVCRules": "envs.vvc.task",
    "compute_reward": "envs.vvc.task",
    "is_success": "envs.vvc.task",
    "F16Config": "envs.vvc.jsbsim_sim",
    "F16Sim": "envs.vvc.jsbsim_sim",
    "F16SimFactory": "envs.vvc.jsbsim_sim",
}

__all__ = list(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'envs.vvc' has no attribute {name!r}")
