"""A deterministic toy simulator for the host-pool tests: x <- 0.9 x + a, reset
x ~ U[-1, 1] from the seed. Imported by pool workers by module name, so it
lives in a module of its own."""

from __future__ import annotations

import time

import numpy as np


class _ToySim:
    def __init__(self, index: int, dim: int, work_s: float):
        self.index, self.dim, self.work_s = index, dim, work_s
        self.x = np.zeros(dim, np.float32)
        self.t = 0

    def reset(self, seed: int):
        rng = np.random.default_rng(seed)
        self.x = rng.uniform(-1.0, 1.0, self.dim).astype(np.float32)
        self.t = 0
        return {"x": self.x, "t": self.t, "index": self.index}

    def step(self, action):
        if self.work_s > 0:  # emulate an expensive simulator
            end = time.perf_counter() + self.work_s
            while time.perf_counter() < end:
                pass
        self.x = (0.9 * self.x + np.asarray(action, np.float32)).astype(np.float32)
        self.t += 1
        return {"x": self.x, "t": self.t, "index": self.index}


class ToySimFactory:
    """A deterministic linear toy simulator (x ← 0.9 x + a; reset x ~ U[-1,1] from the seed).

    For tests and for measuring the pool's own overhead; `work_s` busy-waits
    that long per step to emulate simulator cost.
    """

    def __init__(self, dim: int = 2, work_s: float = 0.0):
        self.dim, self.work_s = dim, work_s
        self.action_shape = (dim,)
        self.action_dtype = np.float32
        self.result_spec = {"x": ((dim,), np.float32), "t": ((), np.int32), "index": ((), np.int32)}

    def __call__(self, index: int) -> _ToySim:
        return _ToySim(index, self.dim, self.work_s)
