"""C MuJoCo physics for the Panda tasks: a batch of scenes stepped on host
threads behind ONE host call per control step (an FFI target, `envs.host_ffi`).

The simulation state stays in JAX (`State.sim`: ``qpos``, ``qvel``,
``qacc_warmstart``, float32), so the env is as pure, checkpointable and
deterministic as the MJX one: the callback loads the given states into a
`mujoco.batch.Batch`, runs ``mj_step`` ``substeps`` times with the joint
targets held in ``ctrl`` (as the MJX path holds them), and returns the new
states plus the position-stage kinematics the tasks read (``site_xpos``,
``xaxis``, ``xanchor``), current at the new state. Where the scene has the table top's
springs (`envs.panda.springs`), it steps one ``mj_step`` at a time and applies them
before each from the kinematics at its state, as the MJX path does inside its forward.
Nothing persists between calls but scratch memory: every input the step reads is written
on each call.

Why `mujoco.batch` rather than `mujoco.rollout`: rollout returns neither the
constraint solver's warm start after the last substep nor kinematics at the
final state; the batch does both (``stage=mjSTAGE_POS``), threads across
simulations with the GIL released, and is bit-identical to a loop over one
``MjData`` per simulation at any thread count. Its bare stepping costs what
rollout's does; the position stage adds ~10 % (1024 envs, 2-core CPU).

Under `jax.vmap` (one env lifted to a batch, then maybe over seeds) the
call is made once with every leading axis (``vmap_method="broadcast_all"``) and
flattens them into one batch of simulations. It reads XLA's input buffer and
writes the output buffer in place: `jax.pure_callback` would cost ~300 µs more
per control step on a 2-core CPU (its arguments are made JAX arrays first).
"""

from __future__ import annotations

import collections
import dataclasses
import os
import threading
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import host_ffi

# Batches kept per simulation count (training, evaluation and tests use a few sizes).
_MAX_CACHED = 8


class HostKinematics(NamedTuple):
    """The fields of an `mjx.Data` the tasks read after a control step."""

    qpos: jax.Array  # [nq]
    qvel: jax.Array  # [nv]
    site_xpos: jax.Array  # [nsite, 3]
    xaxis: jax.Array  # [njnt, 3]
    xanchor: jax.Array  # [njnt, 3]


@dataclasses.dataclass(frozen=True)
class _Layout:
    """Column slices of the packed callback input and output (one array each
    way: a callback's cost grows with its number of arguments)."""

    nq: int
    nv: int
    nu: int
    nsite: int
    njnt: int

    @property
    def n_in(self) -> int:  # qpos, qvel, qacc_warmstart, ctrl
        return self.nq + 2 * self.nv + self.nu

    @property
    def n_out(self) -> int:  # qpos, qvel, qacc_warmstart, site_xpos, xaxis, xanchor
        return self.nq + 2 * self.nv + 3 * self.nsite + 6 * self.njnt

    def split(self, packed, sizes):
        out, c = [], 0
        for n in sizes:
            out.append(packed[..., c : c + n])
            c += n
        return out

    def split_in(self, packed):
        return self.split(packed, (self.nq, self.nv, self.nv, self.nu))

    def split_out(self, packed):
        return self.split(packed, (self.nq, self.nv, self.nv, 3 * self.nsite, 3 * self.njnt, 3 * self.njnt))


class _Sims:
    """A `mujoco.batch.Batch` of n simulations and its bound fields."""

    def __init__(self, model, n: int, threads: int):
        import mujoco
        from mujoco import batch

        self.batch = batch.Batch(model, nsim=n, nthread=min(n, threads))
        b = self.batch
        self.inputs = (b.bind("qpos"), b.bind("qvel"), b.bind("qacc_warmstart"), b.bind("ctrl"))
        self.time = b.bind("time")
        self.outputs = (b.bind("qpos"), b.bind("qvel"), b.bind("qacc_warmstart"),
                        b.bind("site_xpos"), b.bind("xaxis"), b.bind("xanchor"))
        self.qfrc_applied = b.bind("qfrc_applied")
        self.stage = mujoco.mjtStage.mjSTAGE_POS.value


