"""Scalars per chunk for TensorBoard or W&B, beside `metrics.csv` (which stays the record).

`--log tensorboard` (default) writes TensorBoard event files into the run dir with
tensorboardX (`tensorboard --logdir runs/`); `--log wandb` logs to Weights & Biases
(the `wandb` extra; offline unless `WANDB_MODE` says otherwise, so nothing needs an
account); `--log none` writes neither. Every number of a `metrics.csv` row is one
scalar, tagged by its column, at step `env_steps`, on the host between chunks. A run whose
groups (a row and its MSR twin) each have a metrics.csv gives TensorBoard one run per group
(its sub-dir); W&B, which holds one run per process, a section per group (`<group>/<column>`).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

LOGGERS = ("tensorboard", "wandb", "none")


def check(kind: str) -> None:
    """One-line ValueError for an unknown kind, or for W&B without its package (before compiling)."""
    if kind not in LOGGERS:
        raise ValueError(f"--log: must be one of {', '.join(LOGGERS)}, got {kind!r}")
    if kind == "wandb":
        try:
            import wandb  # noqa: F401
        except ImportError:
            raise ValueError("--log wandb: needs the wandb package (pip install -e '.[wandb]')") from None


def _scalars(row: dict) -> dict[str, float]:
    out = {}
    for k, v in row.items():
        try:
            x = float(v)
        except (TypeError, ValueError):
            continue
        if math.isfinite(x) and k != "chunk":
            out[k] = x
    return out


class Logger:
    """`write(row)` after each chunk's metrics.csv row; `close()` at the end."""

    def __init__(self, kind: str, run_dir: str | os.PathLike, config: dict | None = None):
        check(kind)
        self.kind = kind
        self._tb = self._wandb = None
        if kind == "tensorboard":
            from tensorboardX import SummaryWriter

            self._tb = SummaryWriter(logdir=str(Path(run_dir)), flush_secs=10)
        elif kind == "wandb":
            import wandb

            os.environ.setdefault("WANDB_MODE", "offline")
            self._wandb = wandb.init(dir=str(run_dir), name=Path(run_dir).name, config=config or {},
                                     resume="allow", reinit=True)

    def write(self, row: dict, prefix: str = "") -> None:
        """The row's numbers at its step, tagged `prefix + column` (a group's section of a shared run)."""
        scalars = _scalars(row)
        step = int(scalars.get("env_steps", row.get("chunk", 0)))
        if self._tb is not None:
            for tag, x in scalars.items():
                self._tb.add_scalar(prefix + tag, x, step)
            self._tb.flush()
        if self._wandb is not None:
            self._wandb.log({prefix + k: x for k, x in scalars.items()}, step=step)

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
        if self._wandb is not None:
            self._wandb.finish()
        self._tb = self._wandb = None
