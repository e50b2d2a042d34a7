"""Train a goal-conditioned agent (GC-SAC, HER or GC-PPO), with or without MSR, and evaluate it:
`python train.py --help` lists every option. The command line is `msr_jax/cli.py` (installed
with the package as `msr-train`); this file only runs it from a checkout.
"""

from __future__ import annotations

from msr_jax.cli import Train, main, parse

__all__ = ["Train", "main", "parse"]

if __name__ == "__main__":
    main()
