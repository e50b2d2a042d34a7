"""The Python loop around jitted training chunks: it only does I/O.

Seeds are vmapped: `num_seeds` runs share every compiled function. After each
chunk the loop writes one row of `metrics.csv` (mean and std over seeds) and
advances a progress bar; at the end it evaluates the deterministic policy of
every seed and writes `summary.json` and the final actor parameters.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from msr_jax.evaluate import evaluate_policy

# Chunk metrics shown in the progress bar and kept with seed spread in the CSV.
HEADLINE = ("return_mean", "success_rate")


class RunDirError(ValueError):
    pass


def prepare_run_dir(run_dir: str | os.PathLike, overwrite: bool = False) -> Path:
    """Create `run_dir`; refuse one that already holds a run unless `overwrite`."""
    path = Path(run_dir)
    if path.exists() and any((path / f).exists() for f in ("config.json", "metrics.csv", "summary.json")):
        if not overwrite:
            raise RunDirError(f"run dir {path} already holds a run; pass --overwrite or pick another --run-dir")
        for f in ("config.json", "metrics.csv", "summary.json", "params.msgpack"):
            (path / f).unlink(missing_ok=True)
    path.mkdir(parents=True, exist_ok=True)
    return path


def to_jsonable(obj):
    if dataclasses.is_dataclass(obj):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(x) for x in obj]
    if isinstance(obj, dict):
        return {k: to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def machine_info() -> dict:
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [f"{d} ({d.device_kind})" for d in jax.devices()],
    }


class TraceCounter:
    """Wraps a function so each trace (i.e. each compilation) is counted."""

    def __init__(self, fn):
        self.fn = fn
        self.traces = 0

    def __call__(self, *args):
        self.traces += 1
        return self.fn(*args)


def _seed_stats(metrics: dict) -> dict:
    row = {}
    for k, v in metrics.items():
        v = np.asarray(v, np.float64)
        row[k] = float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
        if k in HEADLINE:
            row[k + "_std"] = float(np.nanstd(v)) if np.isfinite(v).any() else float("nan")
    return row


def _progress(enabled: bool):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]} steps/s  return {task.fields[ret]}  success {task.fields[succ]}"),
        TimeRemainingColumn(),
        disable=not enabled,
        transient=False,
    )


def run(
    agent,
    env,
    *,
    config: dict,
    run_dir: str | os.PathLike,
    seed: int = 0,
    num_seeds: int = 1,
    eval_episodes: int = 1000,
    overwrite: bool = False,
    progress: bool = True,
    log=print,
) -> dict:
    """Train `num_seeds` vmapped seeds of `agent` (from `make_train`) on `env`."""
    path = prepare_run_dir(run_dir, overwrite)
    (path / "config.json").write_text(json.dumps(to_jsonable(config), indent=2))

    keys = jax.random.split(jax.random.PRNGKey(seed), num_seeds)
    chunk_fn = TraceCounter(jax.vmap(agent.train_chunk))
    chunk = jax.jit(chunk_fn, donate_argnums=0)

    t_start = time.perf_counter()
    state = jax.jit(jax.vmap(agent.init))(keys)
    total = agent.num_chunks * agent.steps_per_chunk
    rows, fieldnames = [], None
    compile_time = 0.0
    with open(path / "metrics.csv", "w", newline="") as f, _progress(progress) as bar:
        task = bar.add_task("training", total=total, rate="-", ret="-", succ="-")
        writer = None
        t_train = time.perf_counter()
        for i in range(agent.num_chunks):
            t0 = time.perf_counter()
            state, metrics = chunk(state)
            metrics = jax.device_get(metrics)
            dt = time.perf_counter() - t0
            if i == 0:
                compile_time = dt  # the first call compiles; a fair rate needs a second chunk
            row = {"chunk": i, "wall_time_s": time.perf_counter() - t_train, **_seed_stats(metrics)}
            row["steps_per_second"] = agent.steps_per_chunk * num_seeds / dt
            if writer is None:
                fieldnames = list(row)
                writer = csv.DictWriter(f, fieldnames=fieldnames)
                writer.writeheader()
            writer.writerow(row)
            f.flush()
            rows.append(row)
            bar.update(task, completed=(i + 1) * agent.steps_per_chunk,
                       rate=f"{row['steps_per_second']:,.0f}",
                       ret=f"{row['return_mean']:.2f}", succ=f"{row['success_rate']:.2f}")
    train_time = time.perf_counter() - t_train

    ev = jax.jit(jax.vmap(lambda p, k: evaluate_policy(env, agent.act, p, k, eval_episodes)))
    eval_keys = jax.random.split(jax.random.PRNGKey(seed + 10_000), num_seeds)
    results = jax.device_get(ev(agent.params_of(state), eval_keys))
    steady = [r["steps_per_second"] for r in rows[1:]] or [rows[-1]["steps_per_second"]]
    summary = {
        "success_rate": float(np.mean(results["success_rate"])),
        "success_rate_std": float(np.std(results["success_rate"])),
        "return_mean": float(np.mean(results["return_mean"])),
        "return_std": float(np.std(results["return_mean"])),
        "per_seed": {k: np.asarray(v).tolist() for k, v in results.items()},
        "eval_episodes": eval_episodes,
        "num_seeds": num_seeds,
        "steps": int(total),
        "wall_time_s": time.perf_counter() - t_start,
        "train_time_s": train_time,
        "compile_time_s": compile_time,
        "steps_per_second": float(np.median(steady)),
        "chunk_traces": chunk_fn.traces,
        "machine": machine_info(),
    }
    (path / "summary.json").write_text(json.dumps(to_jsonable(summary), indent=2))
    (path / "params.msgpack").write_bytes(serialization.to_bytes(jax.device_get(agent.params_of(state))))
    log(
        f"success {summary['success_rate']:.3f} ± {summary['success_rate_std']:.3f}  "
        f"J {summary['return_mean']:.2f} ± {summary['return_std']:.2f}  "
        f"({summary['steps']:,} steps × {num_seeds} seeds in {summary['wall_time_s']:.0f}s, "
        f"{summary['steps_per_second']:,.0f} steps/s)\nresults in {path}/"
    )
    return {"summary": summary, "rows": rows, "state": state}
