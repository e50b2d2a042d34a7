"""XLA:CPU flags this project needs (jaxlib 0.10.x), set before a backend starts.

- `--xla_cpu_use_fusion_emitters=false`: the newer CPU fusion emitters make
  MJX kinematics ~20x slower.
- `--xla_cpu_enable_concurrency_optimized_scheduler=false`: with it, large
  vmapped training steps deadlock on CPU (seen with MJX at batch >= 192 and with
  two vmapped SAC seeds on `point`).
Both only touch the CPU backend; GPU runs are unaffected.
"""

from __future__ import annotations

import os

FLAGS = (
    "--xla_cpu_use_fusion_emitters=false",
    "--xla_cpu_enable_concurrency_optimized_scheduler=false",
)


def apply() -> None:
    """Add the flags to XLA_FLAGS unless the user already set them either way."""
    current = os.environ.get("XLA_FLAGS", "")
    extra = [f for f in FLAGS if f.split("=")[0] not in current]
    if extra:
        os.environ["XLA_FLAGS"] = " ".join([current, *extra]).strip()


def backend_started() -> bool:
    """True once jax has created a backend (too late for XLA_FLAGS to matter)."""
    try:
        from jax._src import xla_bridge
    except ImportError:  # pragma: no cover
        return False
    return bool(getattr(xla_bridge, "_backends", None))
