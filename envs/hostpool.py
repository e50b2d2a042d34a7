"""A pool of host simulators in worker processes, behind ONE batched call per step.

Why processes: simulators such as JSBSim hold the GIL, so threads do not run
them in parallel. Each worker process owns a contiguous slice of the batch;
actions, masks, seeds and results live in one shared-memory block (numpy views
on both sides) and a pipe per worker only carries a few bytes of signalling.

Inside a jitted loop the whole pool is one `io_callback(ordered=True)` per step
(`HostPool.jax_step`): ordered, so XLA never elides, duplicates or reorders it
inside `lax.scan`. A per-env (vmapped) callback would cost ~0.1 ms per env.

Host simulator protocol (what `factory(env_index)` returns, in the worker):

    sim.reset(seed: int) -> Mapping[str, array-like]   # the fields of `result_spec`
    sim.step(action: np.ndarray) -> Mapping[str, array-like]
    sim.close()                                          # optional

Per call, env i is first reset (if `reset_mask[i]`, with `seeds[i]`), then
stepped (if `step_mask[i]`); its result row is what the last of the two
returned. Rows of envs neither reset nor stepped keep their previous values.
The factory must be picklable by reference to an importable module (not a
class defined in a script's `__main__`), and declares what the pool carries:
`action_shape`, `result_spec` and (default float32) `action_dtype` attributes.

Determinism: workers hold no rng; every reset gets its seed from the caller,
per env, so results do not depend on the worker count.

Faults: a worker that dies (EOF on its pipe) or hangs (no answer within
`step_timeout`) is killed, restarted, its envs reset (with this call's seeds)
and flagged in the result's `restarted` bool array. Each fault is said once, in
one line (`on_fault`, stderr by default), and counted (`faults`, `fault_summary`
for the end of a run). A Python exception inside a
simulator is not a fault of the process: it is re-raised here as
`HostSimError` with the worker's traceback.

Workers are plain `python -c` processes (not `multiprocessing`), so they neither
re-import the parent's `__main__` (train.py) nor this package's `__init__`
(which imports JAX): a worker starts in ~0.3 s with ~30 MB instead of seconds
and ~180 MB. They ignore SIGINT (Ctrl-C reaches the parent, whose shutdown
stops them), and exit on their own when the parent dies (EOF on the pipe, or
a changed parent pid). The parent closes them on `close()`, on garbage
collection and at interpreter exit (weakref finalizer, which runs at exit).
"""

from __future__ import annotations

import mmap
import os
import pickle
import queue
import subprocess
import sys
import threading
import time
import weakref
from collections.abc import Callable, Mapping
from multiprocessing.connection import Connection, Pipe, wait
from typing import Any

import numpy as np

from envs import host_worker
from envs.host_worker import ERROR, QUIT, READY, STEP, TAG

__all__ = ["HostPool", "HostSimError", "fault_counts", "fault_line", "split_slices"]



class HostSimError(RuntimeError):
    """A host simulator raised inside a worker (its traceback is in the message)."""


def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def fault_counts(pools) -> dict | None:
    """The faults of `pools` (HostPools) added up: {"worker_deaths", "hangs", "restarts"}; None if
    there was none."""
    died, hung = (sum(p.faults[k] for p in pools) for k in ("died", "hung"))
    if not died + hung:
        return None
    return {"worker_deaths": died, "hangs": hung, "restarts": sum(p.num_restarts for p in pools)}


def fault_line(counts: dict | None) -> str | None:
    """`fault_counts` in a line; None for None."""
    if counts is None:
        return None
    return (f"host simulators: {counts['worker_deaths']} worker death(s), {counts['hangs']} hang(s), "
            f"{counts['restarts']} restart(s)")


def _exit_code(proc: subprocess.Popen | None) -> int | None:
    """A dead worker's exit status (its pipe closes an instant before it is reaped); None if unknown."""
    try:
        return None if proc is None else proc.wait(timeout=1.0)
    except subprocess.TimeoutExpired:
        return None


