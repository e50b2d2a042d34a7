"""The worker side of `envs.hostpool`: what runs in each simulator process, and the wire format.

The parent and its workers share one memory block laid out by `layout` (numpy views on both
sides, `views`); a pipe per worker carries a few bytes of signalling, each message one of the
kinds below, then (for a step and its answer) an 8-byte call tag. This module imports nothing
of the package but numpy, so a worker starts in ~0.3 s.
"""

from __future__ import annotations

import mmap
import os
import pickle
import sys
import traceback
from collections.abc import Mapping
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

# The worker protocol's message kinds (the first byte of each message on a worker's pipe).
READY = b"R"  # worker -> parent: its simulators are built (and reset, on a restart)
STEP = b"S"  # parent -> worker: reset and step its slice as the shared block says; + tag
DONE = b"D"  # worker -> parent: the slice's results are in the block; + tag
ERROR = b"E"  # worker -> parent: a simulator raised; + tag + the traceback
QUIT = b"Q"  # parent -> worker: close the simulators and exit
TAG = 8  # bytes of the call tag after STEP, DONE and ERROR

ALIGN = 64
INPUTS = ("actions", "seeds", "reset_mask", "step_mask")


def layout(num_envs: int, action_shape, action_dtype, result_spec) -> tuple[dict, int]:
    """name -> (offset, shape, dtype) for every array in the shared block."""
    fields = {
        "actions": ((num_envs, *action_shape), np.dtype(action_dtype)),
        "seeds": ((num_envs,), np.dtype(np.uint32)),
        "reset_mask": ((num_envs,), np.dtype(np.bool_)),
        "step_mask": ((num_envs,), np.dtype(np.bool_)),
    }
    for name, (shape, dtype) in result_spec.items():
        if name in fields or name == "restarted":
            raise ValueError(f"HostPool: result field name {name!r} is reserved")
        fields["r:" + name] = ((num_envs, *tuple(shape)), np.dtype(dtype))
    layout, offset = {}, 0
    for name, (shape, dtype) in fields.items():
        layout[name] = (offset, shape, dtype.str)
        nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        offset += -(-max(nbytes, 1) // ALIGN) * ALIGN
    return layout, max(offset, ALIGN)


def views(buf, layout) -> dict[str, np.ndarray]:
    """{name: numpy view} of the block `buf` laid out by `layout`."""
    out = {}
    for name, (offset, shape, dtype) in layout.items():
        count = int(np.prod(shape, dtype=np.int64))
        out[name] = np.frombuffer(buf, dtype=np.dtype(dtype), count=count, offset=offset).reshape(shape)
    return out


# Runs as `python -c BOOT <host_worker.py> <package> <package dir> <conn fd> <mem fd> <parent pid>`.
# A stub package module lets `envs.host_worker` and the factory's module (e.g.
# `envs.vvc.jsbsim_sim`) import without executing `envs/__init__.py`.
BOOT = r"""
import os, signal, sys, types, importlib.util
signal.signal(signal.SIGINT, signal.SIG_IGN)
if sys.platform.startswith("linux"):  # killed with the parent, even when stopped (SIGSTOP) or in a new session
    import ctypes
    ctypes.CDLL(None).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    if os.getppid() != int(sys.argv[6]):  # the parent died before prctl
        sys.exit(0)
path, pkg, pkg_dir = sys.argv[1], sys.argv[2], sys.argv[3]
if pkg:
    stub = types.ModuleType(pkg)
    stub.__path__ = [pkg_dir]
    stub.__package__ = pkg
    sys.modules[pkg] = stub
    mod = importlib.import_module(pkg + ".host_worker")
else:
    spec = importlib.util.spec_from_file_location("_host_worker", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
mod.worker_main(int(sys.argv[4]), int(sys.argv[5]), int(sys.argv[6]))
"""


def worker_main(conn_fd: int, mem_fd: int, parent_pid: int) -> None:
    """A worker process: build the slice's simulators, say READY, then serve STEP calls."""
    conn = Connection(conn_fd)
    try:
        payload = pickle.loads(conn.recv_bytes())
    except EOFError:
        return
    for p in reversed(payload["sys_path"]):
        if p not in sys.path:
            sys.path.insert(0, p)
    mm = mmap.mmap(mem_fd, payload["size"])
    os.close(mem_fd)
    block = views(mm, payload["layout"])
    lo, hi = payload["slice"]
    result_names = [n[2:] for n in payload["layout"] if n.startswith("r:")]
    sims = []
    try:
        try:
            factory = pickle.loads(payload["factory"])
            sims = [factory(i) for i in range(lo, hi)]
            if payload["initial_reset"]:
                seeds = block["seeds"]
                for j, i in enumerate(range(lo, hi)):
                    _write_result(block, result_names, i, sims[j].reset(int(seeds[i])))
        except BaseException:
            conn.send_bytes(ERROR + bytes(TAG) + traceback.format_exc().encode())
            return
        conn.send_bytes(READY)
        _serve(conn, block, sims, (lo, hi), result_names, parent_pid)
    finally:
        for sim in sims:
            close = getattr(sim, "close", None)
            if close is not None:
                try:
                    close()
                except Exception:
                    pass
        del block
        try:
            mm.close()
        except BufferError:
            pass


def _write_result(views, names, i, result: Mapping[str, Any]) -> None:
    """Env i's result row into the block (the fields `names`)."""
    for name in names:
        views["r:" + name][i] = result[name]


def _serve(conn, views, sims, bounds: tuple, names, parent_pid) -> None:
    """Answer STEP calls for the envs [lo, hi) = `bounds` until QUIT, EOF or the parent's death."""
    (lo, hi), (actions, seeds) = bounds, (views["actions"], views["seeds"])
    reset_mask, step_mask = views["reset_mask"], views["step_mask"]
    while True:
        # Poll with a timeout so an orphaned worker notices its parent is gone
        # even if some other process still holds the parent's end of the pipe.
        if not conn.poll(0.5):
            if os.getppid() != parent_pid:
                return
            continue
        try:
            msg = conn.recv_bytes()
        except (EOFError, OSError):
            return
        kind, seq = msg[:1], msg[1:1 + TAG]
        if kind == QUIT:
            return
        if kind != STEP:
            continue
        try:
            for j, i in enumerate(range(lo, hi)):
                res = None
                if reset_mask[i]:
                    res = sims[j].reset(int(seeds[i]))
                if step_mask[i]:
                    res = sims[j].step(actions[i])
                if res is not None:
                    _write_result(views, names, i, res)
            reply = DONE + seq
        except Exception:
            reply = ERROR + seq + traceback.format_exc().encode()
        try:
            conn.send_bytes(reply)
        except (BrokenPipeError, OSError):
            return
