"""VVC: fixed-wing velocity-vector control on JSBSim's F-16.

- `jsbsim_sim`: one aircraft on the host (numpy + jsbsim, no JAX; runs in pool workers).
- `task`: the task rules as pure JAX functions (reward, success, terminations).
- `env`: `VVCConfig`, the rule options `VVCSemantics` and `VVCEnv`, the batched GoalEnv behind
  one host callback per step (into `envs.hostpool`).

This package imports nothing itself, so a pool worker importing
`envs.vvc.jsbsim_sim` never imports JAX.
"""
