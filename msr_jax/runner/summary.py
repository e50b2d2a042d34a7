"""What a run ends with: summary.json, the final params, the plots, and the lines said.

`Trained` is what the training loop hands over; `summarize` turns it and the final
evaluation's results into summary.json, `write_results` writes the run's last files (the
summary last: a run dir with one is complete), and `summary_line` says what this process did.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np
from flax import serialization

from msr_jax.eval.metrics import nan_mean_std
from msr_jax.runner import best
from msr_jax.runner.config import RunConfig
from msr_jax.runner.devices import machine_info
from msr_jax.runner.jsonable import to_jsonable
from msr_jax.runner.rundir import guarded, write_atomic

# Speed figures a resume that trains no chunk keeps from the summary before it.
SPEED = ("steps_per_second", "steps_per_second_per_seed", "compile_time_s", "train_time_s")


@dataclasses.dataclass
class Trained:
    """What the training loop hands to the evaluation and the summary."""

    state: object
    start: int  # chunk the loop started at (0, or where it resumed)
    done: int  # chunks completed
    last: dict | None = None  # the last chunk's metrics (per seed)
    out_of_time: bool = False
    reached_target: bool = False
    setup_time_s: float = 0.0  # from the run's start to the first chunk (init, restore, compile wait)
    train_time_s: float = 0.0
    compile_time_s: float = 0.0
    chunk_s: list = dataclasses.field(default_factory=list)  # the chunks trained in this process
    msr_active_max: object = 0.0  # per run, the largest hinge-active fraction of any chunk
    traces: int = 0  # compilations of the chunk
    best: best.Best | None = None  # --final-policy best: the best periodic evaluation's policy per seed


def heatmap_name(seed: int, multiplier: float, multipliers: int, seeds: tuple = (0,)) -> str:
    """heatmap[_s<seed>][_x<m>].png: the seed where several are drawn, the multiplier where a task has several."""
    return ("heatmap" + ("" if seeds == (0,) else f"_s{seed}") + ("" if multipliers == 1 else f"_x{multiplier:g}")
            + ".png")


def write_plots(path: Path, grids, seeds: dict | None = None, spec=None, groups: dict | None = None) -> None:
    """Heatmaps of the adjacent grids of `seeds` ({run index: name}; default run 0, named
    after the run dir) and the training curves (each group's in its sub-dir); `spec` (the
    env's GoalSpec) names δ."""
    from msr_jax.eval import plots

    seeds = seeds or {0: path.name}
    dims = spec.grid_dims if spec is not None else (0, 1)
    delta = ("" if spec is None else
             f", δ = ({', '.join(f'{spec.distance_threshold[d]:g}' for d in dims)}) the success threshold")
    for m, g in (grids or {}).items():
        for seed, name in seeds.items():
            one = jax.tree.map(lambda x: np.asarray(x)[seed], g)  # noqa: B023 - called here, in this iteration
            if int(one["num_achievable"]) > 0:
                n = np.shape(one["axes"])[-1]
                worst = one["worst_epsilon"][one["valid"]][:, list(dims)] if "worst_epsilon" in one else None
                plots.heatmaps(one, one["axes"], path / heatmap_name(seed, m, len(grids), tuple(seeds)), worst=worst,
                               title=f"{name} (run {seed}): goals g + ε, ε on a {n} × {n} grid of ±{m:g}·δ "
                                     f"in goal dims {dims[0]}, {dims[1]}{delta}; mean over achievable g",
                               dim_names=(f"ε[{dims[0]}]", f"ε[{dims[1]}]"))
    for where, title in ([(path / g, f"{path.name}: {g}") for g in groups] if groups else [(path, path.name)]):
        try:
            plots.training_curves(where / "metrics.csv", where / "curves.png", title=title)
        except ValueError:
            pass  # no plottable column yet


def result_line(summary: dict, agent, trained: Trained, msr_hp, runs=None) -> str:
    """Success, J and (where MSR acts) its strength, over the seeds in `runs` (default all)."""
    per_seed, last = summary["per_seed"], summary.get("final_chunk_per_seed", {})

    def stat(v):
        return nan_mean_std(v if runs is None else np.asarray(v, np.float64)[runs])

    (succ, succ_sd), (ret, ret_sd) = stat(per_seed["success_rate"]), stat(per_seed["return_mean"])
    line = f"success {succ:.3f} ± {succ_sd:.3f}  J {ret:.2f} ± {ret_sd:.2f}"
    strength = None if msr_hp is None else np.asarray(msr_hp["strength"])
    if not agent.msr or (strength is not None and not (strength if runs is None else strength[runs]).any()):
        return line  # no run here adds L_MSR (λ = 0: the MSR-off half of a twin)
    if runs is None:
        ever = summary["msr_ever_active"]
    else:  # this process's chunks only: a resumed group's earlier sessions are not known per group
        active = np.broadcast_to(np.asarray(trained.msr_active_max), (len(per_seed["success_rate"]),))
        ever = bool(active[runs].max() > 0)
    unknown = [np.nan] * len(per_seed["success_rate"])  # no chunk's metrics recorded (a run dir of before)
    kl, hinge = stat(last.get("msr_kl", unknown))[0], stat(last.get("msr_active", unknown))[0]
    return (line + f"  MSR KL {kl:.3g}, hinge active {100 * hinge:.1f} %"
            + ("" if ever else " (never active: KL stayed below β; MSR changed nothing)"))


def summary_line(summary: dict, cfg: RunConfig, agent, path: Path, trained: Trained, msr_hp=None,
                  groups: dict | None = None) -> str:
    """What this process did: each group's results, the steps it trained (a resume's apart from
    the run's), or that it only evaluated; its own times."""
    if groups:
        lines = [f"{name} ({len(runs)} seed{'s' if len(runs) != 1 else ''}): "
                 + result_line(summary, agent, trained, msr_hp, list(runs)) for name, runs in groups.items()]
        sizes = {len(r) for r in groups.values()}
        seeds = (f"{sizes.pop()} seed(s) for each of {', '.join(groups)}" if len(sizes) == 1 else
                 ", ".join(f"{len(r)} seed(s) for {name}" for name, r in groups.items()))
    else:
        lines, seeds = [result_line(summary, agent, trained, msr_hp)], f"{cfg.num_seeds} seed(s)"
    here = summary["steps_this_process"]
    times = (f"(compile {summary['compile_time_s']:.0f} s, training {summary['train_time_s']:.0f} s, evaluation "
             f"{summary['eval_time_s']:.0f} s)")
    if here == 0:
        work = (f"evaluated the policy trained before ({summary['steps']:,} steps per seed × {seeds}) in "
                f"{summary['wall_time_s']:.0f} s (evaluation {summary['eval_time_s']:.0f} s)")
    else:
        start = summary["resumed_at_chunk"] * agent.steps_per_chunk
        resumed = f" from {start:,} (now {summary['steps']:,})" if start else ""
        work = (f"{here:,} steps per seed{resumed} × {seeds} in {summary['wall_time_s']:.0f} s {times}; "
                f"{summary['steps_per_second']:,.0f} env steps/s over all seeds")
    if summary.get("final_policy") == "best":
        work += "\n" + best_line(summary["best_chunk_per_seed"])
    return "\n".join(lines) + f"\n{work}\nresults in {path}/"


def best_line(chunks: list) -> str:
    """Which policy --final-policy best scored, per seed (None: no periodic evaluation recorded one)."""
    if all(c is None for c in chunks):
        return "scored the last policy: no best policy is recorded (no periodic evaluation kept one)"
    line = ("scored the policy of the best periodic evaluation, per seed after chunk "
            + ", ".join("-" if c is None else str(c) for c in chunks))
    none = [str(i) for i, c in enumerate(chunks) if c is None]
    return line + (f"; the last policy of seed(s) {', '.join(none)}, for which none is recorded" if none else "")


def summarize(agent, cfg: RunConfig, trained: Trained, results: dict, *, eval_time_s: float,
              wall_time_s: float, before: dict | None = None) -> dict:
    """summary.json: every evaluation metric as mean and std over seeds (NaN-aware), the
    values per seed, what the run cost, and how strongly MSR acted."""
    summary = {}
    for k, v in results.items():
        mean, std = nan_mean_std(v)
        summary[k] = mean
        summary["return_std" if k == "return_mean" else f"{k}_std"] = std
    total = agent.num_chunks * agent.steps_per_chunk
    trained_steps = len(trained.chunk_s) * agent.steps_per_chunk * cfg.num_seeds
    last = trained.last or {}
    summary.update({
        "per_seed": {k: np.asarray(v).tolist() for k, v in results.items()},
        # The last chunk's training metrics of each seed (a sweep's runs are told apart here).
        **({"final_chunk_per_seed": {k: np.asarray(v).tolist() for k, v in last.items()}} if last else {}),
        "train_msr_kl": nan_mean_std(last.get("msr_kl", np.nan))[0],
        "train_msr_active": nan_mean_std(last.get("msr_active", np.nan))[0],
        "msr_ever_active": bool(np.max(trained.msr_active_max) > 0) or bool(before and before.get("msr_ever_active")),
        "eval_time_s": eval_time_s,
        "eval_episodes": cfg.eval_episodes,
        "num_seeds": cfg.num_seeds,
        "steps": int(trained.done * agent.steps_per_chunk),  # per seed
        "steps_this_process": int(len(trained.chunk_s) * agent.steps_per_chunk),  # per seed, trained here
        "planned_steps": int(total),
        "steps_per_chunk": int(agent.steps_per_chunk),
        "stopped_by_time_budget": trained.out_of_time,
        "stopped_at_target_success": trained.reached_target,
        "resumed_at_chunk": trained.start,
        "wall_time_s": wall_time_s,
        "setup_time_s": trained.setup_time_s,
        "train_time_s": trained.train_time_s,
        "compile_time_s": trained.compile_time_s,
        # Env steps over all seeds per second of the chunks trained in this process (compilation apart).
        "steps_per_second": trained_steps / trained.train_time_s if trained.chunk_s else float("nan"),
        "steps_per_second_per_seed": (trained_steps / cfg.num_seeds / trained.train_time_s if trained.chunk_s
                                      else float("nan")),
        "chunk_traces": trained.traces,
        "final_policy": "last" if trained.best is None else "best",
        # --final-policy best: per seed, the chunk whose policy was scored (None: the last, never evaluated)
        **({} if trained.best is None else {
            "best_chunk_per_seed": [int(c) if c >= 0 else None for c in trained.best.chunk],
            "best_periodic_success_per_seed": [float(v) if c >= 0 else None
                                               for v, c in zip(trained.best.success, trained.best.chunk)]}),
        "machine": machine_info(),
    })
    if not trained.chunk_s and before:  # a resume that only evaluated keeps the run's speed
        summary.update({k: before[k] for k in SPEED if before.get(k) is not None})
    return summary


def write_results(path: Path, params, summary: dict, grids, heatmap_seeds: dict | None = None,
                  spec=None, groups: dict | None = None) -> None:
    """summary.json, the final actor parameters, the heatmaps and the training curves (each group's)."""
    write_atomic(path / "params.msgpack", serialization.to_bytes(jax.device_get(params)))
    guarded(write_plots, path, grids, heatmap_seeds, spec, groups, what=f"the plots in {path}")
    write_atomic(path / "summary.json", json.dumps(to_jsonable(summary), indent=2))  # last: the run is complete
