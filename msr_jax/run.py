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
import os
import platform
import signal
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from msr_jax.evaluator import Evaluator, seed_map
from msr_jax.experiment import RunConfig, to_jsonable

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


class Compiling:
    """`jitted.lower(*abstract).compile()` in a background thread; `result()` waits for the
    executable (raising what the compilation raised), `seconds` is how long it took."""

    def __init__(self, jitted, *abstract):
        self.seconds, self._out, self._err = 0.0, None, None

        def work():
            t0 = time.perf_counter()
            try:
                self._out = jitted.lower(*abstract).compile()
            except BaseException as err:  # noqa: BLE001 - re-raised in the caller's thread
                self._err = err
            self.seconds = time.perf_counter() - t0

        self._thread = threading.Thread(target=work, name="chunk-compile", daemon=True)
        self._thread.start()

    def wait(self) -> None:
        self._thread.join()

    def result(self):
        self.wait()
        if self._err is not None:
            raise self._err
        return self._out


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


def heatmap_name(seed: int, multiplier: float, multipliers: int, seeds: tuple = (0,)) -> str:
    """heatmap[_s<seed>][_x<m>].png: the seed where several are drawn, the multiplier where a task has several."""
    return ("heatmap" + ("" if seeds == (0,) else f"_s{seed}") + ("" if multipliers == 1 else f"_x{multiplier:g}")
            + ".png")


def _plots(path: Path, grids, seeds: tuple = (0,)) -> None:
    """Heatmaps of the adjacent grids of `seeds` (run indices) and the training curves."""
    from msr_jax import plots

    for m, g in (grids or {}).items():
        for seed in seeds:
            one = jax.tree.map(lambda x: np.asarray(x)[seed], g)
            if int(one["num_achievable"]) > 0:
                plots.heatmaps(one, one["axes"], path / heatmap_name(seed, m, len(grids), seeds),
                               title=f"adjacent goals, ε = {m:g}·δ (seed {seed})")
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
            # A resumed run keeps its header: a column added since it started is left out.
            self.writer = csv.DictWriter(self.file, fieldnames=self.fieldnames, extrasaction="ignore")
            self.writer.writeheader()
        self.writer.writerow(row)
        self.file.flush()

    def close(self) -> None:
        self.file.close()


@dataclasses.dataclass
class Trained:
    """What the training loop hands to the evaluation and the summary."""

    state: object
    start: int  # chunk the loop started at (0, or where it resumed)
    done: int  # chunks completed
    last: dict | None = None  # the last chunk's metrics (per seed)
    out_of_time: bool = False
    reached_target: bool = False
    setup_time_s: float = 0.0  # from the run's start to the first chunk (init, restore)
    train_time_s: float = 0.0
    compile_time_s: float = 0.0
    rates: list = dataclasses.field(default_factory=list)  # steps/s of the chunks after the first
    traces: int = 0  # compilations of the chunk


def run(agent, env, cfg: RunConfig, *, config: dict | None = None, resume: bool = False, msr_hp=None,
        seed_index=None, heatmap_seeds: tuple = (0,), log=print) -> dict:
    """Train `cfg.num_seeds` vmapped seeds of `agent` (from `make_train`) on `env`, in
    `cfg.run_dir`, then evaluate them and write the summary; `config` is what
    config.json records. `resume` continues from the latest checkpoint there.

    For sweeps: `msr_hp` gives each of the `num_seeds` runs its own traced MSR
    hyper-parameters (`msr_hparams` leaves with a leading run axis), and
    `seed_index` the seed each run uses (default 0, 1, ...); runs sharing a
    seed start from the same key and are evaluated on the same goals, so they
    differ only by their hyper-parameters. `heatmap_seeds`: the runs whose adjacent
    grids are drawn.

    `cfg.time_budget`: stop training after the first chunk that ends past that
    many minutes of training (compilation included), checkpoint, and evaluate
    as if the run had ended; a resume continues it towards `total_steps`.
    """
    if cfg.run_dir is None:
        raise ValueError("run: needs cfg.run_dir")
    if not env.vmappable and cfg.num_seeds != 1:
        raise ValueError("num_seeds: a host-simulated env trains one seed per run")
    t_start = time.perf_counter()
    if resume:
        path = Path(cfg.run_dir)
    else:
        path = prepare_run_dir(cfg.run_dir, cfg.overwrite)
        (path / "config.json").write_text(json.dumps(to_jsonable(config or {}), indent=2))
    run_keys = _run_keys(cfg.num_seeds, seed_index)
    final = Evaluator(env, agent.act, agent.policy_dist, num_episodes=cfg.eval_episodes,
                      num_goals=cfg.continuity_goals, multipliers=env.spec.grid_multipliers)
    try:
        trained = train_loop(agent, env, cfg, path, run_keys, final, msr_hp=msr_hp, resume=resume, log=log,
                             t_start=t_start)
    finally:
        final.wait()
    t_eval = time.perf_counter()
    results, grids = jax.device_get(final(agent.params_of(trained.state), run_keys(cfg.seed + 10_000)))
    summary = summarize(agent, cfg, trained, results, eval_time_s=time.perf_counter() - t_eval,
                        wall_time_s=time.perf_counter() - t_start)
    summary["eval_timings"] = dict(final.timings)
    write_results(path, agent, trained.state, summary, grids, heatmap_seeds)
    log(
        f"success {summary['success_rate']:.3f} ± {summary['success_rate_std']:.3f}  "
        f"J {summary['return_mean']:.2f} ± {summary['return_std']:.2f}  "
        f"({summary['steps']:,} steps × {cfg.num_seeds} seeds in {summary['wall_time_s']:.0f}s, "
        f"{summary['steps_per_second']:,.0f} steps/s)\nresults in {path}/"
    )
    return {"summary": summary, "state": trained.state}


