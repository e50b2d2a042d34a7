"""Scalars per chunk for TensorBoard or W&B, beside `metrics.csv` (which stays the record).

`--log tensorboard` (default) writes TensorBoard event files into the run dir with
tensorboardX (`tensorboard --logdir runs/`); `--log wandb` logs to Weights & Biases
(the `wandb` extra; offline unless `WANDB_MODE` says otherwise, so nothing needs an
account); `--log none` writes neither. Every number of a `metrics.csv` row is one
scalar, tagged by its column, at step `env_steps`, on the host between chunks. A run whose
groups (a row and its MSR twin) each have a metrics.csv gives TensorBoard one run per group
(its sub-dir); W&B, which holds one run per process, a section per group (`<group>/<column>`).
`Stream` is where one group's rows go: its metrics.csv and its logger.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import numpy as np

from msr_jax.eval.metrics import nan_mean_std
from msr_jax.runner.rundir import CsvLog, guarded

LOGGERS = ("tensorboard", "wandb", "none")
# Chunk metrics shown in the progress bar and kept with seed spread in the CSV;
# they are NaN (not an error) in a chunk where no episode finished.
HEADLINE = ("return_mean", "success_rate")
PERIODIC = ("success_rate", "return_mean", "kl_adjacent", "adjacent_success_rate")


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


def seed_stats(metrics: dict, runs=None) -> dict:
    """Mean over seeds (those in `runs`, default all) of every metric; the headline ones also get their std."""
    row = {}
    for k, v in metrics.items():
        row[k], std = nan_mean_std(v if runs is None else np.asarray(v)[runs])
        if k in HEADLINE:
            row[k + "_std"] = std
    return row


def chunk_row(metrics: dict, ev: dict | None, periodic: bool, i: int, runs=None) -> dict:
    """One metrics.csv row over the seeds in `runs`: the chunk's metrics and, with the periodic
    evaluation on, its eval_* columns (NaN where it was not due)."""
    row = {"chunk": i, **seed_stats(metrics, runs)}
    if periodic:
        row.update({"eval_" + name: seed_stats({name: ev[name]}, runs)[name]
                    if ev is not None and name in ev else float("nan") for name in PERIODIC})
    return row


def check_groups(groups: dict | None, num_seeds: int) -> None:
    """One-line ValueError for groups that are not names of sub-dirs over runs of the seed axis."""
    for name, runs in (groups or {}).items():
        if not name or name.startswith(".") or "/" in name or name == "checkpoints":
            raise ValueError(f"groups: {name!r} cannot name a sub-dir of the run dir")
        if not runs or any(not 0 <= r < num_seeds for r in runs):
            raise ValueError(f"groups: {name!r} needs runs in 0 .. {num_seeds - 1}, got {list(runs)}")


@dataclasses.dataclass
class Stream:
    """Where one group's chunk scalars go (the whole run's, with `runs` None)."""

    runs: list | None
    csv: CsvLog
    logger: Logger
    prefix: str = ""  # tags of a logger the groups share (W&B holds one run per process)

    def write(self, metrics: dict, ev: dict | None, periodic: bool, i: int) -> dict:
        row = chunk_row(metrics, ev, periodic, i, self.runs)
        guarded(self.csv.write, row)
        guarded(self.logger.write, row, self.prefix)
        return row


def open_streams(kind: str, path: Path, start: int, groups: dict | None, log) -> list[Stream]:
    """metrics.csv and a `kind` logger (--log) in the run dir, or one of each per group under it."""
    if not groups:
        return [Stream(None, CsvLog(path / "metrics.csv", start, log), Logger(kind, path))]
    shared = Logger(kind, path) if kind == "wandb" else None
    out = []
    for name, runs in groups.items():
        (path / name).mkdir(parents=True, exist_ok=True)
        out.append(Stream(list(runs), CsvLog(path / name / "metrics.csv", start, log),
                          shared or Logger(kind, path / name), f"{name}/" if shared else ""))
    return out


def close_streams(streams: list[Stream]) -> None:
    for stream in streams:
        stream.csv.close()
    for logger in {id(s.logger): s.logger for s in streams}.values():  # W&B's is shared by the groups
        logger.close()
