"""Reproduce the paper's tables (or an MSR ablation) with one command.

    python -m msr_jax.reproduce --task reach --seeds 5
    python -m msr_jax.reproduce --task point --preset fast --rows her,her-msr --seeds 3
    python -m msr_jax.reproduce --task reach --ablate beta --values 0 0.01 0.1 --algo her
    python -m msr_jax.reproduce --task reach --ablate epsilon --values 0.1 0.5 1 --per-delta

Each row is an `Experiment` (`msr_jax.experiment`) whose seeds train in one
`msr_jax.runner.loop.run`, vmapped (the `vvc` simulators
live in host processes, so there it is one run per seed), evaluated with
`evaluate_full`; its run dir stays under `<out>/runs/`. A rerun skips runs that
finished and resumes an interrupted one from its last checkpoint (`--force`
retrains). `table.md` and `table.json` give the paper's columns as mean ± std
over seeds, the paper's value beside ours; `heatmaps/` the Fig. 1 grids of
seed 0 of each row.

Ablation: ε', λ and β are traced hyper-parameters, so every value × seed
trains in ONE compiled, vmapped run, the seeds shared across values; N fixes
array shapes, so it loops, one run per value.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np
import tyro

import envs
from envs.registry import TASKS, task_info
from msr_jax.presets import PRESETS
from msr_jax.runner import distributed

# Row id -> (algorithm, MSR on, the paper's name).
ROWS = {
    "ppo": ("ppo", False, "GC-PPO"),
    "ppo-msr": ("ppo", True, "MSR-GC-PPO"),
    "sac": ("sac", False, "GC-SAC"),
    "sac-msr": ("sac", True, "MSR-GC-SAC"),
    "her": ("her", False, "HER"),
    "her-msr": ("her", True, "MSR-HER"),
}
ALGO_NAMES = {"sac": "MSR-GC-SAC", "her": "MSR-HER", "ppo": "MSR-GC-PPO"}
# --ablate name -> MSRConfig field; ε', λ, β are traced, N is static.
ABLATIONS = {"epsilon": "epsilon", "strength": "strength", "lambda": "strength", "beta": "beta",
             "num_perturbations": "num_perturbations", "n": "num_perturbations"}
TRACED = ("epsilon", "strength", "beta")
WALL_NOTE = ("Wall time: the run's summary.json (compilation and evaluation included; a resumed run counts its "
             "last session only).")
SYMBOLS = {"epsilon": "ε'", "strength": "λ", "beta": "β", "num_perturbations": "N"}


def _paper_rows(*values: float) -> dict:
    """The paper's row order (GC-SAC, MSR-GC-SAC, HER, MSR-HER, GC-PPO, MSR-GC-PPO) -> row ids."""
    return dict(zip(("sac", "sac-msr", "her", "her-msr", "ppo", "ppo-msr"), values))


# The paper's means (Tables 1, 7, 8, 9), in table units (success in %).
# It reports no D_KL or return gap we could quote, nor adjacent success outside Reach.
PAPER = {
    "reach": {
        "success_rate": _paper_rows(0.20, 99.95, 94.60, 90.69, 0.04, 98.05),
        "adjacent_success_rate": _paper_rows(65.58, 99.98, 98.98, 99.34, 44.63, 98.79),
        "return_mean": _paper_rows(-12.03, -0.85, -1.16, -0.96, -24.89, -1.03),
    },
    "push": {
        "success_rate": _paper_rows(58.37, 62.17, 79.49, 84.27, 66.90, 68.82),
        "return_mean": _paper_rows(-25.50, -23.80, -18.00, -16.31, -24.76, -23.08),
    },
    "vvc": {
        "success_rate": _paper_rows(20.86, 22.28, 62.84, 67.94, 7.62, 26.52),
        "return_mean": _paper_rows(-138.20, -132.09, -69.21, -64.73, -169.04, -146.64),
    },
}


