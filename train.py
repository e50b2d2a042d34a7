"""Train a goal-conditioned agent (GC-SAC, HER or GC-PPO), with or without MSR, and evaluate it.

    python train.py                                       # HER on `point`, a minute on a CPU
    python train.py --algo ppo --task point --msr --num-seeds 4
    python train.py --algo sac --preset paper --algo.batch-size 512 --algo.lr 1e-3

--algo, --task, --preset and --shape choose the defaults of every --algo.* option
(the preset's hyper-parameters, msr_jax/presets.py; the fast preset is shaped for
a CPU or for an accelerator, from JAX's backend unless --shape says); options
given on the command line change them. Everything goes to --run-dir: config.json, metrics.csv (one
row per chunk), summary.json (success rate, J, continuity, speed), params.msgpack.

The command line itself is `msr_jax/cli.py` (installed with the package as `msr-train`),
whose docstring is what `--help` shows.
"""

from __future__ import annotations

import envs  # noqa: F401  (sets the XLA:CPU flags before jax starts a backend)
from msr_jax.cli import Train, main, parse

__all__ = ["Train", "main", "parse"]

if __name__ == "__main__":
    main()
