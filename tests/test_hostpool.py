"""HostPool: semantics, determinism, jit/scan callback, faults, clean shutdown.

Uses the toy simulator, so nothing here needs JSBSim. JAX is imported inside the
tests only: pool workers import this module to unpickle `_FailingFactory` and
should stay light.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from envs.hostpool import HostPool, HostSimError, split_slices
from toysim import ToySimFactory

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class _FailingFactory(ToySimFactory):
    """Toy sims whose step raises when the action is NaN."""

    def __call__(self, index):
        sim = super().__call__(index)
        step = sim.step

        def checked(action):
            if np.isnan(action).any():
                raise ValueError(f"NaN action in env {index}")
            return step(action)

        sim.step = checked
        return sim


class _BrokenFactory(ToySimFactory):
    def __call__(self, index):
        raise RuntimeError("cannot build this simulator")


class _SlowFactory(ToySimFactory):
    def __call__(self, index):
        time.sleep(30.0)
        return super().__call__(index)


def _gone(pid: int) -> bool:
    import psutil

    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def _wait_gone(pids, timeout=10.0) -> list[int]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        alive = [p for p in pids if not _gone(p)]
        if not alive:
            return []
        time.sleep(0.05)
    return [p for p in pids if not _gone(p)]


@pytest.fixture(scope="module")
def pool2():
    pool = HostPool(ToySimFactory(dim=2), 5, num_workers=2, step_timeout=20.0)
    yield pool
    pool.close()


def test_split_slices_cover_the_batch():
    assert split_slices(5, 2) == [(0, 2), (2, 5)] or split_slices(5, 2) == [(0, 3), (3, 5)]
    for n, w in [(1, 1), (7, 3), (16, 16), (10, 4)]:
        s = split_slices(n, w)
        assert s[0][0] == 0 and s[-1][1] == n and all(a[1] == b[0] for a, b in zip(s, s[1:]))


def test_reset_then_step_semantics(pool2):
    B = 5
    r = pool2.reset(seeds=np.arange(B))
    assert r["index"].tolist() == list(range(B))  # each row is served by its own simulator
    assert (r["t"] == 0).all() and not r["restarted"].any()
    x0 = r["x"].copy()
    a = np.full((B, 2), 0.5, np.float32)
    r1 = pool2.step(a)
    np.testing.assert_allclose(r1["x"], 0.9 * x0 + 0.5, rtol=1e-6)
    assert (r1["t"] == 1).all()
    # env 1 reset then stepped in the same call; env 3 neither: its row keeps its last value
    reset_mask = np.array([0, 1, 0, 0, 0], bool)
    step_mask = np.array([1, 1, 1, 0, 1], bool)
    r2 = pool2.step(a, reset_mask=reset_mask, seeds=np.arange(B), step_mask=step_mask)
    assert r2["t"].tolist() == [2, 1, 2, 1, 2]
    np.testing.assert_allclose(r2["x"][1], 0.9 * x0[1] + 0.5, rtol=1e-6)
    np.testing.assert_array_equal(r2["x"][3], r1["x"][3])
    # results are copies, not views of the shared memory
    r2["x"][...] = 123.0
    assert not (pool2.step(a)["x"] == 123.0).any()


def test_same_seeds_same_results_whatever_the_worker_count():
    B, T = 6, 5
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (T, B, 2)).astype(np.float32)
    seeds = rng.integers(0, 2**32, (T, B), dtype=np.uint32)
    resets = rng.random((T, B)) < 0.3
    outs = []
    for workers in (1, 2, 3):
        with HostPool(ToySimFactory(dim=2), B, num_workers=workers) as pool:
            assert pool.num_workers == workers
            traj = [pool.reset(seeds=seeds[0])["x"]]
            for t in range(T):
                traj.append(pool.step(actions[t], reset_mask=resets[t], seeds=seeds[t])["x"])
            outs.append(np.stack(traj))
    np.testing.assert_array_equal(outs[0], outs[1])
    np.testing.assert_array_equal(outs[0], outs[2])


def test_jax_step_inside_jit_and_scan_is_one_callback_per_step(pool2):
    import jax
    import jax.numpy as jnp

    B, T = 5, 12
    seeds = jnp.arange(B, dtype=jnp.uint32)
    actions = jax.random.uniform(jax.random.key(0), (T, B, 2), minval=-1, maxval=1)

    def body(carry, a):
        out = pool2.jax_step(a, jnp.zeros(B, bool), seeds)
        return carry + out["x"].sum(), (out["x"], out["t"])

    @jax.jit
    def run(actions):
        first = pool2.jax_step(jnp.zeros((B, 2)), jnp.ones(B, bool), seeds, jnp.zeros(B, bool))
        total, (xs, ts) = jax.lax.scan(body, jnp.float32(0), actions)
        return first["x"], xs, ts

    n0 = pool2.num_calls
    x0, xs, ts = jax.block_until_ready(run(actions))
    assert pool2.num_calls - n0 == T + 1
    n1 = pool2.num_calls
    jax.block_until_ready(run(actions))  # cached executable: same count again
    assert pool2.num_calls - n1 == T + 1
    assert np.asarray(ts)[:, 0].tolist() == list(range(1, T + 1))  # ordered: never reordered or elided
    # same as the plain Python loop
    x = pool2.reset(seeds=np.asarray(seeds))["x"]
    np.testing.assert_allclose(np.asarray(x0), x, rtol=1e-6)
    for t in range(T):
        x = pool2.step(np.asarray(actions[t]))["x"]
        np.testing.assert_allclose(np.asarray(xs[t]), x, rtol=1e-6)


def test_killed_worker_is_restarted_and_its_envs_flagged():
    B, said = 4, []
    with HostPool(ToySimFactory(dim=1, work_s=0.002), B, num_workers=2, step_timeout=20.0,
                  on_fault=said.append) as pool:
        assert pool.fault_summary() is None
        pool.reset(seeds=np.arange(B))
        for _ in range(3):
            pool.step(np.ones((B, 1)))
        victim = pool.worker_pids()[1]
        os.kill(victim, signal.SIGKILL)  # between two calls
        r = pool.step(np.ones((B, 1)), seeds=np.arange(B))
        assert r["restarted"].tolist() == [False, False, True, True]
        assert r["t"].tolist() == [4, 4, 0, 0]  # the restarted envs are fresh resets
        assert victim not in pool.worker_pids() and pool.num_restarts == 1
        assert said == ["host simulator worker 1 (envs 2..3) died (exit code -9); restarted, its envs reset "
                        "(1 fault(s) so far)"]
        r = pool.step(np.ones((B, 1)))
        assert not r["restarted"].any() and r["t"].tolist() == [5, 5, 1, 1]

        # killed while it is working on a call
        victim = pool.worker_pids()[0]
        threading.Timer(0.002, os.kill, (victim, signal.SIGKILL)).start()
        flagged = np.zeros(B, bool)
        for _ in range(20):
            flagged |= pool.step(np.ones((B, 1)))["restarted"]
        assert flagged.tolist() == [True, True, False, False]
        assert _wait_gone([victim]) == []
        assert len(said) == 2 and said[1].startswith("host simulator worker 0 (envs 0..1) died")  # once each
        assert pool.fault_summary() == "host simulators: 2 worker death(s), 0 hang(s), 2 restart(s)"
        assert pool.fault_counts() == {"worker_deaths": 2, "hangs": 0, "restarts": 2}  # summary.json's host_faults


def test_hung_worker_is_detected_within_the_timeout():
    B, said = 2, []
    with HostPool(ToySimFactory(dim=1), B, num_workers=2, step_timeout=1.0, on_fault=said.append) as pool:
        pool.step(np.ones((B, 1)))
        victim = pool.worker_pids()[0]
        os.kill(victim, signal.SIGSTOP)
        t0 = time.monotonic()
        r = pool.step(np.ones((B, 1)))
        assert time.monotonic() - t0 < 10.0
        assert r["restarted"].tolist() == [True, False]
        assert _wait_gone([victim]) == []
        assert said == ["host simulator worker 0 (envs 0..0) hung (no answer in 1 s); restarted, its envs reset "
                        "(1 fault(s) so far)"]
        assert pool.fault_summary() == "host simulators: 0 worker death(s), 1 hang(s), 1 restart(s)"


def test_simulator_exception_is_raised_with_its_traceback():
    with HostPool(_FailingFactory(dim=1), 2, num_workers=1) as pool:
        pool.step(np.ones((2, 1)))
        with pytest.raises(HostSimError, match="NaN action in env 1"):
            pool.step(np.array([[0.0], [np.nan]]))
        assert pool.step(np.ones((2, 1)))["t"].tolist() == [3, 2]  # the worker lives on


def test_factory_failure_is_reported_and_leaves_no_process():
    import psutil

    before = {p.pid for p in psutil.Process().children()}
    with pytest.raises(HostSimError, match="cannot build this simulator"):
        HostPool(_BrokenFactory(), 2, num_workers=2)
    assert {p.pid for p in psutil.Process().children() if not _gone(p.pid)} <= before


def test_a_worker_that_does_not_start_in_time_is_killed_and_reported():
    import psutil

    before = {p.pid for p in psutil.Process().children()}
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match="did not start within 1 s"):
        HostPool(_SlowFactory(), 1, num_workers=1, start_timeout=1.0)
    assert time.monotonic() - t0 < 15.0  # the 30 s build was not waited for
    assert {p.pid for p in psutil.Process().children() if not _gone(p.pid)} <= before


def test_no_worker_left_after_close():
    pool = HostPool(ToySimFactory(), 3, num_workers=3)
    pids = pool.worker_pids()
    assert len(pids) == 3 and not any(_gone(p) for p in pids)
    pool.close()
    pool.close()  # idempotent
    assert _wait_gone(pids, timeout=5.0) == []
    with pytest.raises(RuntimeError):
        pool.step()


_SCRIPT = textwrap.dedent(
    """
    import json, signal, sys, time, types
    # A shell without job control starts background jobs with SIGINT ignored, and the
    # test runner may be one: give this parent Ctrl-C as an interactive shell would.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    sys.path[:0] = [{root!r}, {tests!r}]
    stub = types.ModuleType("envs"); stub.__path__ = [{envs!r}]; sys.modules["envs"] = stub  # no JAX
    import numpy as np
    from envs.hostpool import HostPool
    from toysim import ToySimFactory
    pool = HostPool(ToySimFactory(work_s=0.001), 4, num_workers=2)
    print(json.dumps(pool.worker_pids()), flush=True)
    mode = sys.argv[1]
    if mode == "raise":
        raise RuntimeError("boom")
    if mode == "loop":
        while True:
            pool.step(np.ones((4, 2)))
    """
)


def _signal_status(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/status") as fh:
            return " ".join(line.split()[0] + line.split()[1] for line in fh
                            if line.startswith(("SigBlk", "SigIgn", "SigCgt")))
    except OSError:
        return "unknown"


@pytest.mark.parametrize("mode", ["exit", "raise", "sigint", "sigkill", "stopped"])
def test_no_orphans_when_the_parent_ends(mode):
    """`stopped`: the parent in its own session (setsid), one worker stopped (SIGSTOP, so it cannot
    poll for its parent), then the parent SIGKILLed: the kernel's parent-death signal ends it."""
    script = _SCRIPT.format(root=ROOT, envs=os.path.join(ROOT, "envs"), tests=os.path.join(ROOT, "tests"))
    proc = subprocess.Popen(
        [sys.executable, "-c", script, "loop" if mode in ("sigint", "sigkill", "stopped") else mode],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=mode == "stopped",
    )
    try:
        pids = json.loads(proc.stdout.readline())
        assert len(pids) == 2
        if mode == "sigint":
            time.sleep(0.2)
            proc.send_signal(signal.SIGINT)  # Ctrl-C
        elif mode == "stopped":
            os.kill(pids[0], signal.SIGSTOP)
            proc.kill()
        elif mode == "sigkill":
            time.sleep(0.2)
            proc.kill()  # no atexit, no finalizer: the workers must notice on their own
        status = _signal_status(proc.pid)
        try:
            proc.wait(timeout=60)  # generous: a loaded 2-core machine once took > 20 s here
        except subprocess.TimeoutExpired:
            proc.kill()
            pytest.fail(f"the parent outlived {mode} by 60 s; its signal masks: {status}; "
                        f"its stderr:\n{proc.stderr.read()[-3000:]}")
    finally:
        if proc.poll() is None:
            proc.kill()
    if mode == "exit":
        assert proc.returncode == 0, proc.stderr.read()
    left = _wait_gone(pids, timeout=10.0)
    for pid in left:  # leave no stopped orphan behind on failure
        os.kill(pid, signal.SIGKILL)
    assert left == []