PERIODIC = ("success_rate", "return_mean", "kl_adjacent", "adjacent_success_rate")


def train_loop(agent, env, cfg: RunConfig, path: Path, run_keys, final: Evaluator, *, msr_hp=None,
               resume=False, log=print, t_start: float | None = None) -> Trained:
    """The chunks, each followed by the finiteness check, the CSV rows, the progress bar,
    a checkpoint when due, and the signal, time-budget and target checks. The chunk and
    `final` compile in background threads from the start, beside the init (XLA compiles
    on the host's cores while the main thread initialises)."""
    t_start = time.perf_counter() if t_start is None else t_start
    chunk_fn = TraceCounter(seed_map(agent.train_chunk, env.vmappable))
    init = jax.jit(seed_map(agent.init, env.vmappable))
    keys = run_keys(cfg.seed)
    init_args = (keys,) if msr_hp is None else (keys, msr_hp)
    abstract = jax.eval_shape(init, *init_args)
    chunk = Compiling(jax.jit(chunk_fn, donate_argnums=0), abstract)
    final.compile_in_background(agent.params_of(abstract))
    try:
        state, start, ckpt = _initial_state(agent, env, cfg, path, init(*init_args), resume, log)
    except BaseException:
        chunk.wait()  # a process must not exit inside a compilation
        raise
    # Periodic evaluation (the paper's D_KL and J curves): small, so training stays fast.
    periodic = final.resized(min(cfg.eval_episodes, 100), min(cfg.continuity_goals, 20)) if cfg.eval_every else None
    logs = (_CsvLog(path / "metrics.csv", start), _CsvLog(path / "timing.csv", start))
    out = Trained(state, start, start)
    try:
        with _progress(cfg.progress) as bar, _stop_on_signals() as stop:
            task = bar.add_task("training", total=agent.num_chunks * agent.steps_per_chunk,
                                completed=start * agent.steps_per_chunk, rate="-", ret="-", succ="-")
            compiled = chunk.result()
            out.compile_time_s = chunk.seconds
            t_train = time.perf_counter()
            out.setup_time_s = t_train - t_start
            for i in range(start, agent.num_chunks):
                t0 = time.perf_counter()
                out.state, metrics = compiled(out.state)
                metrics = _checked(out.state, metrics, i, ckpt)
                dt = time.perf_counter() - t0
                row = _log_chunk(agent, cfg, out, logs, periodic, run_keys, i, metrics, dt, t_start)
                bar.update(task, completed=(i + 1) * agent.steps_per_chunk, rate=f"{row['rate']:,.0f}",
                           ret=f"{row['return_mean']:.2f}", succ=f"{row['success_rate']:.2f}")
                if _stop_after_chunk(agent, cfg, out, row, ckpt, stop, time.perf_counter() - t_train, path, log):
                    break
        out.train_time_s = time.perf_counter() - t_train
    finally:
        chunk.wait()
        for f in logs:
            f.close()
        ckpt.close()
    out.traces = chunk_fn.traces
    return out


def _initial_state(agent, env, cfg: RunConfig, path: Path, state, resume: bool, log):
    """(the state to start from, its chunk, the checkpointer): `state`, or the latest checkpoint."""
    from msr_jax.checkpoint import Checkpointer  # orbax is heavy: load it only to train

    ckpt = Checkpointer(path, cfg.keep_checkpoints)
    if not resume:
        return state, 0, ckpt
    state, start = ckpt.restore(state)
    log(f"resumed {path} at chunk {start}/{agent.num_chunks}"
        + ("" if env.vmappable else "; episodes restart (host simulator state is not checkpointed)"))
    return state, start, ckpt


def _log_chunk(agent, cfg: RunConfig, out: Trained, logs, periodic, run_keys, i: int, metrics, dt: float,
               t_start: float) -> dict:
    """Record chunk i: its rate, the periodic evaluation where due, one row of metrics.csv
    and one of timing.csv; returns the row (with its rate)."""
    rate = agent.steps_per_chunk * cfg.num_seeds / dt
    out.rates.append(rate)
    row = {"chunk": i, **_seed_stats(metrics)}
    t_eval = time.perf_counter()
    if periodic is not None:
        due = (i + 1) % cfg.eval_every == 0 or i + 1 == agent.num_chunks
        row.update(_periodic_row(periodic, agent, out.state, run_keys(cfg.seed + 20_000 + i), due))
    eval_s = time.perf_counter() - t_eval
    logs[0].write(row)
    logs[1].write({"chunk": i, "wall_time_s": time.perf_counter() - t_start, "chunk_s": dt, "eval_s": eval_s,
                   "steps_per_second": rate})
    out.last, out.done = metrics, i + 1
    return {**row, "rate": rate}


