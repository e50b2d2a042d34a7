"""JAX's persistent compilation cache, on by default for train.py and reproduce.

A second run of the same shapes then loads its executables, every one however small,
instead of compiling them (executables holding host callbacks, i.e. the C MuJoCo backend and the VVC
pool, are never cached by JAX). `JAX_COMPILATION_CACHE_DIR`, when set, wins.

XLA:GPU's per-fusion autotuning results are kept in it too (JAX's default for
`jax_persistent_cache_enable_xla_caches`): a program that changed but whose fusions did not
skips their autotuning, 3.4-4.0 s of a Reach chunk's 18-20 s XLA compile on one H100
(benchmarks/results/compile_time-*-reach-nvidia-h100-80gb-hbm3-compile-flags.json).
"""

from __future__ import annotations

import os
from pathlib import Path


def default_dir() -> Path:
    """`$XDG_CACHE_HOME/msr-jax/xla`, or `~/.cache/msr-jax/xla`."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "msr-jax" / "xla"


def enable(on: bool = True) -> str | None:
    """Turn the cache on (or, with `on=False`, off) for this process; returns its dir."""
    import jax

    if not on:
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    path = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(default_dir())
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # an unwritable home: run without the cache rather than fail
    jax.config.update("jax_compilation_cache_dir", path)
    # Every program, the small ones too (JAX's default keeps only those of a second or more): a run
    # compiles dozens of helpers under a second each, and loading them instead took a warm PPO
    # `point` run from 7.5 to 5.5 s on 2 CPU cores, for ~0.2 MB more in the cache.
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return path
