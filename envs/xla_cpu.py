"""XLA:CPU flags this project needs (jaxlib 0.10.x), set before a backend starts
(`envs.setup()` applies them; the entry points call it first, `make_env` too).

- `--xla_cpu_use_fusion_emitters=false`: the newer CPU fusion emitters make
  MJX kinematics ~20x slower.
- `--xla_cpu_enable_concurrency_optimized_scheduler=false`: with it, large
  vmapped training steps deadlock on CPU (seen with MJX at batch >= 192 and with
  two vmapped SAC seeds on `point`).
Both only touch the CPU backend; GPU runs are unaffected. jaxlib 0.11 dropped the
first flag and refuses to start with it (and needs neither), so they are set for
jaxlib 0.10.x and older only.
"""

from __future__ import annotations

import os
import warnings
from importlib import metadata

FLAGS = (
    "--xla_cpu_use_fusion_emitters=false",
    "--xla_cpu_enable_concurrency_optimized_scheduler=false",
)


def needed(jaxlib_version: str | None = None) -> bool:
    """True for the jaxlib releases these flags exist in and are needed by (< 0.11)."""
    if jaxlib_version is None:
        try:
            jaxlib_version = metadata.version("jaxlib")
        except metadata.PackageNotFoundError:  # pragma: no cover - jax is a dependency
            return False
    try:
        major, minor = (int(x) for x in jaxlib_version.split(".")[:2])
    except ValueError:
        return False
    return (major, minor) < (0, 11)


def apply() -> bool:
    """Add the flags to XLA_FLAGS (jaxlib < 0.11) unless the user already set them either way.

    Returns whether they take effect: False (with a warning) when a JAX backend
    started before they were added; they still reach child processes then."""
    if not needed():
        return True
    current = os.environ.get("XLA_FLAGS", "")
    extra = [f for f in FLAGS if f.split("=")[0] not in current]
    if not extra:
        return True
    os.environ["XLA_FLAGS"] = " ".join([current, *extra]).strip()
    if backend_started():
        warnings.warn(
            f"a JAX backend started before the XLA:CPU flags {' '.join(extra)} were set; MJX on CPU will be "
            "very slow and vmapped training may deadlock. Call envs.setup() before the first JAX computation.",
            RuntimeWarning, stacklevel=2)
        return False
    return True


def backend_started() -> bool:
    """True once jax has created a backend (too late for XLA_FLAGS to matter)."""
    try:
        from jax._src import xla_bridge
    except ImportError:  # pragma: no cover
        return False
    return bool(getattr(xla_bridge, "_backends", None))