def _stop_after_chunk(agent, cfg: RunConfig, out: Trained, row: dict, ckpt, stop, trained_s: float, path,
                      log) -> bool:
    """Checkpoint when due; True to stop (time budget or target reached); SystemExit on a signal."""
    out.out_of_time = (cfg.time_budget_s is not None and out.done < agent.num_chunks
                       and trained_s >= cfg.time_budget_s)
    out.reached_target = (cfg.target_success is not None and out.done < agent.num_chunks
                          and row.get("eval_success_rate", float("nan")) >= cfg.target_success)
    if (out.done % cfg.checkpoint_every == 0 or out.done == agent.num_chunks or stop["signal"] or out.out_of_time
            or out.reached_target):
        ckpt.save(out.done, out.state)
    if stop["signal"]:
        log(f"{stop['signal']}: checkpoint saved at chunk {out.done}/{agent.num_chunks}; "
            f"continue with: python train.py --resume {path}")
        raise SystemExit(130 if stop["signal"] == "SIGINT" else 143)
    if out.out_of_time:
        log(f"time budget of {cfg.time_budget_s:.0f}s reached after chunk {out.done}/{agent.num_chunks}; "
            f"evaluating now (python train.py --resume {path} trains on)")
    if out.reached_target:
        log(f"success {row['eval_success_rate']:.3f} >= {cfg.target_success} after chunk "
            f"{out.done}/{agent.num_chunks}; evaluating now")
    return out.out_of_time or out.reached_target


def _checked(state, metrics, i: int, ckpt) -> dict:
    """The chunk's metrics on the host; TrainingDiverged if a loss or the state is not finite."""
    bad = [k for k, v in jax.device_get(_nonfinite(state, metrics)).items() if v]
    if bad:
        last = ckpt.latest()
        raise TrainingDiverged(
            f"chunk {i}: non-finite {', '.join(bad)}; stopped. Last good checkpoint: "
            + (f"chunk {last} in {ckpt.directory}" if last is not None else "none yet")
        )
    return jax.device_get(metrics)


def _periodic_row(periodic: Evaluator, agent, state, keys, due: bool) -> dict:
    """eval_* columns of metrics.csv: the periodic evaluation where due, NaN elsewhere."""
    ev = jax.device_get(periodic(agent.params_of(state), keys)[0]) if due else None
    return {"eval_" + name: _seed_stats({name: ev[name]})[name] if ev is not None and name in ev else float("nan")
            for name in PERIODIC}


def summarize(agent, cfg: RunConfig, trained: Trained, results: dict, *, eval_time_s: float,
              wall_time_s: float) -> dict:
    """summary.json: every evaluation metric as mean and std over seeds (NaN-aware), the
    values per seed, and what the run cost."""
    summary = {}
    for k, v in results.items():
        mean, std = nan_mean_std(v)
        summary[k] = mean
        summary["return_std" if k == "return_mean" else f"{k}_std"] = std
    total = agent.num_chunks * agent.steps_per_chunk
    compile_time = trained.compile_time_s
    summary.update({
        "per_seed": {k: np.asarray(v).tolist() for k, v in results.items()},
        # The last chunk's training metrics of each seed (a sweep's runs are told apart here).
        **({"final_chunk_per_seed": {k: np.asarray(v).tolist() for k, v in trained.last.items()}}
           if trained.last else {}),
        "eval_time_s": eval_time_s,
        "eval_episodes": cfg.eval_episodes,
        "num_seeds": cfg.num_seeds,
        "steps": int(trained.done * agent.steps_per_chunk),
        "planned_steps": int(total),
        "stopped_by_time_budget": trained.out_of_time,
        "stopped_at_target_success": trained.reached_target,
        "resumed_at_chunk": trained.start,
        "wall_time_s": wall_time_s,
        "setup_time_s": trained.setup_time_s,
        "train_time_s": trained.train_time_s,
        "compile_time_s": compile_time,
        # Median over the chunks trained in this process (compilation is apart); NaN if none ran.
        "steps_per_second": float(np.median(trained.rates)) if trained.rates else float("nan"),
        "chunk_traces": trained.traces,
        "machine": machine_info(),
    })
    return summary


def write_results(path: Path, agent, state, summary: dict, grids, heatmap_seeds: tuple = (0,)) -> None:
    """summary.json, the final actor parameters, the heatmaps and the training curves."""
    (path / "summary.json").write_text(json.dumps(to_jsonable(summary), indent=2))
    (path / "params.msgpack").write_bytes(serialization.to_bytes(jax.device_get(agent.params_of(state))))
    _plots(path, grids, heatmap_seeds)