def host_call_for(platform: str) -> str:
    """How XLA calls the host step in a program on `platform`: an FFI target in CPU programs
    (where this jaxlib runs them); pure_callback, which moves the data to the host and back,
    under an accelerator (docs/devices.md)."""
    return "ffi" if platform == "cpu" and host_ffi.available() else "pure_callback"


class HostPhysics:
    """`advance(sim, ctrl)`: one control step of `substeps` C MuJoCo steps."""

    def __init__(self, mj_model, substeps: int, threads: int = 0, springs=None):
        if threads < 0:
            raise ValueError(f"panda: mujoco_threads must be >= 0 (0: one per CPU), got {threads}")
        self.model = mj_model
        self.substeps = int(substeps)
        self.springs = springs  # the table top's (envs.panda.springs.TableSprings), or None
        self.threads = threads or os.cpu_count() or 1
        m = mj_model
        self.layout = _Layout(m.nq, m.nv, m.nu, m.nsite, m.njnt)
        self._sims: collections.OrderedDict[int, _Sims] = collections.OrderedDict()
        # A Batch must not be called from two threads at once; XLA may run
        # independent calls concurrently.
        self._lock = threading.Lock()
        self.host_call = host_call_for(jax.default_backend())
        if self.host_call == "ffi":
            self._target = host_ffi.register(lambda packed, out: self.host_step(packed, out))

    def _get(self, n: int) -> _Sims:
        sims = self._sims.get(n)
        if sims is None:
            sims = self._sims[n] = _Sims(self.model, n, self.threads)
            if len(self._sims) > _MAX_CACHED:
                self._sims.popitem(last=False)
        self._sims.move_to_end(n)
        return sims

    def host_step(self, packed: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """[..., n_in] float32 -> [..., n_out] float32, any leading axes (into `out` if given)."""
        packed = np.asarray(packed)
        lead = packed.shape[:-1]
        flat = packed.reshape(-1, self.layout.n_in)
        n = flat.shape[0]
        result = np.empty((*lead, self.layout.n_out), np.float32) if out is None else out
        out = result.reshape(n, self.layout.n_out)  # a view: rows are written in place
        if n == 0:
            return result
        with self._lock:
            sims = self._get(n)
            for view, value in zip(sims.inputs, self.layout.split_in(flat)):
                view[...] = value
            sims.time[...] = 0.0  # unused by the physics; keeps every call's rows alike
            self._advance(sims)
            c = 0
            for view in sims.outputs:
                w = int(np.prod(view.shape[1:]))
                out[:, c : c + w] = view.reshape(n, w)
                c += w
        return result

    def _advance(self, sims: _Sims) -> None:
        """`substeps` mj_steps, the table top's springs applied before each from the kinematics at
        its state (each step then computes the position stage at its new state), on the scenes
        where one is below the table top (elsewhere their force is zero)."""
        if self.springs is None:
            sims.batch.step(nstep=self.substeps, stage=sims.stage)
            return
        _, qvel, _, site, axis, anchor = sims.outputs
        sims.batch.forward(stage=sims.stage)
        for _ in range(self.substeps):
            pressed = self.springs.pressed(site)
            sims.qfrc_applied[:, :7] = 0.0
            if pressed.any():
                sims.qfrc_applied[pressed, :7] = self.springs.qfrc(np, site[pressed], qvel[pressed], axis[pressed],
                                                                   anchor[pressed])
            sims.batch.step(nstep=1, stage=sims.stage)

    def advance(self, sim: dict, ctrl: jax.Array):
        """One env's (vmappable) control step: returns (new sim, `HostKinematics`)."""
        L = self.layout
        packed = jnp.concatenate([sim["qpos"], sim["qvel"], sim["qacc_warmstart"], ctrl]).astype(jnp.float32)
        if self.host_call == "ffi":
            result = host_ffi.call(self._target, packed, (L.n_out,))
        else:
            result = jax.pure_callback(self.host_step, jax.ShapeDtypeStruct((L.n_out,), jnp.float32), packed,
                                       vmap_method="broadcast_all")
        qpos, qvel, warm, site, axis, anchor = L.split_out(result)
        new = {"qpos": qpos, "qvel": qvel, "qacc_warmstart": warm}
        kin = HostKinematics(qpos, qvel, site.reshape(L.nsite, 3), axis.reshape(L.njnt, 3), anchor.reshape(L.njnt, 3))
        return new, kin
