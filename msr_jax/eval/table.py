"""The paper's tables from the runs' summaries: mean ± std over seeds, the paper's value beside ours.

`build_table(results, columns, paper, meta)` gives the JSON-ready dict that `table.json`
holds; `render_markdown` (`table.md`), `render_rich` (a terminal) and `show` draw that one
dict, so the files and the screen always agree. `PAPER` holds the paper's means (Tables 1,
7, 8, 9) per task; `paper_note(task)` says what the parentheses hold, and that there are none
where the paper has no such task. `merge_tables` keeps an earlier table's rows that a new
command did not retrain.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
from rich.table import Table

from msr_jax.eval.metrics import nan_mean_std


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


def paper_note(task: str) -> str:
    """The footnote on the paper's values: what the parentheses hold, or that there are none."""
    if task in PAPER:
        return ("In parentheses: the paper's mean (Tables 1, 7, 8, 9), where it gives one (it reports no D_KL "
                "or return gap to quote).")
    return f"The paper reports no results on `{task}`: the cells hold ours alone."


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


def worst_columns(multipliers: Sequence[float] = (1.0,)) -> tuple[Column, ...]:
    """The worst-case neighbour's columns (`--worst-case-steps`), once per grid multiplier."""
    sfx = [("", "")] if len(multipliers) == 1 else [(f"_x{m:g}", f" (ε = {m:g}δ)") for m in multipliers]
    return tuple(Column(key + s, label + lab, scale, fmt) for s, lab in sfx
                 for key, label, scale, fmt in (("kl_worst", "worst D_KL", 1.0, ".4g"),
                                                ("return_gap_worst", "worst return gap", 1.0, ".4g"),
                                                ("worst_adjacent_success_rate", "worst adjacent success %", 100.0,
                                                 ".2f")))


def with_worst(columns: Sequence[Column], results: Sequence[RowResult], multipliers) -> tuple[Column, ...]:
    """`columns` and, where any row's runs searched the worst-case neighbour, its columns."""
    worst = worst_columns(multipliers)
    found = any(c.key in r.per_seed for r in results for c in worst)
    return (*columns, *worst) if found else tuple(columns)


@dataclass
class RowResult:
    """One table row: the evaluation of each seed, as read from the runs' summary.json, and
    the MSR config the row trained with (as its run's config.json records it)."""

    key: str
    name: str
    per_seed: dict[str, list[float]]
    steps: int
    wall_time_s: float
    run_dirs: list[str]
    error: Optional[str] = None
    msr: Optional[dict] = None


def mean_std(values) -> tuple[Optional[float], Optional[float]]:
    """Mean and (population) std over the finite values, as summary.json; None if there is none."""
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
                     "wall_time_s": _finite_or_none(r.wall_time_s) or 0.0, "run_dirs": list(r.run_dirs),
                     "error": r.error, "msr": r.msr, "metrics": metrics})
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


def render_rich(table: dict) -> Table:
    """The same table for the terminal."""
    head, rows, meta = _cells(table)
    out = Table(*head, title=table["title"], caption="\n".join([meta, *table.get("notes", [])]))
    for cells in rows:
        out.add_row(*cells)
    return out


def show(console, table: dict) -> None:
    """The table on `console` (a rich Console): drawn on a terminal; elsewhere (a pipe, a log
    file) as table.md's text, which no terminal width cuts."""
    if console.is_terminal:
        console.print(render_rich(table))
    else:
        console.out(render_markdown(table), end="", highlight=False)


def write_table(out: Path, table: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.json").write_text(json.dumps(table, indent=2, ensure_ascii=False) + "\n")
    (out / "table.md").write_text(render_markdown(table))
