"""Our goal tasks seen through other libraries' env interfaces.

- `envs.adapters.brax`: a pure-JAX task as a `brax.envs.base.Env`, and `wrap_env_fn`
  for Brax's trainers (a full reset, so a fresh goal, when an episode ends).
- `envs.adapters.gymnasium`: any task as a `gymnasium.vector.VectorEnv` with the
  GoalEnv dict observation, one env of it as a `gymnasium.Env`, and an SB3 `VecEnv`
  over the vector env (for SB3's `HerReplayBuffer`).

Nothing is imported here, so each adapter pulls in only its own library.
"""
