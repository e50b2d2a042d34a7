"""Record a finished `train.py` run as a benchmark result: its summary, the
learning curve from metrics.csv/timing.csv and the wall time at which the
periodic evaluation (`--eval-every`) first reached a success threshold.

    python benchmarks/record_run.py runs/her-reach-msr-... --name panda-reach-msr-her-cpu \
        --row MSR-HER --note "2-core CPU, C MuJoCo backend"

Writes benchmarks/results/<name>.json and copies the run's heatmap/curves PNGs beside it.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shutil
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def _num(v: str):
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def curve(run: Path) -> list[dict]:
    """One point per chunk: env steps, training success/return, periodic eval, wall time."""
    with open(run / "metrics.csv") as f:
        metrics = list(csv.DictReader(f))
    with open(run / "timing.csv") as f:
        timing = {r["chunk"]: r for r in csv.DictReader(f)}
    return [{"env_steps": _num(m["env_steps"]), "train_success": _num(m["success_rate"]),
             "train_return": _num(m["return_mean"]), "eval_success": _num(m.get("eval_success_rate")),
             "eval_return": _num(m.get("eval_return_mean")),
             "wall_time_s": _num(timing.get(m["chunk"], {}).get("wall_time_s"))} for m in metrics]


def first_at_or_above(points: list[dict], threshold: float) -> dict | None:
    return next((p for p in points if p["eval_success"] is not None and p["eval_success"] >= threshold), None)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir")
    p.add_argument("--name", required=True, help="result file name, without .json")
    p.add_argument("--row", required=True, help="the paper's row name, e.g. MSR-HER")
    p.add_argument("--note", default="")
    p.add_argument("--threshold", type=float, default=0.9)
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args(argv)
    run = Path(args.run_dir)
    if not (run / "summary.json").exists():
        p.error(f"{run}: no summary.json (the run has not finished)")
    summary = json.loads((run / "summary.json").read_text())
    config = json.loads((run / "config.json").read_text())
    points = curve(run)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result = {
        "benchmark": "training-run", "row": args.row, "note": args.note,
        "experiment": config.get("experiment", config.get("args")), "algo": config.get("algo"),
        "machine": summary.pop("machine", None), "summary": summary,
        f"first_eval_at_or_above_{round(100 * args.threshold)}pct": first_at_or_above(points, args.threshold),
        "curve": points,
    }
    (out / f"{args.name}.json").write_text(json.dumps(result, indent=2))
    for png in ("heatmap", "curves"):
        if (run / f"{png}.png").exists():
            shutil.copy(run / f"{png}.png", out / f"{args.name}-{png}.png")
    print(f"wrote {out / args.name}.json")


if __name__ == "__main__":
    sys.exit(main())
