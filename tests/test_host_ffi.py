"""A Python function as an XLA:CPU FFI target (envs.host_ffi), and C MuJoCo's step through it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import host_ffi, make_env


def test_a_function_runs_in_place_under_jit_scan_and_vmap():
    seen = []

    def affine(inp, out):
        seen.append(inp.shape)
        np.multiply(inp[..., :2], 2.0, out=out)
        out += 1.0

    name = host_ffi.register(affine)
    x = np.arange(12, dtype=np.float32).reshape(3, 4)

    def body(c, _):
        y = host_ffi.call(name, c, (3, 2))
        return c + y.sum(), y

    _, ys = jax.jit(lambda c: jax.lax.scan(body, c, None, length=2))(x)
    np.testing.assert_array_equal(np.asarray(ys[0]), 2 * x[:, :2] + 1)  # by hand: 2x + 1 of the first two columns
    s = float((2 * x[:, :2] + 1).sum())
    np.testing.assert_array_equal(np.asarray(ys[1]), 2 * (x[:, :2] + s) + 1)
    seen.clear()
    batch = np.stack([x, -x])
    got = jax.jit(jax.vmap(lambda r: host_ffi.call(name, r, (3, 2))))(batch)
    np.testing.assert_array_equal(np.asarray(got), 2 * batch[..., :2] + 1)
    assert seen == [(2, 3, 4)]  # one call with the whole batch in front


def test_an_exception_inside_fails_the_computation_with_its_message():
    def broken(inp, out):
        raise ValueError("the simulator refused")

    name = host_ffi.register(broken)
    with pytest.raises(Exception, match="the simulator refused"):
        jax.block_until_ready(jax.jit(lambda x: host_ffi.call(name, x, (2,)))(jnp.zeros(2)))


def test_c_mujoco_steps_bit_for_bit_alike_through_ffi_and_pure_callback():
    assert host_ffi.available()
    envs = [make_env("reach", backend="mujoco") for _ in range(2)]
    assert envs[0].task.sim.host.host_call == "ffi"
    assert envs[0].task.sim.host is not envs[1].task.sim.host
    envs[1].task.sim.host.host_call = "pure_callback"  # read at trace time
    keys = jax.random.split(jax.random.PRNGKey(3), 8)
    actions = jax.random.uniform(jax.random.PRNGKey(4), (5, 8, 7), minval=-1, maxval=1)

    def rollout(env):
        def body(s, a):
            s = env.step(s, a)
            return s, (s.obs, s.sim["qacc_warmstart"])

        return jax.jit(lambda k: jax.lax.scan(body, env.reset(k), actions)[1])(keys)

    ffi, callback = rollout(envs[0]), rollout(envs[1])
    for a, b in zip(jax.tree.leaves(ffi), jax.tree.leaves(callback)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.abs(np.asarray(ffi[0])[-1, :, :3] - np.asarray(ffi[0])[0, :, :3]).max() > 1e-3  # the arm moved
