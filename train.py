"""Train a goal-conditioned agent (GC-SAC, HER or GC-PPO), with or without MSR, and evaluate it:
`python train.py --help` lists every option. The command line is `msr_jax/cli.py` (installed
with the package as `msr-train`); this file only runs it from a checkout.
"""

from __future__ import annotations

from msr_jax.cli import command, main, parse  # light: JAX loads once `main` runs, after its signal handler

__all__ = ["main", "parse"]

if __name__ == "__main__":
    command()
