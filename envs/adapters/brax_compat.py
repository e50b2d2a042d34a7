"""What Brax 0.14.2's trainers need from JAX that JAX 0.10 no longer has.

`brax.training` (ppo, sac, apg and `pmap.bcast_local_devices`) puts its train state on
the local devices with `jax.device_put_replicated`: one row per device along a new
leading axis, the layout `jax.pmap` takes. JAX 0.10 removed it and
`jax.device_put_sharded`. `apply()` defines both on the `jax` module where they are
missing, and does nothing where they exist (an older JAX, or a second call), so it can
stay once a Brax release stops calling them. Nothing happens at import: the adapter
(`envs.adapters.brax`) calls `apply()` when a `BraxGoalEnv` is built and in `wrap_env_fn`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

NAMES = ("device_put_sharded", "device_put_replicated")


def _identity(x):
    return x


def device_put_sharded(shards, devices):
    """Stack `shards` (one pytree per device, all of one structure) on a new leading axis,
    row i on `devices[i]`."""
    devices = list(devices)
    if len(shards) != len(devices):
        raise ValueError(f"device_put_sharded: {len(shards)} shards for {len(devices)} devices")
    stacked = jax.tree.map(lambda *rows: jnp.stack([jnp.asarray(r) for r in rows]), *shards)
    # Laid out by pmap itself: a pmapped function then sees the sharding its own outputs
    # have, and is not compiled a second time when they come back in.
    return jax.pmap(_identity, devices=devices)(stacked)


def device_put_replicated(x, devices):
    """`x` copied to every device in `devices`, on a new leading axis of len(devices)."""
    devices = list(devices)
    return device_put_sharded([x] * len(devices), devices)


def apply() -> list[str]:
    """Define the missing functions of `NAMES` on `jax`; returns the names it defined."""
    added = [name for name in NAMES if not hasattr(jax, name)]
    for name in added:
        setattr(jax, name, globals()[name])
    return added
