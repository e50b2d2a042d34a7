"""The agents. `make_train(cfg, env)` picks the one a config belongs to."""

from __future__ import annotations


def make_train(cfg, env):
    from msr_jax.agents import ppo, sac

    if isinstance(cfg, sac.SACConfig):
        return sac.make_train(cfg, env)
    if isinstance(cfg, ppo.PPOConfig):
        return ppo.make_train(cfg, env)
    raise TypeError(f"make_train: no agent for a {type(cfg).__name__}")
