"""The JAX side of `envs.hostpool`: a pool's step as ONE ordered host callback per batch.

The cost of a host callback grows with its number of arguments and results (each is a
separate transfer and conversion), so inputs travel packed into one uint32 [B, A + 3] array
and results come back packed into one uint32 [B, K] array: 32-bit fields are bitcast, bools
stored as 0/1. Ordered, so XLA never elides, duplicates or reorders it inside `lax.scan`.
Only the pool's public face is used: its shapes and `step`.

Seeds vmapped over one pool: `jax_step` has its own batching rule, so under `jax.vmap` over S
seeds (each a batch of B envs) it is still ONE callback, into a pool of S·B envs (seed s's envs
are the pool's rows s·B to s·B + B - 1). Every seed's simulators step together, and the learner
of all seeds is one vmapped program.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def packing(pool):
    """[(name, column slice, shape, dtype)] of the packed results of `pool`."""
    fields = [*pool.result_spec.items(), ("restarted", ((), np.dtype(np.bool_)))]
    cols, c = [], 0
    for name, (shape, dtype) in fields:
        n = int(np.prod(shape, dtype=np.int64))
        cols.append((name, slice(c, c + n), shape, dtype))
        c += n
    return cols


def width(pool) -> int:
    """Columns of the packed results."""
    return packing(pool)[-1][1].stop


def pack(pool, actions, reset_mask, seeds, step_mask, B: int):
    """The inputs of a batch of B envs as one uint32 [B, A + 3] array (JAX)."""
    import jax
    import jax.numpy as jnp

    u32 = jnp.uint32
    step_mask = jnp.ones((B,), bool) if step_mask is None else step_mask
    actions = jnp.asarray(actions, pool.action_dtype).reshape((B, *pool.action_shape))
    return jnp.concatenate(
        [
            jax.lax.bitcast_convert_type(actions, u32).reshape(B, -1),
            jnp.asarray(reset_mask, bool).reshape(B).astype(u32)[:, None],
            jnp.asarray(step_mask, bool).reshape(B).astype(u32)[:, None],
            jnp.asarray(seeds).astype(u32).reshape(B)[:, None],
        ],
        axis=1,
    )


def unpack(pool, packed) -> dict:
    """The packed results of a batch (JAX) as {name: array}."""
    import jax

    B = packed.shape[0]
    out = {}
    for name, cols, shape, dtype in packing(pool):
        block = packed[:, cols]
        value = block != 0 if dtype == np.bool_ else jax.lax.bitcast_convert_type(block, dtype)
        out[name] = value.reshape((B, *shape))
    return out


def packed_step(pool, packed_in):
    """The host callback: `pool.step` on packed inputs, its results packed (numpy)."""
    packed_in = np.asarray(packed_in)
    B, n_act = pool.num_envs, packed_in.shape[1] - 3
    actions = np.ascontiguousarray(packed_in[:, :n_act]).view(pool.action_dtype).reshape((B, *pool.action_shape))
    out = pool.step(actions, packed_in[:, n_act] != 0, packed_in[:, n_act + 2], packed_in[:, n_act + 1] != 0)
    cols = packing(pool)
    packed = np.empty((B, cols[-1][1].stop), np.uint32)
    for name, col, _shape, dtype in cols:
        value = np.asarray(out[name]).reshape(B, -1)
        packed[:, col] = value.astype(np.uint32) if dtype == np.bool_ else value.astype(dtype).view(np.uint32)
    return packed


def _callback(pool, packed_in):
    """The one ordered host callback of a whole pool: uint32 [pool.num_envs, A + 3] in, packed results out."""
    import jax
    from jax.experimental import io_callback

    shape = jax.ShapeDtypeStruct((pool.num_envs, width(pool)), np.uint32)
    return io_callback(lambda x: packed_step(pool, x), shape, packed_in, ordered=True)


def _seed_batched(pool):
    """`_callback` of `pool` that a vmap over seeds turns into one callback of all their envs."""
    import jax
    from jax.experimental import io_callback

    @jax.custom_batching.custom_vmap
    def call(packed_in):
        # Traced with one seed's shapes even under a vmap (whose rule then replaces it), so a batch
        # that is not the pool's fails only where it runs.
        B = packed_in.shape[0]
        if B == pool.num_envs:
            return _callback(pool, packed_in)

        def refuse(_):
            raise ValueError(f"host pool: {pool.num_envs} envs, stepped with a batch of {B} outside a vmap over "
                             f"its {pool.num_envs // B} seeds" if pool.num_envs % B == 0 else
                             f"host pool: {pool.num_envs} envs, stepped with a batch of {B}")

        shape = jax.ShapeDtypeStruct((B, width(pool)), np.uint32)
        return io_callback(refuse, shape, packed_in, ordered=True)

    @call.def_vmap
    def seeds_at_once(num_seeds, in_batched, packed_in):
        if not in_batched[0]:  # the same inputs for every seed
            packed_in = jax.numpy.broadcast_to(packed_in, (num_seeds, *packed_in.shape))
        S, B = packed_in.shape[:2]
        if S * B != pool.num_envs:
            raise ValueError(f"host pool: {pool.num_envs} envs, stepped with {S} seeds of {B} envs; build the env "
                             f"for {S} seeds")
        return _callback(pool, packed_in.reshape(S * B, -1)).reshape(S, B, -1), True

    return call


def jax_step(pool, actions, reset_mask, seeds, step_mask=None) -> dict:
    """`pool.step` as ONE ordered host callback; usable inside jit / lax.scan. Returns the
    result dict (plus `restarted`) as JAX arrays. Vmapped over S seeds of B envs, it is one
    callback into a pool of S·B envs (see the module doc); no other vmap goes through it."""
    B = int(np.shape(reset_mask)[0])
    return unpack(pool, _seed_batched(pool)(pack(pool, actions, reset_mask, seeds, step_mask, B)))


def split_jax_step(pools: Sequence, mesh, actions, reset_mask, seeds, step_mask=None) -> dict:
    """`jax_step` over a batch split on `mesh`'s "data" axis: the envs of the i-th
    device are one callback into `pools[i]`, run by the process that owns that device, so
    each process flies its own devices' envs (`pools[i]` is None for another process's).
    The pools are alike (same factory), each of batch / mesh size envs. One seed's batch: the
    run's vmap over its one seed goes around the callbacks."""
    import jax
    from jax.experimental import io_callback
    from jax.sharding import PartitionSpec as P

    like = next(p for p in pools if p is not None)

    def one_device(actions, reset_mask, seeds, step_mask):
        B = actions.shape[0]
        i = jax.lax.axis_index("data")
        shape = jax.ShapeDtypeStruct((B, width(like)), np.uint32)
        packed = io_callback(lambda i, x: packed_step(pools[int(i)], x), shape, i,
                             pack(like, actions, reset_mask, seeds, step_mask, B), ordered=True)
        return unpack(like, packed)

    @jax.custom_batching.custom_vmap
    def call(actions, reset_mask, seeds, step_mask):
        split = P("data")
        return jax.shard_map(one_device, mesh=mesh, in_specs=(split,) * 4, out_specs=split)(
            actions, reset_mask, seeds, step_mask)

    @call.def_vmap
    def one_seed(num_seeds, in_batched, *args):
        # a split batch is one seed's (the pools hold its envs): the run's vmap over its one seed
        if num_seeds != 1:
            raise ValueError(f"host pool: a batch split over devices holds one seed's envs, vmapped over {num_seeds}")
        out = call(*(x[0] if batched else x for x, batched in zip(args, in_batched)))
        return jax.tree.map(lambda x: x[None], out), jax.tree.map(lambda _: True, out)

    B = actions.shape[0]
    step_mask = jax.numpy.ones((B,), bool) if step_mask is None else step_mask
    return call(actions, reset_mask, seeds, step_mask)
