"""The Python loop around jitted training chunks: it only does I/O.

Seeds are vmapped: `num_seeds` runs share every compiled function. After each
chunk the loop checks that losses and parameters are finite, writes one row of
`metrics.csv` (mean and std over seeds; a deterministic function of config and
seed) and one of `timing.csv` (wall clock), advances a progress bar, and every
`checkpoint_every` chunks saves the whole train state. SIGINT/SIGTERM finish
the chunk in flight, save a checkpoint and exit; `resume=True` continues from
the latest checkpoint. At the end the deterministic policy of every seed is
evaluated, and `summary.json` and the final actor parameters are written.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import platform
import signal
import time
from contextlib import contextmanager
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from msr_jax.evaluate import evaluate_full, evaluate_policy

# Chunk metrics shown in the progress bar and kept with seed spread in the CSV;
# they are NaN (not an error) in a chunk where no episode finished.
HEADLINE = ("return_mean", "success_rate")
RUN_FILES = ("config.json", "metrics.csv", "timing.csv", "summary.json", "params.msgpack")


class RunDirError(ValueError):
    pass


class TrainingDiverged(RuntimeError):
    pass


def prepare_run_dir(run_dir: str | os.PathLike, overwrite: bool = False) -> Path:
    """Create `run_dir`; refuse one that already holds a run unless `overwrite`."""
    path = Path(run_dir)
    held = path.exists() and any((path / f).exists() for f in (*RUN_FILES, "checkpoints"))
    if held and not overwrite:
        raise RunDirError(f"run dir {path} already holds a run; pass --overwrite, --resume it or pick another --run-dir")
    if held:
        import shutil

        for f in RUN_FILES:
            (path / f).unlink(missing_ok=True)
        shutil.rmtree(path / "checkpoints", ignore_errors=True)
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


def device_tag() -> str:
    """A file-name-safe name of this machine's accelerator (or CPU core count)."""
    import re

    kind = jax.devices()[0].device_kind if jax.default_backend() != "cpu" else f"cpu-{os.cpu_count()}core"
    return re.sub(r"[^A-Za-z0-9]+", "-", kind).strip("-").lower()


class TraceCounter:
    """Wraps a function so each trace (i.e. each compilation) is counted."""

    def __init__(self, fn):
        self.fn = fn
        self.traces = 0

    def __call__(self, *args):
        self.traces += 1
        return self.fn(*args)


def _seed_stats(metrics: dict) -> dict:
    """Mean over seeds of every metric; the headline ones also get their std."""
    row = {}
    for k, v in metrics.items():
        row[k], std = nan_mean_std(v)
        if k in HEADLINE:
            row[k + "_std"] = std
    return row


def seed_map(fn, vmappable: bool = True):
    """`fn` over a leading seed axis: vmapped, or (for host-simulated envs,
    which train one seed per run) applied to the single seed."""
    if vmappable:
        return jax.vmap(fn)

    def one(*args):
        out = fn(*jax.tree.map(lambda x: x[0], args))
        return jax.tree.map(lambda x: x[None], out)

    return one


def _run_keys(num_seeds: int, seed_index=None):
    """`base -> [num_seeds] keys`: one per seed, or the keys of the seeds in `seed_index`."""
    if seed_index is None:
        return lambda base: jax.random.split(jax.random.PRNGKey(base), num_seeds)
    index = np.asarray(seed_index, np.int64)
    if index.shape != (num_seeds,) or (index < 0).any():
        raise ValueError(f"seed_index: needs {num_seeds} seeds >= 0, got {seed_index!r}")
    return lambda base: jax.random.split(jax.random.PRNGKey(base), int(index.max()) + 1)[index]


@jax.jit
def _nonfinite(state, metrics):
    """Which losses and which parts of the train state hold a NaN/Inf."""

    def bad(tree):
        leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
        return jnp.any(jnp.stack([~jnp.all(jnp.isfinite(x)) for x in leaves])) if leaves else jnp.bool_(False)

    out = {k: bad(v) for k, v in metrics.items() if k not in HEADLINE}
    out.update({f.name: bad(getattr(state, f.name)) for f in dataclasses.fields(state) if f.name != "stats"})
    return out


def nan_mean_std(v) -> tuple[float, float]:
    """Mean and population std over seeds, ignoring NaN (a seed with no finished episode); NaN if none."""
    v = np.asarray(v, np.float64)
    if not np.isfinite(v).any():
        return float("nan"), float("nan")
    return float(np.nanmean(v)), float(np.nanstd(v))


def _plots(path: Path, grids, summary: dict) -> None:
    """Heatmaps of the first seed's adjacent grids and the training curves."""
    from msr_jax import plots

    if grids is not None:
        for m, g in grids.items():
            first = jax.tree.map(lambda x: np.asarray(x)[0], g)
            if int(first["num_achievable"]) > 0:
                name = "heatmap.png" if len(grids) == 1 else f"heatmap_x{m:g}.png"
                plots.heatmaps(first, first["axes"], path / name, title=f"adjacent goals, ε = {m:g}·δ (seed 0)")
    try:
        plots.training_curves(path / "metrics.csv", path / "curves.png")
    except ValueError:
        pass  # no plottable column yet