@dataclass
class Args:
    task: str = "reach"
    """point, point_sparse, reach, push or vvc."""
    seeds: int = 5
    """Seeds per row (vmapped in one run; one run each on vvc)."""
    preset: str = "fast"
    """fast: many parallel envs (minutes a row on a CPU); paper: the paper's hyper-parameters and steps."""
    rows: Optional[str] = None
    """Comma-separated rows (default: ppo,ppo-msr,sac,sac-msr,her,her-msr)."""
    out: Optional[str] = None
    """Output dir (default: runs/reproduce-<task>-<preset>-<device>/)."""
    total_steps: Optional[int] = None
    """Env steps per seed for every row (default: the preset's)."""
    chunk_steps: Optional[int] = None
    """Env steps per jitted chunk (default: the preset's)."""
    num_envs: Optional[int] = None
    """Parallel envs per seed for every row (default: the preset's)."""
    seed: int = 0
    """First seed; the rows use seeds seed .. seed + seeds - 1."""
    eval_episodes: int = 1000
    continuity_goals: int = 100
    """Achievable goals whose adjacent grids give D_KL, return gap and adjacent success."""
    force: bool = False
    """Retrain runs already finished (or holding other settings) instead of skipping them."""
    merge: bool = False
    """Keep the rows of --out's earlier table.json that this command does not train (their device
    and command stay beside them); the rows it trains replace theirs."""
    ablate: Optional[str] = None
    """Sweep one MSR hyper-parameter instead: epsilon, strength (lambda), beta or num_perturbations (N)."""
    values: tuple[float, ...] = ()
    """The ablation's values."""
    algo: str = "her"
    """The ablation's algorithm (sac, her or ppo), with MSR."""
    per_delta: bool = False
    """Ablation of epsilon: the values are multiples of δ (the paper's 0.1 0.5 1)."""
    backend: str = "auto"
    """Physics of reach/push: mjx, mujoco (C MuJoCo on host threads) or auto (mujoco on CPU, else mjx)."""
    twins: bool = True
    """Train a row and its MSR twin (e.g. her and her-msr) in ONE compiled program: the seeds
    twice over, vmapped, with λ = 0 for the row and the paper's λ for the twin."""
    compile_cache: bool = True
    """Keep compiled programs in JAX's persistent cache (see train.py --help)."""
    checkpoint_every: int = 10
    progress: bool = True


# --------------------------------------------------------------------------- the table


@dataclass(frozen=True)
class Column:
    key: str  # the summary metric
    label: str
    scale: float = 1.0  # summary units -> table units
    fmt: str = ".4g"


# What an ablation adds: how strongly L_MSR acted in the last training chunk.
TRAINING_COLUMNS = (Column("train_msr_kl", "MSR KL (training)", 1.0, ".4g"),
                    Column("train_msr_active", "hinge active % (training)", 100.0, ".2f"))


def columns_for(multipliers: Sequence[float] = (1.0,)) -> tuple[Column, ...]:
    """The paper's columns; the adjacent-goal ones once per grid multiplier where a task has several (VVC)."""
    sfx = [("", "")] if len(multipliers) == 1 else [(f"_x{m:g}", f" (ε = {m:g}δ)") for m in multipliers]

    def adjacent(key, label, scale, fmt):
        return [Column(key + s, label + lab, scale, fmt) for s, lab in sfx]

    return (*adjacent("kl_adjacent", "D_KL", 1.0, ".4g"), *adjacent("return_gap", "return gap", 1.0, ".4g"),
            Column("return_mean", "J", 1.0, ".2f"),
            *adjacent("adjacent_success_rate", "adjacent success %", 100.0, ".2f"),
            Column("success_rate", "success %", 100.0, ".2f"))


@dataclass
class RowResult:
    """One table row: the evaluation of each seed, as read from the runs' summary.json."""

    key: str
    name: str
    per_seed: dict[str, list[float]]
    steps: int
    wall_time_s: float
    run_dirs: list[str]
    error: Optional[str] = None


def mean_std(values) -> tuple[Optional[float], Optional[float]]:
    """Mean and (population) std over the finite values, as summary.json; None if there is none."""
    from msr_jax.runner.loop import nan_mean_std

    mean, std = nan_mean_std(values)
    return _finite_or_none(mean), _finite_or_none(std)


def _finite_or_none(x: float) -> Optional[float]:
    return float(x) if x is not None and np.isfinite(x) else None