def split_slices(num_envs: int, num_workers: int) -> list[tuple[int, int]]:
    """Contiguous, near-equal slices [lo, hi) of the batch, one per worker."""
    bounds = np.linspace(0, num_envs, num_workers + 1).round().astype(int)
    return [(int(bounds[i]), int(bounds[i + 1])) for i in range(num_workers)]


# ----------------------------------------------------------------------------- shared block


class _SharedBlock:
    """Anonymous shared memory handed to workers as a file descriptor.

    Linux: memfd (no name, nothing to unlink, cannot leak even if every process
    is SIGKILLed). Elsewhere: multiprocessing.shared_memory, whose resource
    tracker unlinks the segment if this process dies without closing it.
    """

    def __init__(self, size: int):
        self.size = size
        self._shm = None
        if hasattr(os, "memfd_create"):
            self.fd = os.memfd_create("msr-hostpool")
            os.ftruncate(self.fd, size)
        else:  # pragma: no cover - macOS
            from multiprocessing import shared_memory

            self._shm = shared_memory.SharedMemory(create=True, size=size)
            self.fd = self._shm._fd
        self.mm = mmap.mmap(self.fd, size)

    def close(self):
        try:
            self.mm.close()
        except BufferError:  # a view is still alive somewhere; the OS frees it at exit
            return
        if self._shm is not None:  # pragma: no cover
            self._shm.close()
            self._shm.unlink()
        else:
            os.close(self.fd)


# ----------------------------------------------------------------------------- parent side


class _Spawner:
    """Starts every worker from one thread that lives as long as the process. Linux sends the
    parent-death signal when the *thread* that started a child ends, and a respawn may come from
    one of XLA's callback threads, which come and go."""

    def __init__(self):
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        threading.Thread(target=self._serve, name="hostpool-spawner", daemon=True).start()

    def _serve(self):
        while True:
            fn, box, done = self._jobs.get()
            try:
                box.append((True, fn()))
            except BaseException as err:  # handed to the caller
                box.append((False, err))
            done.set()

    def run(self, fn):
        box, done = [], threading.Event()
        self._jobs.put((fn, box, done))
        done.wait()
        ok, value = box[0]
        if not ok:
            raise value
        return value


_SPAWNER: _Spawner | None = None
_SPAWNER_LOCK = threading.Lock()


def _spawner() -> _Spawner:
    global _SPAWNER
    with _SPAWNER_LOCK:
        if _SPAWNER is None:
            _SPAWNER = _Spawner()
        return _SPAWNER


class _Worker:
    __slots__ = ("index", "lo", "hi", "proc", "conn")

    def __init__(self, index, lo, hi):
        self.index, self.lo, self.hi = index, lo, hi
        self.proc: subprocess.Popen | None = None
        self.conn: Connection | None = None


_POLL_S = 0.25  # longest single wait on a worker's pipe


class _Resources:
    """Everything that must be released; referenced by the finalizer, not the pool."""

    def __init__(self, block: _SharedBlock):
        self.block = block
        self.workers: list[_Worker] = []
        self.views: dict[str, np.ndarray] = {}
        self.closed = False

    def kill_worker(self, w: _Worker, graceful: bool = False, timeout: float = 2.0) -> None:
        if w.conn is not None and graceful:
            try:
                w.conn.send_bytes(QUIT)
            except (OSError, ValueError):
                pass
        if w.proc is not None:
            try:
                w.proc.wait(timeout=timeout if graceful else 0.0)
            except subprocess.TimeoutExpired:
                w.proc.kill()
                try:
                    w.proc.wait(timeout=5.0)
                except subprocess.TimeoutExpired:  # pragma: no cover - unkillable (D state)
                    pass
        if w.conn is not None:
            try:
                w.conn.close()
            except OSError:
                pass
        w.proc, w.conn = None, None

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for w in self.workers:  # ask all first, then wait: they quit in parallel
            if w.conn is not None:
                try:
                    w.conn.send_bytes(QUIT)
                except (OSError, ValueError):
                    pass
        for w in self.workers:
            self.kill_worker(w, graceful=True)
        self.views.clear()
        self.block.close()