@contextmanager
def _stop_on_signals():
    """SIGINT/SIGTERM set a flag that the loop checks between chunks."""
    flag = {"signal": None}

    def handler(signum, _frame):
        flag["signal"] = signal.Signals(signum).name

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield flag
    finally:
        for s, h in old.items():
            signal.signal(s, h)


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


class _CsvLog:
    """Appends rows; on resume keeps only the rows of chunks already checkpointed."""

    def __init__(self, path: Path, keep_chunks: int):
        self.path = path
        rows = []
        if keep_chunks and path.exists():
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["chunk"]) < keep_chunks]
        self.fieldnames = list(rows[0]) if rows else None
        self.file = open(path, "w", newline="")
        self.writer = None
        for r in rows:
            self.write(r)

    def write(self, row: dict) -> None:
        if self.writer is None:
            self.fieldnames = self.fieldnames or list(row)
            self.writer = csv.DictWriter(self.file, fieldnames=self.fieldnames)
            self.writer.writeheader()
        self.writer.writerow(row)
        self.file.flush()

    def close(self) -> None:
        self.file.close()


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
    checkpoint_every: int = 10,
    keep_checkpoints: int = 3,
    resume: bool = False,
    continuity_goals: int = 100,
    eval_every: int = 0,
    log=print,
    msr_hp: dict | None = None,
    seed_index=None,
    time_budget_s: float | None = None,
) -> dict:
    """Train `num_seeds` vmapped seeds of `agent` (from `make_train`) on `env`.

    For sweeps: `msr_hp` gives each of the `num_seeds` runs its own traced MSR
    hyper-parameters (`msr_hparams` leaves with a leading run axis), and
    `seed_index` the seed each run uses (default 0, 1, ...); runs sharing a
    seed start from the same key and are evaluated on the same goals, so they
    differ only by their hyper-parameters.

    `time_budget_s`: stop training after the first chunk that ends past this
    many seconds of training (compilation included), checkpoint, and evaluate
    as if the run had ended; `--resume` continues it towards `total_steps`.
    """
    if checkpoint_every < 1:
        raise ValueError(f"checkpoint_every: must be >= 1, got {checkpoint_every}")
    if time_budget_s is not None and time_budget_s <= 0:
        raise ValueError(f"time_budget: must be > 0, got {time_budget_s}")
    if continuity_goals < 0 or eval_every < 0:
        raise ValueError("continuity_goals and eval_every: must be >= 0")
    if resume:
        path = Path(run_dir)
    else:
        path = prepare_run_dir(run_dir, overwrite)
        (path / "config.json").write_text(json.dumps(to_jsonable(config), indent=2))

    from msr_jax.checkpoint import Checkpointer  # orbax is heavy: load it only to train

    vmappable = getattr(env, "vmappable", True)
    if not vmappable and num_seeds != 1:
        raise ValueError("num_seeds: a host-simulated env trains one seed per run")
    run_keys = _run_keys(num_seeds, seed_index)
    keys = run_keys(seed)
    chunk_fn = TraceCounter(seed_map(agent.train_chunk, vmappable))
    chunk = jax.jit(chunk_fn, donate_argnums=0)
    t_start = time.perf_counter()
    init_args = (keys,) if msr_hp is None else (keys, msr_hp)
    state = jax.jit(seed_map(agent.init, vmappable))(*init_args)
    ckpt = Checkpointer(path, keep_checkpoints)
    start = 0
    if resume:
        state, start = ckpt.restore(state)
        log(f"resumed {path} at chunk {start}/{agent.num_chunks}"
            + ("" if vmappable else "; episodes restart (host simulator state is not checkpointed)"))

    mults = env.spec.grid_multipliers
    multiplier = mults[0] if len(mults) == 1 else tuple(mults)

    def evaluator(episodes: int, goals: int, grids: bool = False):
        def one(params, key):
            if goals == 0:  # success rate and J only
                return evaluate_policy(env, agent.act, params, key, episodes)
            return evaluate_full(env, agent.act, agent.policy_dist, params, key, num_episodes=episodes,
                                 num_goals=goals, multiplier=multiplier, with_grids=grids)

        return jax.jit(seed_map(one, vmappable))

    # Periodic evaluation (the paper's D_KL and J curves): small, so training stays fast.
    periodic = evaluator(min(eval_episodes, 100), min(continuity_goals, 20)) if eval_every else None

    metrics_log = _CsvLog(path / "metrics.csv", start)
    timing_log = _CsvLog(path / "timing.csv", start)
    total = agent.num_chunks * agent.steps_per_chunk
    rates, compile_time, last = [], 0.0, None
    try:
        with _progress(progress) as bar, _stop_on_signals() as stop:
            task = bar.add_task("training", total=total, completed=start * agent.steps_per_chunk,
                                rate="-", ret="-", succ="-")
            t_train = time.perf_counter()
            done, out_of_time = start, False
            for i in range(start, agent.num_chunks):
                t0 = time.perf_counter()
                state, metrics = chunk(state)
                bad = [k for k, v in jax.device_get(_nonfinite(state, metrics)).items() if v]
                metrics = jax.device_get(metrics)
                dt = time.perf_counter() - t0
                if bad:
                    last = ckpt.latest()
                    raise TrainingDiverged(
                        f"chunk {i}: non-finite {', '.join(bad)}; stopped. Last good checkpoint: "
                        + (f"chunk {last} in {ckpt.directory}" if last is not None else "none yet")
                    )
                if i == start:
                    compile_time = dt  # the first call compiles; rates use later chunks
                else:
                    rates.append(agent.steps_per_chunk * num_seeds / dt)
                row = {"chunk": i, **_seed_stats(metrics)}
                if periodic is not None:
                    due = (i + 1) % eval_every == 0 or i + 1 == agent.num_chunks
                    keys_i = run_keys(seed + 20_000 + i)
                    ev = jax.device_get(periodic(agent.params_of(state), keys_i)) if due else None
                    names = ("success_rate", "return_mean", "kl_adjacent", "adjacent_success_rate")
                    for name in names:
                        val = _seed_stats({name: ev[name]})[name] if ev is not None and name in ev else float("nan")
                        row["eval_" + name] = val
                metrics_log.write(row)
                last = metrics
                rate = agent.steps_per_chunk * num_seeds / dt
                timing_log.write({"chunk": i, "wall_time_s": time.perf_counter() - t_train, "chunk_s": dt,
                                  "steps_per_second": rate})
                bar.update(task, completed=(i + 1) * agent.steps_per_chunk, rate=f"{rate:,.0f}",
                           ret=f"{row['return_mean']:.2f}", succ=f"{row['success_rate']:.2f}")
                done = i + 1
                out_of_time = (time_budget_s is not None and done < agent.num_chunks
                               and time.perf_counter() - t_train >= time_budget_s)
                if done % checkpoint_every == 0 or done == agent.num_chunks or stop["signal"] or out_of_time:
                    ckpt.save(done, state)
                if stop["signal"]:
                    log(f"{stop['signal']}: checkpoint saved at chunk {done}/{agent.num_chunks}; "
                        f"continue with: python train.py --resume {path}")
                    raise SystemExit(130 if stop["signal"] == "SIGINT" else 143)
                if out_of_time:
                    log(f"time budget of {time_budget_s:.0f}s reached after chunk {done}/{agent.num_chunks}; "
                        f"evaluating now (python train.py --resume {path} trains on)")
                    break
        train_time = time.perf_counter() - t_train
    finally:
        metrics_log.close()
        timing_log.close()
        ckpt.close()

    t_eval = time.perf_counter()
    eval_keys = run_keys(seed + 10_000)
    final = evaluator(eval_episodes, continuity_goals, grids=continuity_goals > 0)
    results = jax.device_get(final(agent.params_of(state), eval_keys))
    results, grids = results if continuity_goals > 0 else (results, None)
    summary = {
        "success_rate": float(np.mean(results["success_rate"])),
        "success_rate_std": float(np.std(results["success_rate"])),
        "return_mean": float(np.mean(results["return_mean"])),
        "return_std": float(np.std(results["return_mean"])),
    }
    for k, v in results.items():  # continuity metrics: mean and std over seeds (NaN-aware)
        if k not in summary and k not in ("success_rate", "return_mean"):
            summary.update({f"{k}_std" if j else k: x for j, x in enumerate(nan_mean_std(v))})
    summary.update({
        "per_seed": {k: np.asarray(v).tolist() for k, v in results.items()},
        # The last chunk's training metrics of each seed (a sweep's runs are told apart here).
        **({"final_chunk_per_seed": {k: np.asarray(v).tolist() for k, v in last.items()}} if last else {}),
        "eval_time_s": time.perf_counter() - t_eval,
        "eval_episodes": eval_episodes,
        "num_seeds": num_seeds,
        "steps": int(done * agent.steps_per_chunk),
        "planned_steps": int(total),
        "stopped_by_time_budget": out_of_time,
        "resumed_at_chunk": start,
        "wall_time_s": time.perf_counter() - t_start,
        "train_time_s": train_time,
        "compile_time_s": compile_time,
        # Without a second chunk, the first (compile included); NaN if no chunk ran (resumed at the end).
        "steps_per_second": (float(np.median(rates)) if rates
                             else total * num_seeds / compile_time if compile_time > 0 else float("nan")),
        "chunk_traces": chunk_fn.traces,
        "machine": machine_info(),
    })
    (path / "summary.json").write_text(json.dumps(to_jsonable(summary), indent=2))
    (path / "params.msgpack").write_bytes(serialization.to_bytes(jax.device_get(agent.params_of(state))))
    _plots(path, grids, summary)
    log(
        f"success {summary['success_rate']:.3f} ± {summary['success_rate_std']:.3f}  "
        f"J {summary['return_mean']:.2f} ± {summary['return_std']:.2f}  "
        f"({summary['steps']:,} steps × {num_seeds} seeds in {summary['wall_time_s']:.0f}s, "
        f"{summary['steps_per_second']:,.0f} steps/s)\nresults in {path}/"
    )
    return {"summary": summary, "state": state}