def build_table(results: Sequence[RowResult], columns: Sequence[Column], paper: Optional[dict], meta: dict) -> dict:
    """The table as a JSON-ready dict: per row and column, mean ± std over seeds in table
    units, the seeds' values and (with `paper`, a {metric: {row: value}} dict) the paper's value."""
    rows = []
    for r in results:
        metrics = {}
        for c in columns:
            vals = [np.nan if x is None else x * c.scale for x in r.per_seed.get(c.key, [])]
            mean, std = mean_std(vals)
            entry = {"mean": mean, "std": std, "per_seed": [_finite_or_none(x) for x in vals]}
            if paper is not None:
                entry["paper"] = paper.get(c.key, {}).get(r.key)
            metrics[c.key] = entry
        seeds = len(r.per_seed.get("success_rate", []))
        rows.append({"row": r.key, "name": r.name, "num_seeds": seeds, "steps": r.steps,
                     "wall_time_s": r.wall_time_s, "run_dirs": list(r.run_dirs), "error": r.error,
                     "metrics": metrics})
    cols = [{"key": c.key, "label": c.label, "scale": c.scale, "fmt": c.fmt} for c in columns]
    return {**meta, "columns": cols, "rows": rows}


def _num(x: Optional[float], fmt: str) -> str:
    return "n/a" if x is None else format(x, fmt)


def _cell(entry: dict, fmt: str) -> str:
    ours = "n/a" if entry["mean"] is None else f"{_num(entry['mean'], fmt)} ± {_num(entry['std'], fmt)}"
    finite = sum(x is not None for x in entry["per_seed"])
    if entry["mean"] is not None and finite < len(entry["per_seed"]):
        ours += f" [{finite}/{len(entry['per_seed'])} seeds]"  # the others had no value (no achievable goal)
    if entry.get("paper") is None:  # the paper gives no value here (or no paper values at all)
        return ours
    return f"{ours} (paper {format(entry['paper'], fmt)})"


def merge_tables(earlier: dict, table: dict) -> dict:
    """`table` with the rows of `earlier` it does not have, each row with the device and the
    command that made it; the total wall time counts every run once."""
    for r in earlier["rows"]:
        r.setdefault("device", earlier["device"])
        r.setdefault("command", earlier["command"])
    for r in table["rows"]:
        r.update(device=table["device"], command=table["command"])
    new = {r["row"]: r for r in table["rows"]}
    rows = [new.pop(r["row"], r) for r in earlier["rows"]] + list(new.values())
    walls = {tuple(r["run_dirs"]): r["wall_time_s"] for r in rows}  # a twin's two rows share a run
    devices = sorted({r["device"] for r in rows})
    notes = [n for n in table["notes"] if not n.startswith("Merged:")]
    notes.append("Merged: " + "; ".join(
        f"{', '.join(r['row'] for r in rows if r['command'] == c)} from `{c}` on "
        f"{next(r['device'] for r in rows if r['command'] == c)}" for c in dict.fromkeys(r["command"] for r in rows)))
    return {**table, "rows": rows, "device": " + ".join(devices), "total_wall_time_s": float(sum(walls.values())),
            "notes": notes, "merged": True}


def _cells(table: dict) -> tuple[list[str], list[list[str]], str]:
    """(header, rows of cells, the line under the title) of a table from `build_table`."""
    cols = table["columns"]
    head = ["row", *[c["label"] for c in cols], "steps / seed", "wall time (s)"]
    rows = []
    for row in table["rows"]:
        failed = f" (failed: {row['error']})".replace("|", "/") if row.get("error") else ""
        rows.append([row["name"] + failed, *[_cell(row["metrics"][c["key"]], c["fmt"]) for c in cols],
                     f"{row['steps']:,}", f"{row['wall_time_s']:.1f}"])
    meta = (f"Device: {table['device']} · preset: {table['preset']} · seeds: {table['num_seeds']} · "
            f"total wall time: {table['total_wall_time_s']:.1f} s")
    return head, rows, meta