def _worker_package() -> tuple[str, str]:
    """('envs', '/path/to/envs') when the worker module is imported as envs.host_worker; ('', '')
    standalone."""
    if "." not in host_worker.__name__:
        return "", ""
    return host_worker.__name__.split(".")[0], os.path.dirname(os.path.abspath(host_worker.__file__))


class HostPool:
    """`num_envs` host simulators split over `num_workers` processes.

    Args:
      factory: picklable callable `factory(env_index) -> sim` (see module doc).
      num_envs: batch size B.
      num_workers: processes (default `os.cpu_count()`, at most B).
      (The factory's `action_shape`, `action_dtype` and `result_spec` = `{name: (shape, dtype)}`
      per env: 4-byte dtypes (float32, int32, uint32) or bool, so one uint32 block carries them all.)
      step_timeout: seconds a worker may take for one call before it is
        declared hung, killed and restarted.
      start_timeout: seconds a worker may take to build its simulators.
      max_restarts: consecutive failed restarts of one worker before giving up.
      worker_env: extra environment variables for the workers.
      on_fault: called with one line for each worker death or hang (default: printed on stderr).
    """

    def __init__(
        self,
        factory: Callable[[int], Any],
        num_envs: int,
        *,
        num_workers: int | None = None,
        step_timeout: float = 60.0,
        start_timeout: float = 300.0,
        max_restarts: int = 3,
        worker_env: Mapping[str, str] | None = None,
        on_fault: Callable[[str], None] | None = None,
    ):
        if num_envs <= 0:
            raise ValueError(f"HostPool: num_envs must be > 0, got {num_envs}")
        num_workers = (os.cpu_count() or 1) if num_workers is None else int(num_workers)
        if num_workers <= 0:
            raise ValueError(f"HostPool: num_workers must be > 0, got {num_workers}")
        self.num_envs = int(num_envs)
        self.num_workers = min(num_workers, self.num_envs)
        self.action_shape = tuple(factory.action_shape)
        self.action_dtype = np.dtype(getattr(factory, "action_dtype", np.float32))
        self.result_spec = {k: (tuple(s), np.dtype(d)) for k, (s, d) in factory.result_spec.items()}
        for name, (_, dtype) in [("action", ((), self.action_dtype)), *self.result_spec.items()]:
            if dtype.itemsize != 4 and dtype != np.bool_:
                raise ValueError(f"HostPool: {name} must be a 4-byte or bool dtype, got {dtype}")
        self.step_timeout = float(step_timeout)
        self.start_timeout = float(start_timeout)
        self.max_restarts = int(max_restarts)
        self.slices = split_slices(self.num_envs, self.num_workers)
        self.num_calls = 0  # completed step() calls (one per host callback)
        self.num_restarts = 0
        self.faults = {"died": 0, "hung": 0}
        self.on_fault = on_fault or _say
        self._factory_bytes = pickle.dumps(factory)
        self._worker_env = {**os.environ, **(worker_env or {})}
        self._lock = threading.Lock()
        self._seq = 0
        self._inflight: dict[int, bytes] = {}  # worker index -> tag of its unanswered call

        self._layout, size = host_worker.layout(self.num_envs, self.action_shape, self.action_dtype, self.result_spec)
        block = _SharedBlock(size)
        self._res = _Resources(block)
        self._res.views = host_worker.views(block.mm, self._layout)
        self._finalizer = weakref.finalize(self, _Resources.close, self._res)
        try:
            self._res.workers = [_Worker(k, lo, hi) for k, (lo, hi) in enumerate(self.slices)]
            for w in self._res.workers:  # start all, then wait: they build in parallel
                self._launch(w, initial_reset=False)
            for w in self._res.workers:
                self._await_ready(w)
        except BaseException:
            self.close()
            raise

    # -- lifecycle

    def _launch(self, w: _Worker, initial_reset: bool) -> None:
        parent_end, child_end = Pipe(duplex=True)
        pkg, pkg_dir = _worker_package()
        fd_c, fd_m = child_end.fileno(), self._res.block.fd
        here = os.path.abspath(host_worker.__file__)
        cmd = [sys.executable, "-c", host_worker.BOOT, here, pkg, pkg_dir, str(fd_c), str(fd_m), str(os.getpid())]
        try:
            w.proc = _spawner().run(lambda: subprocess.Popen(cmd, pass_fds=(fd_c, fd_m), env=self._worker_env,
                                                              close_fds=True))
        finally:
            child_end.close()
        w.conn = parent_end
        payload = {
            "sys_path": [p for p in sys.path if p],
            "size": self._res.block.size,
            "layout": self._layout,
            "slice": (w.lo, w.hi),
            "factory": self._factory_bytes,
            "initial_reset": initial_reset,
        }
        try:
            w.conn.send_bytes(pickle.dumps(payload))
        except OSError:
            pass  # it died at once: _await_ready reports it

    def _await_ready(self, w: _Worker) -> None:
        deadline = time.monotonic() + self.start_timeout
        while not w.conn.poll(_POLL_S):  # short polls, as in _collect, so Ctrl-C is not held up
            if time.monotonic() >= deadline:
                self._res.kill_worker(w)
                raise RuntimeError(f"HostPool: worker {w.index} did not start within {self.start_timeout:.0f} s")
        try:
            msg = w.conn.recv_bytes()
        except (EOFError, OSError):
            code = w.proc.wait() if w.proc is not None else None
            self._res.kill_worker(w)
            raise RuntimeError(f"HostPool: worker {w.index} died while starting (exit code {code})") from None
        if msg[:1] != READY:
            self._res.kill_worker(w)
            raise HostSimError(f"HostPool: worker {w.index} failed to build its simulators:\n{msg[1 + TAG:].decode()}")

    def _restart(self, w: _Worker) -> None:
        """Kill (if needed) and relaunch worker `w`; its envs are reset with the current seeds."""
        for attempt in range(self.max_restarts):
            self._res.kill_worker(w)
            try:
                self._launch(w, initial_reset=True)
                self._await_ready(w)
                self.num_restarts += 1
                return
            except RuntimeError:
                if attempt == self.max_restarts - 1:
                    raise

    def close(self) -> None:
        """Stop all workers and release the shared memory (idempotent)."""
        self._finalizer()

    @property
    def closed(self) -> bool:
        return self._res.closed

    def worker_pids(self) -> list[int]:
        return [w.proc.pid for w in self._res.workers if w.proc is not None]

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- stepping

    def step(self, actions=None, reset_mask=None, seeds=None, step_mask=None) -> dict[str, np.ndarray]:
        """One batched call: reset where `reset_mask`, then step where `step_mask`.

        Defaults: no resets, step everywhere, seeds 0. Returns fresh copies of
        the result arrays plus `restarted` (bool [B]): envs whose worker was
        restarted during this call (their rows are fresh resets).
        """
        B = self.num_envs
        with self._lock:
            if self._res.closed:
                raise RuntimeError("HostPool: step() after close()")
            stale = self._drain()  # before touching the inputs
            v = self._res.views
            if actions is None:
                v["actions"][...] = 0
            else:
                np.copyto(v["actions"], np.asarray(actions).reshape(v["actions"].shape), casting="unsafe")
            v["reset_mask"][...] = False if reset_mask is None else np.asarray(reset_mask, bool).reshape(B)
            v["step_mask"][...] = True if step_mask is None else np.asarray(step_mask, bool).reshape(B)
            if seeds is None:
                v["seeds"][...] = 0
            else:
                np.copyto(v["seeds"], np.asarray(seeds).reshape(B), casting="unsafe")
            restarted = np.zeros(B, bool)
            for w, why in self._call_workers(stale):
                code = _exit_code(w.proc) if why == "died" else None
                self._restart(w)
                restarted[w.lo : w.hi] = True
                self._report_fault(w, why, code)
            self.num_calls += 1
            out = {name: v["r:" + name].copy() for name in self.result_spec}
            out["restarted"] = restarted
            return out

    def _report_fault(self, w: _Worker, why: str, code: int | None) -> None:
        """One line for a worker fault, its count kept for `fault_summary`."""
        self.faults[why] += 1
        what = (f"died (exit code {code})" if why == "died" and code is not None else why if why == "died"
                else f"hung (no answer in {self.step_timeout:g} s)")
        self.on_fault(f"host simulator worker {w.index} (envs {w.lo}..{w.hi - 1}) {what}; restarted, its envs "
                      f"reset ({self.faults['died'] + self.faults['hung']} fault(s) so far)")

    def fault_counts(self) -> dict | None:
        """What the workers' faults came to (`fault_counts`); None if there was none."""
        return fault_counts([self])

    def fault_summary(self) -> str | None:
        """The same in a line."""
        return fault_line(self.fault_counts())

    def _call_workers(self, failed: list) -> list[tuple[_Worker, str]]:
        """Signal every worker (but the `failed`), wait for all; return those that died or hung, and which."""
        self._seq += 1
        tag = self._seq.to_bytes(TAG, "little")
        busy = {w.index for w, _ in failed}
        for w in self._res.workers:
            if w.index in busy:
                continue
            try:
                w.conn.send_bytes(STEP + tag)
                self._inflight[w.index] = tag
            except (OSError, ValueError):
                failed.append((w, "died"))
        return failed + self._collect()

    def _collect(self) -> list[tuple[_Worker, str]]:
        """Wait for the answers to the calls in flight (at most `step_timeout`).

        Answers carry the call's tag, so an answer to an earlier call that was
        interrupted (Ctrl-C while waiting) is recognised and dropped.
        """
        workers = self._res.workers
        failed, errors = [], []
        deadline = time.monotonic() + self.step_timeout
        while self._inflight:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                break  # the rest are hung
            conns = {workers[k].conn: workers[k] for k in self._inflight}
            # Short waits: a Ctrl-C that the kernel handed to another thread is only
            # raised when this thread runs Python again, so never block for long.
            ready = wait(list(conns), timeout=min(remaining, _POLL_S))
            if not ready:
                continue
            for conn in ready:
                w = conns[conn]
                try:
                    msg = conn.recv_bytes()
                except (EOFError, OSError):
                    del self._inflight[w.index]
                    failed.append((w, "died"))
                    continue
                if msg[1:1 + TAG] != self._inflight[w.index]:
                    continue  # stale answer
                del self._inflight[w.index]
                if msg[:1] == ERROR:
                    errors.append(f"worker {w.index} (envs {w.lo}..{w.hi - 1}):\n{msg[1 + TAG:].decode()}")
        for k in list(self._inflight):
            failed.append((workers[k], "hung"))
            del self._inflight[k]
        if errors:
            raise HostSimError("host simulator raised:\n" + "\n".join(errors))
        return failed

    def _drain(self) -> list[tuple[_Worker, str]]:
        """Finish calls left in flight by an interrupted step before touching the inputs."""
        return self._collect() if self._inflight else []

    def reset(self, seeds=None, mask=None) -> dict[str, np.ndarray]:
        """Reset (all, or where `mask`) without stepping."""
        mask = np.ones(self.num_envs, bool) if mask is None else mask
        return self.step(None, reset_mask=mask, seeds=seeds, step_mask=np.zeros(self.num_envs, bool))

    def jax_step(self, actions, reset_mask, seeds, step_mask=None) -> dict:
        """`step` as ONE ordered host callback, usable inside jit / lax.scan (`envs.host_bridge`)."""
        from envs.host_bridge import jax_step

        return jax_step(self, actions, reset_mask, seeds, step_mask)