def render_markdown(table: dict) -> str:
    """table.md from the dict of `build_table` (so the two files always agree)."""
    head, rows, meta = _cells(table)
    lines = [f"# {table['title']}", "", meta, "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(cells) + " |" for cells in rows]
    lines += ["", *table.get("notes", [])]
    return "\n".join(lines) + "\n"


def render_rich(table: dict):
    """The same table for the terminal."""
    from rich.table import Table

    head, rows, meta = _cells(table)
    out = Table(*head, title=table["title"], caption="\n".join([meta, *table.get("notes", [])]))
    for cells in rows:
        out.add_row(*cells)
    return out


def write_table(out: Path, table: dict) -> None:
    from msr_jax.runner.jsonable import to_jsonable

    out.mkdir(parents=True, exist_ok=True)
    (out / "table.json").write_text(json.dumps(to_jsonable(table), indent=2, ensure_ascii=False) + "\n")
    (out / "table.md").write_text(render_markdown(table))


# --------------------------------------------------------------------------- the plan


@dataclass
class RunPlan:
    """One call of `msr_jax.runner.loop.run`: the experiment, its env, and what makes a finished run reusable."""

    exp: Any  # msr_jax.experiment.Experiment
    env: Any
    spec: dict  # compared on a rerun
    msr_hp: Optional[dict] = None  # per-run traced MSR hyper-parameters (sweeps, twins)
    seed_index: Optional[tuple[int, ...]] = None
    heatmap_seeds: Optional[dict] = None  # {run index: name} of the runs whose adjacent grids are drawn

    @property
    def run_dir(self) -> Path:
        return Path(self.exp.run.run_dir)


@dataclass
class RowPlan:
    key: str
    name: str
    sources: list[tuple[int, list[int]]]  # (run, the run-axis entries that are this row's seeds)


@dataclass
class Plan:
    title: str
    runs: list[RunPlan] = field(default_factory=list)
    rows: list[RowPlan] = field(default_factory=list)
    paper: Optional[dict] = None
    notes: list[str] = field(default_factory=list)


def parse_rows(text: Optional[str]) -> list[str]:
    if text is None:
        return list(ROWS)
    rows = [r.strip() for r in text.split(",")]
    for r in rows:
        if r not in ROWS:
            raise ValueError(f"rows: unknown row {r!r}; choose from {','.join(ROWS)}")
    if len(set(rows)) != len(rows):
        raise ValueError(f"rows: a row is named twice in {text!r}")
    return rows


def validate(a: Args) -> None:
    """Everything checkable without building a config; one-line ValueErrors."""
    if a.task not in TASKS:
        raise ValueError(f"task: unknown task {a.task!r}; choose one of {', '.join(TASKS)}")
    if a.preset not in PRESETS:
        raise ValueError(f"preset: must be one of {', '.join(PRESETS)}, got {a.preset!r}")
    if a.seeds < 1:
        raise ValueError(f"seeds: must be >= 1, got {a.seeds}")
    if a.seed < 0:
        raise ValueError(f"seed: must be >= 0, got {a.seed}")
    if a.ablate is None:
        parse_rows(a.rows)
        if a.values or a.per_delta:
            raise ValueError("values/per_delta: only with --ablate")
        return
    if a.rows is not None:
        raise ValueError("rows: not with --ablate (it sweeps one row, chosen with --algo)")
    if a.ablate.lower() not in ABLATIONS:
        raise ValueError(f"ablate: unknown hyper-parameter {a.ablate!r}; choose one of "
                         "epsilon, strength (lambda), beta, num_perturbations (N)")
    if a.algo not in ALGO_NAMES:
        raise ValueError(f"algo: must be one of {', '.join(ALGO_NAMES)}, got {a.algo!r}")
    if not a.values:
        raise ValueError("values: --ablate needs at least one value (e.g. --values 0.001 0.01 0.1)")
    if len(set(a.values)) != len(a.values):
        raise ValueError(f"values: a value is given twice in {a.values}")
    param = ABLATIONS[a.ablate.lower()]
    if a.per_delta and param != "epsilon":
        raise ValueError("per_delta: only for --ablate epsilon")
    if param == "num_perturbations" and any(v < 1 or v != int(v) for v in a.values):
        raise ValueError(f"values: num_perturbations needs whole numbers >= 1, got {a.values}")
    if any(v < 0 for v in a.values):
        raise ValueError(f"values: {param} needs values >= 0, got {a.values}")


def default_out(a: Args) -> Path:
    from msr_jax.runner.devices import device_tag

    if a.ablate is None:
        name = f"reproduce-{a.task}-{a.preset}-{device_tag()}"
    else:
        name = f"ablate-{a.task}-{a.algo}-{ABLATIONS[a.ablate.lower()]}-{a.preset}-{device_tag()}"
    return Path("runs") / name


def _run_plan(a: Args, run_dir: Path, algo: str, msr: dict | None, seed: int, num_seeds: int, spec: dict,
              msr_hp=None, seed_index=None) -> RunPlan:
    """`msr`: None (off) or the MSRConfig fields of an MSR run (`{}`: the paper's defaults)."""
    from envs import make_env
    from msr_jax.experiment import Experiment, RunConfig
    from msr_jax.msr import MSRConfig

    run = RunConfig(seed=seed, num_seeds=num_seeds, run_dir=str(run_dir), eval_episodes=a.eval_episodes,
                    continuity_goals=a.continuity_goals, checkpoint_every=a.checkpoint_every, keep_checkpoints=1,
                    progress=a.progress)
    exp = Experiment.from_preset(algo, a.task, a.preset, backend=a.backend, run=run,
                                 msr=MSRConfig(enabled=msr is not None, **(msr or {})))
    steps = {k: v for k, v in (("total_steps", a.total_steps), ("chunk_steps", a.chunk_steps)) if v is not None}
    exp = exp.with_algo(**steps) if steps else exp
    exp = exp if a.num_envs is None else exp.with_num_envs(a.num_envs)
    env = make_env(exp.task, backend=exp.backend, num_envs=exp.algo.num_envs, **exp.env_options())  # no simulator yet
    spec = {**spec, "task": a.task, "backend": a.backend, "preset": a.preset, "seed": seed, "num_seeds": num_seeds,
            "eval_episodes": a.eval_episodes, "continuity_goals": a.continuity_goals}
    return RunPlan(exp, env, spec, msr_hp, seed_index)


def _seed_runs(a: Args, base: Path, vmappable: bool, make) -> list[tuple[RunPlan, list[int]]]:
    """One vmapped run of all seeds, or (host-simulated task) one run per seed under seed-<k>/."""
    if vmappable:
        return [(make(base, a.seed, a.seeds), list(range(a.seeds)))]
    return [(make(base / f"seed-{a.seed + k}", a.seed + k, 1), [0]) for k in range(a.seeds)]


TWINS = {"ppo": "ppo-msr", "sac": "sac-msr", "her": "her-msr"}


def _twin_plan(a: Args, run_dir: Path, key: str) -> RunPlan:
    """ONE run of a row and its MSR twin: run r < seeds is the row's seed r (λ = 0), run
    seeds + r the twin's seed r (the paper's λ), from the same keys."""
    import jax

    from envs import make_env
    from msr_jax.agents.common import msr_hparams
    from msr_jax.msr import MSRConfig

    spec = make_env(a.task, backend=a.backend).spec
    hps = [msr_hparams(MSRConfig(enabled=True, strength=s), spec) for s in (0.0, MSRConfig().strength)]
    hp = jax.tree.map(lambda *x: np.repeat(np.stack([np.asarray(y) for y in x]), a.seeds, axis=0), *hps)
    seed_index = tuple(range(a.seeds)) * 2
    run_spec = {"rows": [key, TWINS[key]], "twin": True, "seed_index": list(seed_index),
                "msr_hp": {k: v.tolist() for k, v in hp.items()}}
    run = _run_plan(a, run_dir, ROWS[key][0], {}, a.seed, 2 * a.seeds, run_spec, msr_hp=hp, seed_index=seed_index)
    run.heatmap_seeds = {0: ROWS[key][2], a.seeds: ROWS[TWINS[key]][2]}
    return run


def plan_rows(a: Args, out: Path) -> Plan:
    plan = Plan(title=f"The paper's table on `{a.task}`", paper=PAPER.get(a.task, {}))
    vmappable = task_info(a.task).vmappable  # vvc: simulators in host processes, one seed per run
    keys = parse_rows(a.rows)
    twin_of = {}  # row -> (run index, its run entries)
    for key in keys:
        twin = TWINS.get(key)
        if a.twins and vmappable and twin in keys:
            plan.runs.append(_twin_plan(a, out / "runs" / f"{key}+{twin}", key))
            ri = len(plan.runs) - 1
            twin_of[key], twin_of[twin] = (ri, list(range(a.seeds))), (ri, list(range(a.seeds, 2 * a.seeds)))
    for key in keys:
        algo, msr, name = ROWS[key]
        row = RowPlan(key, name, [])
        if key in twin_of:
            row.sources.append(twin_of[key])
            plan.rows.append(row)
            continue

        def make(run_dir, seed, n, algo=algo, msr=msr, key=key):
            return _run_plan(a, run_dir, algo, {} if msr else None, seed, n, {"row": key})

        for run_plan, idx in _seed_runs(a, out / "runs" / key, vmappable, make):
            plan.runs.append(run_plan)
            row.sources.append((len(plan.runs) - 1, idx))
        plan.rows.append(row)
    plan.notes = [
        "Mean ± std over seeds (population std over the seeds with a finite value, as in summary.json); "
        "success columns in %. In parentheses: the paper's mean (Tables 1, 7, 8, 9); — where it gives none.",
        "D_KL(π_{g+ε}, π_g), return gap J(π_{g+ε}) − J(π_g) and adjacent success over the 11 × 11 grids "
        "around achievable goals; J and success % over the evaluation episodes.",
        WALL_NOTE,
    ]
    if twin_of:
        plan.notes.append("A row and its MSR twin trained in one compiled, vmapped program (λ = 0 beside the "
                          "paper's λ, the same seeds); both rows show that program's wall time, counted once in "
                          "the total.")
    return plan


def _ablation_value(a: Args, param: str, value: float, spec) -> dict:
    """The MSRConfig change for one ablation value."""
    if param == "epsilon":
        eps = tuple(value * d for d in spec.distance_threshold) if a.per_delta else (float(value),)
        return {"epsilon": eps}
    if param == "num_perturbations":
        return {"num_perturbations": int(value)}
    return {param: float(value)}


def _value_label(a: Args, param: str, value: float) -> str:
    return f"{SYMBOLS[param]} = {value:g}{'δ' if a.per_delta else ''}"


def plan_ablation(a: Args, out: Path) -> Plan:
    import jax

    from envs import make_env
    from msr_jax.agents.common import msr_hparams
    from msr_jax.msr import MSRConfig

    param = ABLATIONS[a.ablate.lower()]
    values = list(a.values)
    spec, vmappable = make_env(a.task, backend=a.backend).spec, task_info(a.task).vmappable
    changes = [_ablation_value(a, param, v, spec) for v in values]
    plan = Plan(title=f"MSR ablation of {SYMBOLS[param]} ({param}): {ALGO_NAMES[a.algo]} on `{a.task}`")

    if param in TRACED and vmappable:
        # ONE run of len(values) × seeds: run r = v·seeds + s has value v and seed s.
        hps = [msr_hparams(MSRConfig(enabled=True, **c), spec) for c in changes]
        hp = jax.tree.map(lambda *x: np.repeat(np.stack([np.asarray(y) for y in x]), a.seeds, axis=0), *hps)
        seed_index = tuple(s for _ in values for s in range(a.seeds))
        run_spec = {"ablate": param, "values": values, "per_delta": a.per_delta, "seed_index": list(seed_index),
                    "msr_hp": {k: v.tolist() for k, v in hp.items()}}
        run = _run_plan(a, out / "runs" / param, a.algo, {}, a.seed, len(values) * a.seeds, run_spec,
                        msr_hp=hp, seed_index=seed_index)
        plan.runs.append(run)
        for i, v in enumerate(values):
            idx = list(range(i * a.seeds, (i + 1) * a.seeds))
            plan.rows.append(RowPlan(f"{param}={v:g}", _value_label(a, param, v), [(0, idx)]))
        how = "all values × seeds in one vmapped run (one compilation), seeds shared across values"
    else:
        for v, change in zip(values, changes):
            def make(run_dir, seed, n, change=change, v=v):
                run_spec = {"ablate": param, "value": v, "per_delta": a.per_delta}
                return _run_plan(a, run_dir, a.algo, change, seed, n, run_spec)

            row = RowPlan(f"{param}={v:g}", _value_label(a, param, v), [])
            for run_plan, idx in _seed_runs(a, out / "runs" / f"{param}={v:g}", vmappable, make):
                plan.runs.append(run_plan)
                row.sources.append((len(plan.runs) - 1, idx))
            plan.rows.append(row)
        how = ("one run per value (N fixes array shapes)" if param == "num_perturbations"
               else "one run per value and seed (host-simulated task)")
    plan.notes = [
        f"Each row: {ALGO_NAMES[a.algo]} with {SYMBOLS[param]} set as shown, the other MSR settings at the "
        f"paper's defaults; {how}.",
        "Mean ± std over seeds (population std over the seeds with a finite value); success columns in %.",
        WALL_NOTE,
    ]
    return plan


# --------------------------------------------------------------------------- running


def run_status(run: RunPlan, force: bool) -> str:
    """'done' (summary.json written), 'partial' (has a checkpoint) or 'new'; refuses a
    dir whose run had other settings unless `force`."""
    from msr_jax.experiment import from_json
    from msr_jax.runner.jsonable import to_jsonable

    path = run.run_dir
    ckpts = path / "checkpoints"
    partial = ckpts.is_dir() and any(p.name.isdigit() for p in ckpts.iterdir())
    status = "done" if (path / "summary.json").exists() else "partial" if partial else "new"
    if status == "new" or force:
        return status
    try:
        saved = json.loads((path / "config.json").read_text())
        same = (saved.get("reproduce") == json.loads(json.dumps(to_jsonable(run.spec)))
                and to_jsonable(from_json(saved).algo) == to_jsonable(run.exp.algo))
    except (OSError, ValueError, KeyError, TypeError):
        same = False
    if not same:
        raise ValueError(f"{path} holds a run with other settings; pass --force to retrain it or choose another --out")
    return status


def _summary(run: RunPlan) -> dict:
    return json.loads((run.run_dir / "summary.json").read_text())


def train_run(run: RunPlan, status: str, force: bool) -> None:
    from msr_jax.experiment import make_agent, to_json
    from msr_jax.runner.loop import run as run_loop

    resume = status == "partial" and not force
    exp = run.exp.with_run(overwrite=not resume)
    try:
        run_loop(make_agent(exp, run.env), run.env, exp.run, config=to_json(exp, reproduce=run.spec),
                 resume=resume, msr_hp=run.msr_hp, seed_index=run.seed_index, heatmap_seeds=run.heatmap_seeds)
    finally:
        run.env.close()


def row_result(row: RowPlan, plan: Plan, errors: dict[int, str]) -> RowResult:
    """Gather a row's seeds from the summaries of its runs."""
    per_seed: dict[str, list[float]] = {}
    steps, wall, dirs, errs = 0, 0.0, [], []
    for ri, idx in row.sources:
        run = plan.runs[ri]
        dirs.append(str(run.run_dir))
        if ri in errors:
            errs.append(errors[ri])
            continue
        s = _summary(run)
        steps = s["steps"]
        wall += s["wall_time_s"]
        train = {f"train_{k}": v for k, v in s.get("final_chunk_per_seed", {}).items()}
        for k, v in {**s["per_seed"], **train}.items():
            per_seed.setdefault(k, []).extend(np.nan if v[i] is None else v[i] for i in idx)
    return RowResult(row.key, row.name, per_seed, steps, wall, dirs, "; ".join(errs) or None)


def copy_heatmaps(out: Path, row: RowPlan, plan: Plan) -> None:
    """The Fig. 1 grids of the row's first seed (drawn by the run loop) as heatmaps/<row>[_x<m>].png."""
    from msr_jax.runner.loop import heatmap_name

    ri, idx = row.sources[0]
    run = plan.runs[ri]
    mults = run.env.spec.grid_multipliers
    for m in mults:
        png = run.run_dir / heatmap_name(idx[0], m, len(mults), tuple(run.heatmap_seeds or (0,)))
        if png.exists():
            (out / "heatmaps").mkdir(parents=True, exist_ok=True)
            shutil.copyfile(png, out / "heatmaps" / f"{row.key}{'' if len(mults) == 1 else f'_x{m:g}'}.png")


def _table(a: Args, plan: Plan, results: list[RowResult], columns, device: str, devices: list,
           argv: Sequence[str]) -> dict:
    walls = {}
    for row in plan.rows:  # a run shared by several rows (a vmapped sweep) counts once
        for ri, _ in row.sources:
            s = plan.runs[ri].run_dir / "summary.json"
            if s.exists():
                walls[ri] = json.loads(s.read_text())["wall_time_s"]
    meta = {"kind": "ablation" if a.ablate else "reproduce", "title": plan.title, "task": a.task,
            "preset": a.preset, "device": device, "devices": devices, "num_seeds": a.seeds,
            "seeds": list(range(a.seed, a.seed + a.seeds)), "total_wall_time_s": float(sum(walls.values())),
            "command": " ".join(["python -m msr_jax.reproduce", *argv]),
            "notes": plan.notes}
    if a.ablate:
        meta.update({"algo": a.algo, "ablate": ABLATIONS[a.ablate.lower()], "values": list(a.values),
                     "per_delta": a.per_delta})
    return build_table(results, columns, plan.paper, meta)


def _earlier_table(a: Args, out: Path) -> dict:
    path = out / "table.json"
    if not path.exists():
        raise ValueError(f"merge: no earlier table in {path}")
    earlier = json.loads(path.read_text())
    if (earlier.get("task"), earlier.get("preset"), earlier.get("num_seeds")) != (a.task, a.preset, a.seeds):
        raise ValueError(f"merge: {path} is of another task, preset or seed count")
    return earlier


def _eta(elapsed: float, trained: int, left: int) -> str:
    """'  (12 min so far, about 30 min to go)' once a run has trained, from the mean time per trained run."""
    if trained == 0:
        return ""
    return f"  ({elapsed / 60:.0f} min so far, about {elapsed / trained * left / 60:.0f} min to go)"


def _merged(earlier, table: dict) -> dict:
    return table if earlier is None else merge_tables(json.loads(json.dumps(earlier)), table)


def main(argv=None) -> dict:
    envs.setup()  # the XLA:CPU flags, before anything starts a JAX backend
    argv = sys.argv[1:] if argv is None else list(argv)
    a = tyro.cli(Args, args=argv, prog="python -m msr_jax.reproduce")
    try:
        validate(a)
        if distributed.requested():
            raise ValueError("reproduce runs in one process (its runs use every local device); to train on "
                             "several processes, launch train.py in each")
        out = Path(a.out) if a.out else default_out(a)
        plan = plan_ablation(a, out) if a.ablate else plan_rows(a, out)
        statuses = [run_status(r, a.force) for r in plan.runs]
        earlier = _earlier_table(a, out) if a.merge else None
    except (ValueError, TypeError) as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None

    from rich.console import Console

    from msr_jax.runner import compile_cache

    compile_cache.enable(a.compile_cache)

    from msr_jax.runner.checkpoint import CheckpointError
    from msr_jax.runner.devices import device_tag, machine_info
    from msr_jax.runner.loop import TrainingDiverged

    console = Console()
    mults = plan.runs[0].env.spec.grid_multipliers
    columns = columns_for(mults) + TRAINING_COLUMNS
    device, devices = device_tag(), machine_info()["devices"]
    console.print(f"[bold]{plan.title}[/bold]: {len(plan.rows)} rows × {a.seeds} seeds, preset {a.preset}, "
                  f"{device}; results in {out}/")
    results, errors, handled = [], {}, set()
    t0, trained_rows = time.perf_counter(), 0
    for i, row in enumerate(plan.rows):
        console.rule(f"[{i + 1}/{len(plan.rows)}] {row.name}" + _eta(time.perf_counter() - t0, trained_rows,
                                                                       len(plan.rows) - i))
        for ri, _ in row.sources:
            if ri in handled:
                continue
            handled.add(ri)
            run, status = plan.runs[ri], statuses[ri]
            if status == "done" and not a.force:
                console.print(f"finished earlier, skipped: {run.run_dir}")
                continue
            if status == "partial" and not a.force:
                console.print(f"resuming {run.run_dir} from its last checkpoint")
            trained_rows += 1
            try:
                train_run(run, status, a.force)
            except (TrainingDiverged, CheckpointError) as err:
                errors[ri] = str(err)
                print(f"error: {row.name}: {err}", file=sys.stderr)
            except SystemExit:
                print(f"interrupted; rerun the same command to continue ({out}/table.md has the rows finished "
                      "so far)", file=sys.stderr)
                raise
        results.append(row_result(row, plan, errors))
        if not a.ablate:
            copy_heatmaps(out, row, plan)
        write_table(out, _merged(earlier, _table(a, plan, results, columns, device, devices, argv)))
    table = _merged(earlier, _table(a, plan, results, columns, device, devices, argv))
    write_table(out, table)
    console.print(render_rich(table))
    console.print(f"written: {out}/table.md, {out}/table.json")
    if errors:
        raise SystemExit(1)
    return table


if __name__ == "__main__":
    main()
